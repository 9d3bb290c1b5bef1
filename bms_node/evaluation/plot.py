"""Fig. 14 style figure of an evaluation: SOC (true and estimates), error, wp."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bms_node.evaluation.evaluate import Result
from bms_node.recording import Recording


class PlotUnavailableError(RuntimeError):
    """matplotlib is not installed."""


def plot_results(results: Sequence[Result], recording: Recording, path: str | Path,
                 title: str = "") -> None:
    """Write a PNG: top true SOC and each estimate, middle the SOC error with ±1σ
    band, bottom wp of each DPR configuration (the results must have kept their traces)."""
    traces = [r.trace for r in results]
    if any(t is None for t in traces):
        raise ValueError("plot_results needs results that kept their traces")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise PlotUnavailableError(
            "--plot needs matplotlib: install the 'plot' extra "
            "(pip install 'bms-node[plot]')") from None
    kept = [t for t in traces if t is not None]
    t_h = (recording.time_s - recording.time_s[0]) / 3600.0
    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True,
                             gridspec_kw={"height_ratios": [2, 1.4, 1]})
    soc_ax, err_ax, wp_ax = axes
    if recording.soc_true is not None:
        soc_ax.plot(t_h, 100 * recording.soc_true, "k", lw=1.6, label="true SOC")
    for r, tr in zip(results, kept, strict=True):
        line, = soc_ax.plot(t_h, 100 * tr.soc, lw=0.9, label=r.config.name)
        if recording.soc_true is not None:
            err = 100 * (tr.soc - recording.soc_true)
            err_ax.plot(t_h, err, lw=0.8, color=line.get_color(), label=r.config.name)
            err_ax.fill_between(t_h, -100 * tr.soc_std, 100 * tr.soc_std,
                                color=line.get_color(), alpha=0.12, lw=0)
        if r.config.model == "dpr":
            wp_ax.plot(t_h, tr.wp, lw=0.8, color=line.get_color(), label=r.config.name)
    soc_ax.set_ylabel("SOC %")
    soc_ax.legend(loc="upper right", fontsize=8)
    err_ax.set_ylabel("error % (band ±1σ)")
    err_ax.axhline(0, color="k", lw=0.5)
    if recording.soc_true is not None:
        lim = max(3.0, float(np.nanpercentile(np.abs(
            [100 * (tr.soc - recording.soc_true) for tr in kept]), 99.5)) * 1.2)
        err_ax.set_ylim(-lim, lim)
    wp_ax.set_ylabel("wp")
    wp_ax.set_ylim(-0.05, 1.05)
    wp_ax.set_xlabel("time h")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
