"""``bms-node bench``: estimator speed against a per-particle Python-loop reference."""

from __future__ import annotations

import argparse

from bms_node import bench


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``bench``."""
    p = subparsers.add_parser("bench", help="time the EKF and EKPF (µs per step, 7-hour run)",
                              description=bench.__doc__)
    bench.add_arguments(p)
    p.set_defaults(func=bench.run_from_args)
