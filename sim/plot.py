"""``python -m sim.plot NAME OUT.png``: current, voltage and SOC of a simulated profile.

Needs matplotlib (the ``plot`` extra). Example: ``python -m sim.plot validation out.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from bms_node.recording import Recording
from sim.cell import SimCellError
from sim.export import build_parser, parse_options
from sim.scenario import make_recording


def plot_recording(recording: Recording, path: str | Path, title: str = "") -> None:
    """Save a three-panel figure (current, voltage, true SOC against time in h)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hours = recording.time_s / 3600.0
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    axes[0].plot(hours, recording.current_a, lw=0.5)
    axes[0].set_ylabel("current (A, charge +)")
    axes[1].plot(hours, recording.voltage_v, lw=0.5, color="tab:red")
    axes[1].set_ylabel("voltage (V)")
    if recording.soc_true is not None:
        axes[2].plot(hours, 100 * recording.soc_true, color="tab:green")
    axes[2].set_ylabel("true SOC (%)")
    axes[2].set_xlabel("time (h)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m sim.plot``."""
    parser = build_parser()
    parser.description = __doc__.splitlines()[0]
    args = parser.parse_args(argv)
    try:
        recording = make_recording(args.profile, args.soc0, args.seed, not args.no_noise,
                                   **parse_options(args.option))
    except (ValueError, SimCellError) as exc:
        print(f"sim.plot: {exc}", file=sys.stderr)
        return 2
    plot_recording(recording, args.out, f"{args.profile} (simulated cell, seed {args.seed})")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
