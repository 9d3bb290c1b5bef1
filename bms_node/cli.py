"""``bms-node`` command line: wires one subcommand per module in :mod:`bms_node.subparsers`."""

from __future__ import annotations

import argparse
import importlib
import math
import os
import pkgutil
import sys
from pathlib import Path

from bms_node import __version__, resources, subparsers
from bms_node.evaluation.metrics import BAND_PCT, HOLD_S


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


def add_scoring_arguments(p: argparse.ArgumentParser) -> None:
    """``--cell``, ``--soc0-est``, ``--seed``, ``--band``, ``--hold``: how ``evaluate`` and
    ``fleet`` start the estimator and score its SOC (checked by :func:`scoring_problem`)."""
    p.add_argument("--cell", type=Path, default=resources.cell_path(),
                   help="cell parameter file (default: the shipped lfp-8ah)")
    p.add_argument("--soc0-est", type=float, default=0.5,
                   help="estimator's initial SOC (default 0.5, the paper's 50 %%)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the particle filter and of a simulated profile's sensor "
                        "noise (default 0)")
    p.add_argument("--band", type=float, default=BAND_PCT,
                   help="convergence band in SOC %% (default %(default)s)")
    p.add_argument("--hold", type=float, default=HOLD_S,
                   help="time the error must stay in the band, s (default %(default)s)")


def scoring_problem(args: argparse.Namespace) -> str | None:
    """Why :func:`add_scoring_arguments`' values cannot be used, or None."""
    if not 0.0 <= args.soc0_est <= 1.0:
        return f"--soc0-est must be in [0, 1] (got {args.soc0_est})"
    if not (math.isfinite(args.band) and args.band > 0) or not (
            math.isfinite(args.hold) and args.hold >= 0):
        return (f"--band must be finite and > 0 (got {args.band}) and --hold finite and "
                f">= 0 (got {args.hold})")
    return None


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
