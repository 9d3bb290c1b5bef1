"""``bms-node`` command line: wires one subcommand per module in :mod:`bms_node.subparsers`."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from bms_node import __version__, subparsers


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every subcommand module registered."""
    parser = argparse.ArgumentParser(
        prog="bms-node",
        description="Battery SOC estimation (DPR model + EKPF) as a SocketCAN service.",
    )
    parser.add_argument("--version", action="version", version=f"bms-node {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(subparsers.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{subparsers.__name__}.{info.name}")
        module.add_subparser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``bms-node``; each subcommand sets ``func(args) -> int`` as its entry point."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        sys.stderr.close()
        return 0
