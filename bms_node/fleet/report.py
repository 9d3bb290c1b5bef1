"""The fleet's outputs on the client: ``summary.parquet`` (one row per input) and the fleet
report (``report.md`` and ``report.png``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bms_node.fleet.task import METRIC_KEYS, STATUS_KEYS, STATUSES

_STRINGS = ("input", "vehicle", "status", "reason", "input_sha256", "code_version",
            "settings_sha256")
_INTS = ("cells", "samples", "final_min_cell", "rest_restart", "rest_narrow", "rest_agree")
#: SOH (capacity) and SOP (state of power) figures join this list, with their units, when
#: ``evaluate --json`` reports them: the fleet takes evaluate's keys, it computes none itself
_FLOATS = ("duration_s", "elapsed_s", "final_soc", "final_soc_std", "model_mismatch_share",
           *METRIC_KEYS, *STATUS_KEYS)
#: summary.parquet's columns (see docs/guide/fleet.md for their meaning and units)
SCHEMA = pa.schema([
    *(pa.field(k, pa.string()) for k in _STRINGS), pa.field("reused", pa.bool_()),
    pa.field("has_truth", pa.bool_()),
    pa.field("config", pa.string()), *(pa.field(k, pa.int64()) for k in _INTS),
    *(pa.field(k, pa.float64()) for k in _FLOATS), pa.field("trace", pa.string())])


def write_summary(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Write the rows as ``summary.parquet`` with :data:`SCHEMA`."""
    pq.write_table(pa.Table.from_pylist(list(rows), schema=SCHEMA), path)


def _stats(values: Sequence[float], unit: str, digits: int = 1) -> str:
    """``n; median / p90 / max`` of values, or a dash when there are none."""
    if not values:
        return "—"
    a = np.asarray(values)
    return (f"n = {len(a)}; median {np.median(a):.{digits}f} {unit}, p90 "
            f"{np.percentile(a, 90):.{digits}f} {unit}, max {np.max(a):.{digits}f} {unit}")


def _column(rows: Sequence[dict[str, Any]], key: str) -> list[float]:
    """The non-null values of ``key`` among the ok rows."""
    return [r[key] for r in rows if r["status"] == "ok" and r[key] is not None]


def write_report(rows: Sequence[dict[str, Any]], out: Path, code_version: str) -> list[Path]:
    """Write ``report.md`` and, where matplotlib is installed, ``report.png`` in ``out``;
    returns the paths written."""
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    truth = [r for r in ok if r["has_truth"]]
    converged = _column(truth, "convergence_s")
    status_time = {s: float(sum(_column(rows, k))) for s, k in zip(STATUSES, STATUS_KEYS,
                                                                  strict=True)}
    total = sum(status_time.values())
    mismatch = _column(rows, "model_mismatch_share")
    lines = [
        "# Fleet report", "",
        f"{len(rows)} inputs from {len({r['vehicle'] for r in rows})} vehicles: {len(ok)} ok, "
        f"{len(failed)} failed; {sum(r['reused'] for r in rows)} reused from an earlier run. "
        f"Code version {code_version}.", "",
        "## Convergence time",
        f"{len(truth)} ok logs have a true SOC; {len(converged)} converged (|e| below the "
        f"band and staying there), {len(truth) - len(converged)} never did. Convergence "
        f"time: {_stats(converged, 's', 0)}.",
        "", "## SOC error after convergence (logs with a true SOC)",
        f"- mean |e|: {_stats(_column(rows, 'mean_error_pct'), '%', 2)}",
        f"- max |e|: {_stats(_column(rows, 'max_error_pct'), '%', 2)}", "",
        "## Time in each status (single-cell logs)",
        *(f"- {s}: {t / 3600:.2f} h ({100 * t / total if total else 0:.1f} %)"
          for s, t in status_time.items()), "",
        "## Model mismatch",
        f"Share of samples flagged, per log: {_stats([100 * m for m in mismatch], '%', 2)}; "
        f"{sum(m > 0 for m in mismatch)} of {len(mismatch)} logs had any.", "",
        "## Per vehicle", "",
        "| vehicle | logs | ok | failed | median convergence s | median mean |e| % |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for vehicle in sorted({r["vehicle"] for r in rows}):
        mine = [r for r in rows if r["vehicle"] == vehicle]
        conv, err = _column(mine, "convergence_s"), _column(mine, "mean_error_pct")
        good = sum(r["status"] == "ok" for r in mine)
        lines.append(f"| {vehicle} | {len(mine)} | {good} | {len(mine) - good} | "
                     f"{f'{np.median(conv):.0f}' if conv else '—'} | "
                     f"{f'{np.median(err):.2f}' if err else '—'} |")
    if failed:
        lines += ["", "## Failed inputs", "", "| input | reason |", "| --- | --- |",
                  *(f"| {r['input']} | {r['reason'].replace('|', '/')} |" for r in failed)]
    paths = [out / "report.md"]
    png = _plot(rows, status_time, out / "report.png")
    if png is not None:
        lines += ["", f"![fleet figures]({png.name})"]
        paths.append(png)
    paths[0].write_text("\n".join(lines) + "\n")
    return paths


def _plot(rows: Sequence[dict[str, Any]], status_time: dict[str, float],
          path: Path) -> Path | None:
    """The report's four panels as a PNG, or None without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator
    except ImportError:
        return None
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    panels = [
        (axes[0, 0], [_column(rows, "convergence_s")], ["convergence"], "convergence time (s)"),
        (axes[0, 1], [_column(rows, "mean_error_pct"), _column(rows, "max_error_pct")],
         ["mean |e|", "max |e|"], "SOC error after convergence (%)"),
        (axes[1, 1], [[100 * m for m in _column(rows, "model_mismatch_share")]],
         ["mismatch"], "model-mismatch share of samples (%)"),
    ]
    for ax, data, labels, xlabel in panels:
        for values, label in zip(data, labels, strict=True):
            if values:
                ax.hist(values, bins=min(30, max(5, len(values))), alpha=0.6, label=label)
        ax.set_xlim(left=0)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel(xlabel)
        ax.set_ylabel("logs")
        if len(labels) > 1 and all(data):
            ax.legend()
    ax = axes[1, 0]
    ax.bar(list(status_time), [t / 3600 for t in status_time.values()])
    ax.set_ylabel("time (h)")
    ax.set_title("time in each status", fontsize=10)
    fig.suptitle(f"{sum(r['status'] == 'ok' for r in rows)} of {len(rows)} logs scored")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
