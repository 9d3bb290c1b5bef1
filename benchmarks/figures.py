#!/usr/bin/env python3
"""Figures of the benchmarks' results, as PNGs for the documentation (``docs/figures/``).

Each figure runs the estimators through the functions the benchmarks and ``bms-node
evaluate`` use, and is stamped with the commit it was made on
(:func:`benchmarks.common.code_version`):

- ``table6``: the paper's Table 6 validation profile (simulated cell, true SOC from 10 %,
  estimate from 50 %, sensor noise seed 0: what ``bms-node evaluate`` runs by default),
  estimate ± 2σ against the truth for the three configurations (the paper's Fig. 14),
  ``table6-bands.png``; and the same results drawn by ``bms-node evaluate --plot``'s
  :func:`bms_node.evaluation.plot.plot_results`, ``table6-evaluate.png``;
- ``realcell``: the real CALCE A123 cell, identified by ``bms-node identify`` as
  ``benchmarks/realcell.py`` does, ``ekpf-dpr`` over its six DST cases (true start and cut at
  ≤ 80 % and ≤ 50 %, each from an estimate of 50 % and of 100 %), ``realcell-dst.png``;
- ``dfn``: the PyBaMM DFN LFP cell, identified likewise, ``ekpf-dpr`` from 50 % over
  ``dev_udds_95`` (the benchmark's run) and ``dev_knee_20``, ``dfn-runs.png``;
- ``pack``: a simulated 16-cell pack with a weak cell 5 (``bms-sim --cells 16 --weak-cell 5
  --profile udds --soc0 0.4 --seed 3``, the vcan pack test's pack and its 800 s) written
  as a ``candump -L`` log and scored as ``bms-node evaluate --cells 16`` scores it,
  ``pack-cells.png``.

The real and DFN figures read ``<repo>/../shared/data`` (``--data DIR``), which a clone of
the project does not have; without it those figures are skipped with a message. Each
figure prints its runs' figures (as ``bms-node evaluate`` computes them) and its wall time.
Run from anywhere::

    nice python benchmarks/figures.py [--only table6 realcell dfn pack] [--out DIR]
        [--data DIR] [--jobs N]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))  # draw the tree this file is in

from benchmarks import realcell  # noqa: E402
from benchmarks.common import code_version  # noqa: E402
from bms_node import resources  # noqa: E402
from bms_node.evaluation import metrics  # noqa: E402
from bms_node.evaluation.evaluate import DEFAULT_CONFIGS, Result, evaluate  # noqa: E402
from bms_node.evaluation.inputs import PROFILE_PREFIX, load_recording  # noqa: E402
from bms_node.model import load_cell  # noqa: E402
from bms_node.recording import Recording  # noqa: E402

FIGURES = ("table6", "realcell", "dfn", "pack")
DEFAULT_OUT = ROOT / "docs" / "figures"
SHIPPED = "ekpf-dpr"
TABLE6_SOC0_TRUE, TABLE6_SOC0_EST, SEED = 0.1, 0.5, 0  # bms-node evaluate's defaults
DFN_RUNS = ("dev_udds_95.csv.gz", "dev_knee_20.csv.gz")
PACK_CELLS, PACK_WEAK, PACK_SOC0, PACK_SEED = 16, 5, 0.4, 3  # tests/vcan/test_pack_e2e.py
PACK_SAMPLES = 8000  # its 800 s (the whole UDDS would empty the weak cell)


@dataclass(frozen=True)
class Panel:
    """One run to draw: time (s), true SOC, estimate and its 1σ (fractions)."""

    title: str
    time_s: np.ndarray
    soc_true: np.ndarray
    soc: np.ndarray
    soc_std: np.ndarray
    marks_s: tuple[float, ...] = ()  # vertical lines (e.g. the 2.0 V cut-off), s


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def summary(panel: Panel) -> str:
    """The run's figures as ``bms-node evaluate`` computes them, and its end and 2σ share."""
    m = metrics.compute(panel.time_s, panel.soc, panel.soc_true, panel.soc_std)
    err = 100.0 * (panel.soc - panel.soc_true)
    within = float(np.mean(np.abs(err) <= 200.0 * panel.soc_std))

    def num(value: float | None, fmt: str) -> str:
        return "never" if value is None else format(value, fmt)

    score = ("never converged" if m.convergence_s is None else
             f"converged {m.convergence_s:.0f} s, mean / max {num(m.mean_error_pct, '.2f')} / "
             f"{num(m.max_error_pct, '.2f')} %")
    return (f"{panel.title}: {score}, end "
            f"{err[-1]:+.2f} ± {100.0 * panel.soc_std[-1]:.2f} %, |e| <= 2σ on "
            f"{100.0 * within:.0f} % of the run")


