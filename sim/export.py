"""``python -m sim.export NAME OUT.csv``: write a simulated recording as CSV.

Example: ``python -m sim.export validation validation.csv --seed 1``;
``python -m sim.export pulse p.csv --option c_rate=-2 --soc0 0.5``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from sim import profiles
from sim.cell import SimCellError
from sim.scenario import export_csv


def parse_options(pairs: list[str]) -> dict[str, Any]:
    """Turn ``key=value`` strings into profile options (numbers where they parse)."""
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"option {pair!r} is not key=value")
        try:
            options[key] = int(value)
        except ValueError:
            try:
                options[key] = float(value)
            except ValueError:
                options[key] = value
    return options


def build_parser() -> argparse.ArgumentParser:
    """Arguments shared by ``sim.export`` and ``sim.plot``: a profile and how to run it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", choices=sorted(profiles.BUILDERS), help="profile name")
    parser.add_argument("out", help="output file")
    parser.add_argument("--soc0", type=float, default=None,
                        help="start SOC (default: the profile's design start)")
    parser.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    parser.add_argument("--no-noise", action="store_true", help="exact current and voltage")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="profile option, e.g. c_rate=2 (repeatable)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m sim.export``."""
    args = build_parser().parse_args(argv)
    try:
        recording = export_csv(args.profile, args.out, args.soc0, args.seed,
                               not args.no_noise, **parse_options(args.option))
    except (ValueError, SimCellError) as exc:
        print(f"sim.export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(recording)} samples to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
