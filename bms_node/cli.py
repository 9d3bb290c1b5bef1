"""``bms-node`` command line: wires one subcommand per module in :mod:`bms_node.subparsers`."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from pathlib import Path

from bms_node import __version__, subparsers


def output_problem(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be written as an output file, or None. Checked before a long run,
    so the result is not lost at the end for a missing directory."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        return f"{p}: is a directory"
    if not parent.is_dir():
        return f"{p}: directory {parent} does not exist"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{p}: directory {parent} is not writable"
    if p.exists() and not os.access(p, os.W_OK):
        return f"{p}: not writable"
    return None


def add_can_log_arguments(p: argparse.ArgumentParser) -> None:
    """``--dbc`` and ``--signal-map``: how ``evaluate`` and ``identify`` decode a CAN log."""
    p.add_argument("--dbc", type=Path, metavar="DBC",
                   help="DBC to decode a CAN log with (default: the shipped bms.dbc; with "
                        "--signal-map: the vehicle's DBC, instead of the map's dbc key)")
    p.add_argument("--signal-map", type=Path, metavar="YAML",
                   help="which message/signals of the DBC are pack current and voltage, "
                        "sign, series/parallel count, E2E (docs/guide/signal-map.md)")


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