def stamp(fig: Any, version: str) -> None:
    """The commit and the script, bottom right of ``fig``."""
    fig.text(0.995, 0.003, f"bms-node {version} · benchmarks/figures.py", ha="right",
             va="bottom", fontsize=7, color="0.4")


def band_figure(panels: Sequence[Panel], path: Path, title: str, version: str,
                columns: int = 1) -> None:
    """One axis per panel: the true SOC, the estimate and its ± 2σ band; under each, the
    error with the ± 2σ band."""
    plt = _pyplot()
    rows = math.ceil(len(panels) / columns)
    fig, axes = plt.subplots(2 * rows, columns, figsize=(6.2 * columns + 1.5, 3.3 * rows),
                             squeeze=False,
                             gridspec_kw={"height_ratios": [2.2, 1] * rows})
    for k, p in enumerate(panels):
        r, c = divmod(k, columns)
        soc_ax, err_ax = axes[2 * r, c], axes[2 * r + 1, c]
        t_h = (p.time_s - p.time_s[0]) / 3600.0
        two = 200.0 * p.soc_std
        soc_ax.fill_between(t_h, 100 * p.soc - two, 100 * p.soc + two, color="C0", alpha=0.2,
                            lw=0, label="estimate ± 2σ")
        soc_ax.plot(t_h, 100 * p.soc_true, "k", lw=1.3, label="true SOC")
        soc_ax.plot(t_h, 100 * p.soc, "C0", lw=0.9, label="estimate")
        soc_ax.set_ylim(-3, 103)
        soc_ax.set_ylabel("SOC %")
        soc_ax.set_title(p.title, fontsize=9)
        err = 100 * (p.soc - p.soc_true)
        err_ax.fill_between(t_h, -two, two, color="C0", alpha=0.2, lw=0)
        err_ax.plot(t_h, err, "C3", lw=0.8)
        err_ax.axhline(0, color="k", lw=0.5)
        lim = max(3.0, float(np.nanpercentile(np.abs(err), 99.5)) * 1.2)
        err_ax.set_ylim(-lim, lim)
        err_ax.set_ylabel("error %")
        err_ax.set_xlabel("time h")
        for mark in p.marks_s:
            for ax in (soc_ax, err_ax):
                ax.axvline((mark - p.time_s[0]) / 3600.0, color="0.5", ls="--", lw=0.8)
        if k == 0:
            soc_ax.legend(loc="best", fontsize=7)
    for k in range(len(panels), rows * columns):
        r, c = divmod(k, columns)
        axes[2 * r, c].set_visible(False)
        axes[2 * r + 1, c].set_visible(False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.015, 1, 1))
    stamp(fig, version)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _start(recording: Recording) -> float:
    """True SOC at the first sample (fraction)."""
    assert recording.soc_true is not None
    return float(recording.soc_true[0])


def _panel(title: str, result: Result, recording: Recording,
           marks_s: tuple[float, ...] = ()) -> Panel:
    assert recording.soc_true is not None
    t = result.trace
    return Panel(title, t.time_s, recording.soc_true, t.soc, t.soc_std, marks_s)


def table6(out: Path, version: str, jobs: int, data: Path) -> list[str]:
    """Table 6, the three configurations (``bms-node evaluate``'s default run)."""
    from bms_node.evaluation.plot import plot_results

    recording = load_recording(PROFILE_PREFIX + "validation", soc0_true=TABLE6_SOC0_TRUE,
                               seed=SEED)
    cell = load_cell(resources.cell_path())
    results = _parallel(jobs, [(evaluate, ([c], cell, recording, TABLE6_SOC0_EST, SEED))
                               for c in DEFAULT_CONFIGS])
    results = [r for (r,) in results]
    panels = [_panel(r.config.name, r, recording) for r in results]
    band_figure(panels, out / "table6-bands.png", "Table 6 profile, simulated cell: true "
                f"SOC from {100 * TABLE6_SOC0_TRUE:.0f} %, estimate from "
                f"{100 * TABLE6_SOC0_EST:.0f} %, noise seed {SEED}", version)
    plot_results(results, recording, out / "table6-evaluate.png",
                 title=f"bms-node evaluate --plot (Table 6, start 50 %) · bms-node {version}")
    return [summary(p) for p in panels]


