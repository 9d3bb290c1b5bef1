"""Figure of an identification: pulse fits, parameter tables, CC transitions, OCV.

Needs matplotlib (the ``plot`` extra); imported only when a figure is asked for.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from bms_node.identification.pipeline import Identification
from bms_node.identification.wp_fit import at_bound


def _pulse_panel(ax, result: Identification) -> None:
    """The pulse fits at the SOC point nearest 0.5, pulses side by side."""
    group = min(result.pulse_fits, key=lambda f: abs(f.soc - 0.5))
    offset = 0.0
    for w, fitted in sorted(zip(group.windows, group.fitted_v, strict=True),
                            key=lambda p: p[0].pulse_current_a):
        t = w.time_s + offset
        ax.plot(t, w.voltage_v, color="0.4", lw=1.5)
        ax.plot(t, fitted, color="tab:red", lw=0.8)
        offset = t[-1] + 10
    ax.set_title(f"pulse fits at SOC {group.soc:.2f} (grey measured, red model); "
                 f"RMSE {group.rmse_v * 1e3:.1f} mV", fontsize=9)
    ax.set_xlabel("s (pulses concatenated)")
    ax.set_ylabel("V")


def plot_identification(result: Identification, path: str | Path) -> None:
    """Save a 2×3 panel PNG of ``result`` to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cell = result.cell
    fig, axes = plt.subplots(2, 3, figsize=(16, 9))
    if result.pulse_fits:
        _pulse_panel(axes[0, 0], result)
        soc = np.array([f.soc for f in result.pulse_fits])
        rb, rpt = (np.array([getattr(f, k) for f in result.pulse_fits])
                   for k in ("rb_ohm", "rpt_ohm"))
        cp, tau = (np.array([getattr(f, k) for f in result.pulse_fits]) for k in ("cp_f", "tau_s"))
    else:  # fitted to drives: the tables themselves
        axes[0, 0].text(0.5, 0.5, "no pulse tests\n(Rb, Rp,t, Cp fitted to the drives)",
                        ha="center", va="center", transform=axes[0, 0].transAxes)
        soc, rb, rpt, cp = cell.soc_axis, cell.rb_ohm, cell.rpt_ohm, cell.cp_f
        tau = rpt * cp
    ax = axes[0, 1]
    ax.plot(soc, rb * 1e3, "o-", label="Rb")
    ax.plot(soc, rpt * 1e3, "s-", label="Rp,t")
    for row in result.rpc_rows:
        ax.plot(cell.soc_axis, row.rpc_ohm * 1e3, lw=0.8,
                label=f"Rp,c {row.current_a / result.capacity_ah:+.1f}C")
    ax.set_ylim(0, None)
    ax.set_xlabel("SOC")
    ax.set_ylabel("mΩ")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("resistances", fontsize=9)

    ax = axes[0, 2]
    ax.plot(soc, cp, "o-")
    ax2 = ax.twinx()
    ax2.plot(soc, tau, "s--", color="tab:orange")
    ax.set_xlabel("SOC")
    ax.set_ylabel("Cp (F)")
    ax2.set_ylabel("τ = Rp,t·Cp (s)", color="tab:orange")
    ax.set_title("polarization capacitance", fontsize=9)

    ax = axes[1, 0]
    for r in result.run_rates:
        line, = ax.plot(r.time_s, (r.fitted_v - r.measured_v) * 1e3, lw=0.6,
                        label=f"{r.current_a / result.capacity_ah:+.1f}C DPR")
        ax.plot(r.time_s, (r.thevenin_v - r.measured_v) * 1e3, lw=0.6, ls=":",
                color=line.get_color())
    ax.set_xlabel("s from the start of the constant-current run")
    ax.set_ylabel("model − measured (mV)")
    ax.set_title("CC transitions: DPR with fitted wp rise (solid), Thevenin (dotted)",
                 fontsize=9)
    ax.legend(fontsize=7, ncol=2)

    ax = axes[1, 1]
    currents = np.linspace(cell.limits.current_min_a, cell.limits.current_max_a, 200)
    a, b, c = cell.wp_law.rise_poly
    ic = currents / result.capacity_ah
    ax.plot(ic, (a * ic + b) * ic + c, label="fitted rise law")
    for used, marker, label in ((True, "o", "best rate per run"),
                                (False, "x", "at search bound (not used)")):
        runs = [r for r in result.run_rates if at_bound(r) != used]
        if runs:
            ax.plot([r.current_a / result.capacity_ah for r in runs],
                    [r.rate_per_s for r in runs], marker, ls="", label=label)
    ax.set_yscale("log")
    ax.set_xlabel("I (C)")
    ax.set_ylabel("dwp/dt (1/s)")
    ax.legend(fontsize=7)
    ax.set_title("wp rise law (Eq. 6 first branch)", fontsize=9)

    ax = axes[1, 2]
    ax.plot(cell.soc_axis, cell.ocv_v, ".-")
    ax.set_ylim(max(cell.ocv_v.min(), 3.0), min(cell.ocv_v.max(), 3.5))
    ax.set_xlabel("SOC")
    ax.set_ylabel("OCV (V)")
    ax.set_title(textwrap.fill(f"OCV ({result.ocv.method})", 70), fontsize=7)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    fig.suptitle(f"identification of {cell.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