def realcell_dst(out: Path, version: str, jobs: int, data: Path) -> list[str]:
    """The real A123 cell's DST cases, ``ekpf-dpr``."""
    with tempfile.TemporaryDirectory(prefix="figures-") as scratch:
        cell = realcell.identify_cell(realcell.CALCE, data, Path(scratch))
    recording = realcell.read_recording(data / realcell.CALCE_DIR / realcell.DST)
    cases = realcell.dst_cases(recording)
    runs = _parallel(jobs, [(evaluate, ([SHIPPED], cell.params, c.recording, c.soc0_est))
                            for c in cases])
    panels = []
    for case, (result,) in zip(cases, runs, strict=True):
        rec = case.recording
        k = realcell.cutoff_index(rec.voltage_v)
        marks = () if k is None else (float(rec.time_s[k]),)
        panels.append(_panel(f"DST, true {100 * case.soc0_true:.0f} % → estimate "
                             f"{100 * case.soc0_est:.0f} %", result, rec, marks))
    band_figure(panels, out / "realcell-dst.png",
                f"Real A123 18650 (CALCE), {SHIPPED} on its identified cell file; dashed: "
                "the 2.0 V cut-off", version, columns=2)
    return [summary(p) for p in panels]


def dfn_runs(out: Path, version: str, jobs: int, data: Path) -> list[str]:
    """The DFN cell's two drive runs, ``ekpf-dpr`` from 50 %."""
    with tempfile.TemporaryDirectory(prefix="figures-") as scratch:
        cell = realcell.identify_cell(realcell.DFN, data, Path(scratch))
    recordings = [realcell.read_recording(data / realcell.DFN_DIR / name) for name in DFN_RUNS]
    runs = _parallel(jobs, [(evaluate, ([SHIPPED], cell.params, rec, realcell.DFN_EST_START))
                            for rec in recordings])
    panels = [_panel(f"{name.split('.')[0]}: true {100 * _start(rec):.0f} % → estimate "
                     f"{100 * realcell.DFN_EST_START:.0f} %", result, rec)
              for name, rec, (result,) in zip(DFN_RUNS, recordings, runs, strict=True)]
    band_figure(panels, out / "dfn-runs.png",
                f"PyBaMM DFN LFP 26650, {SHIPPED} on its identified cell file", version)
    return [summary(p) for p in panels]


def pack_cells(out: Path, version: str, jobs: int, data: Path) -> list[str]:
    """A 16-cell pack's cells and pack SOC, as ``bms-node evaluate --cells 16`` scores a log."""
    import can

    from bms_node.can.pack_codec import PackCodec
    from bms_node.estimation import load_config
    from bms_node.evaluation.pack import evaluate_pack_log
    from bms_node.service.config import load_config as load_node_config
    from sim import pack as sim_pack
    from sim.cell import load_params
    from sim.node import SeriesPackNode

    cells = sim_pack.draw_cells(PACK_CELLS, PACK_SOC0, seed=PACK_SEED,
                                spread=sim_pack.PackSpread(weak_cell=PACK_WEAK - 1))
    rec = sim_pack.simulate_pack("udds", cells, seed=PACK_SEED, samples=PACK_SAMPLES)
    node = SeriesPackNode(_NoBus(), PackCodec(PACK_CELLS), rec,  # type: ignore[arg-type]
                          load_params().capacity_ah * cells.capacity_factor)
    with tempfile.TemporaryDirectory(prefix="figures-") as scratch:
        log = Path(scratch) / "pack.log"
        with can.CanutilsLogWriter(str(log), channel="vcan0") as writer:
            for k in range(len(rec.time_s)):
                for j, frame in enumerate(node.frames(k)):
                    frame.timestamp = 1e9 + 0.1 * k + 1e-5 * j
                    frame.channel = "vcan0"
                    writer.on_message_received(frame)
        result = evaluate_pack_log(log, load_config(SHIPPED), load_cell(resources.cell_path()),
                                   PACK_CELLS, load_node_config(resources.node_yaml_path()),
                                   soc0=TABLE6_SOC0_EST, seed=SEED)
    plt = _pyplot()
    fig, (cell_ax, err_ax, pack_ax) = plt.subplots(3, 1, figsize=(10, 9), sharex=True,
                                                   gridspec_kw={"height_ratios": [2, 1.4, 2]})
    t_min = (result.time_s - result.time_s[0]) / 60.0
    weak = PACK_WEAK - 1
    for c in range(PACK_CELLS):
        color, lw = ("C3", 1.2) if c == weak else ("0.55", 0.6)
        cell_ax.plot(t_min, 100 * result.soc_true[:, c], color="k" if c == weak else "0.8",
                     lw=lw)
        cell_ax.plot(t_min, 100 * result.soc[:, c], color=color, lw=lw, ls="--")
        err_ax.plot(t_min, 100 * (result.soc[:, c] - result.soc_true[:, c]), color=color, lw=lw)
    two_weak = 200 * result.soc_std[:, weak]
    err_ax.fill_between(t_min, -two_weak, two_weak, color="C3", alpha=0.12, lw=0)
    err_ax.axhline(0, color="k", lw=0.5)
    cell_ax.set_ylabel("cell SOC %")
    cell_ax.set_title(f"each cell: truth solid, estimate dashed; cell {PACK_WEAK} (weak: "
                      "×0.85 capacity, ×1.3 resistance) in red", fontsize=9)
    err_ax.set_ylabel("cell error %")
    err_ax.set_title(f"each cell's error; band: cell {PACK_WEAK}'s ± 2σ", fontsize=9)
    two = 200 * result.pack_soc_std
    pack_ax.fill_between(t_min, 100 * result.pack_soc - two, 100 * result.pack_soc + two,
                         color="C0", alpha=0.2, lw=0, label="pack SOC ± 2σ")
    pack_ax.plot(t_min, 100 * result.pack_soc_true, "k", lw=1.3, label="true usable pack SOC")
    pack_ax.plot(t_min, 100 * result.pack_soc, "C0", lw=0.9, label="pack SOC (BMS_PackSOC)")
    pack_ax.set_ylabel("pack SOC %")
    pack_ax.set_xlabel("time min")
    pack_ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"{PACK_CELLS}-cell pack, {PACK_SAMPLES / 10:.0f} s of UDDS from "
                 f"{100 * PACK_SOC0:.0f} % (seed {PACK_SEED}), {SHIPPED} from "
                 f"{100 * TABLE6_SOC0_EST:.0f} %, as bms-node evaluate --cells {PACK_CELLS}",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.015, 1, 1))
    stamp(fig, version)
    fig.savefig(out / "pack-cells.png", dpi=110)
    plt.close(fig)
    lines = [summary(Panel(f"cell {c + 1}", result.time_s, result.soc_true[:, c],
                           result.soc[:, c], result.soc_std[:, c]))
             for c in range(PACK_CELLS)]
    lines.append(summary(Panel("pack", result.time_s, result.pack_soc_true, result.pack_soc,
                               result.pack_soc_std)))
    lines.append(f"lowest cell at the end: cell {int(result.min_cell[-1]) + 1}")
    return lines


class _NoBus:
    """SeriesPackNode only makes frames here; nothing is sent."""

    def send(self, *_: object) -> None:
        raise AssertionError("no bus here")


def _parallel(jobs: int, calls: Sequence[tuple[Callable[..., Any], tuple]]) -> list[Any]:
    """``fn(*args)`` of each call, in order; ``jobs`` > 1 runs them in that many processes."""
    if jobs <= 1:
        return [fn(*args) for fn, args in calls]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(fn, *args) for fn, args in calls]
        return [f.result() for f in futures]


MAKERS: dict[str, Callable[[Path, str, int, Path], list[str]]] = {
    "table6": table6, "realcell": realcell_dst, "dfn": dfn_runs, "pack": pack_cells}
NEEDS_DATA = {"realcell": realcell.CALCE_DIR, "dfn": realcell.DFN_DIR}


def main(argv: Sequence[str] | None = None) -> int:
    """Make the chosen figures; 0 if every one was made, 1 if one was skipped or failed."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="+", choices=FIGURES, default=list(FIGURES),
                   metavar="FIGURE", help=f"figures to make (default all: {' '.join(FIGURES)})")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT,
                   help="output directory (default docs/figures/ of this tree)")
    p.add_argument("--data", type=Path,
                   help=f"shared data directory (default {realcell.DEFAULT_DATA})")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel processes (default 1)")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    version = code_version(ROOT)
    data = args.data or realcell.DEFAULT_DATA
    print(f"figures of bms-node {version} into {args.out}")
    status = 0
    total = time.perf_counter()
    for name in args.only:
        if name in NEEDS_DATA and not (data / NEEDS_DATA[name]).is_dir():
            print(f"{name}: skipped: {data / NEEDS_DATA[name]} not found (--data DIR)")
            status = 1
            continue
        start = time.perf_counter()
        try:
            lines = MAKERS[name](args.out, version, args.jobs, data)
        except realcell.BenchmarkError as exc:
            print(f"{name}: failed: {exc}")
            status = 1
            continue
        print(f"{name} ({time.perf_counter() - start:.0f} s):")
        for line in lines:
            print(f"  {line}")
    print(f"done in {time.perf_counter() - total:.0f} s")
    return status


if __name__ == "__main__":
    sys.exit(main())
