#!/usr/bin/env python3
"""Real cells: the estimators on cells identified from their own test files.

Two cells from ``<repo>/../shared/data`` (``--data DIR`` elsewhere; the data are not part
of the project):

- ``calce``: a real A123 APR18650M1A LFP cell (CALCE): identified by ``bms-node identify``
  from ``dst.csv`` (a drive schedule), ``cc_cycle.csv`` and ``ocv_charge.csv``; scored on
  ``dst.csv`` from its true start (100 %) and cut to start at the first sample with true
  SOC ≤ 80 % and ≤ 50 %, each with the estimator started at 50 % and at 100 %;
- ``dfn``: a PyBaMM DFN LFP cell: identified from its pulse, constant-current (all six) and
  C/20 tests; scored on ``dev_udds_95.csv.gz`` (true start 95 %) from 50 %.

Identification runs ``python -m bms_node identify`` as a subprocess, exactly as a user
would, so the benchmark tracks whatever identify becomes; ``--calce-cell`` / ``--dfn-cell``
give a cell file instead (e.g. ``../shared/data/calce-a123/reference-cell.yaml``). Every
run keeps the recording's raw samples (irregular sampling: dt from the time column).

Metrics are :mod:`bms_node.evaluation.metrics`'s, as ``bms-node evaluate`` prints them
(definitions under the table). The targets are printed PASS/FAIL; the exit status is 0
whatever they say (non-zero only on errors). Run from the repository root::

    nice python benchmarks/realcell.py --jobs 2 [--calce-cell PATH] [--dfn-cell PATH]
        [--skip-dfn] [--config NAME ...] [--data DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))  # benchmark the tree this file is in

from benchmarks.common import code_version  # noqa: E402
from bms_node.estimation import EstimatorConfigError  # noqa: E402
from bms_node.evaluation import metrics  # noqa: E402
from bms_node.evaluation.evaluate import DEFAULT_CONFIGS, evaluate  # noqa: E402
from bms_node.model import CellFileError, load_cell  # noqa: E402
from bms_node.model.params import CellParams  # noqa: E402
from bms_node.recording import Recording, RecordingError, read_csv  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data"
CALCE, DFN = "calce", "dfn"
CALCE_DIR, DFN_DIR = "calce-a123", "dfn-lfp"
DST, UDDS = "dst.csv", "dev_udds_95.csv.gz"
DST_CUTS = (None, 0.80, 0.50)  # None: the block's true start (100 %)
DST_EST_STARTS = (0.50, 1.00)
DFN_EST_START = 0.50
CUTOFF_V = 2.0  # the real cell's discharge cut-off
CUTOFF_TOL_V = 0.01  # a sample at most this far above CUTOFF_V counts as reaching it
OFF_START = 0.02  # |estimator start − true start| above this is an "off start" (fraction)
IDENTIFY_TIMEOUT_S = 3600.0


class BenchmarkError(RuntimeError):
    """An input is missing or malformed, or identify failed; the message is one line."""


@dataclass(frozen=True)
class Cell:
    """A cell file the estimators run on and how it was obtained.

    ``command``: the identify command (None: given with ``--calce-cell``/``--dfn-cell``);
    ``identify_s``: its wall time (s).
    """

    name: str
    path: str
    params: CellParams
    command: str | None
    identify_s: float | None


@dataclass(frozen=True)
class Case:
    """One recording (already cut) the estimators run over, from ``soc0_est`` (fraction)."""

    cell: str
    name: str
    recording: Recording
    soc0_est: float

    @property
    def soc0_true(self) -> float:
        """True SOC at the first sample (fraction)."""
        return float(self.recording.soc_true[0])


@dataclass(frozen=True)
class Row:
    """One configuration on one case.

    ``metrics``: after convergence (as ``bms-node evaluate``); ``whole_run``: the same over
    every sample (band ∞). Errors are signed, in SOC percentage points: ``cutoff_error_pct``
    at the cut-off sample (:func:`cutoff_index`; None if the voltage never reaches it),
    ``end_error_pct``/``end_soc_std_pct`` at the last sample; ``mismatch_share``: samples
    flagged as model mismatch (0..1); ``elapsed_s``: the estimator's wall time.
    """

    cell: str
    case: str
    config: str
    soc0_true: float
    soc0_est: float
    samples: int
    metrics: metrics.Metrics
    whole_run: metrics.Metrics
    cutoff_time_s: float | None
    cutoff_error_pct: float | None
    end_error_pct: float
    end_soc_std_pct: float
    mismatch_share: float
    elapsed_s: float

    @property
    def off_start(self) -> bool:
        """The estimator starts more than :data:`OFF_START` from the truth."""
        return abs(self.soc0_est - self.soc0_true) > OFF_START


def data_dir(path: Path | None) -> Path:
    """The shared data directory (``<repo>/../shared/data`` unless given); raises
    :class:`BenchmarkError` if it is not there."""
    path = DEFAULT_DATA if path is None else path
    if not path.is_dir():
        raise BenchmarkError(f"no shared data at {path} (a clone has no ../shared; "
                             "give --data DIR)")
    return path


def _existing(paths: Sequence[Path]) -> list[Path]:
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise BenchmarkError(f"missing data file(s): {', '.join(missing)}")
    return list(paths)


def identify_args(cell: str, data: Path, output: Path) -> list[str]:
    """The ``bms-node identify`` arguments for ``cell`` (``calce`` or ``dfn``)."""
    if cell == CALCE:
        d = data / CALCE_DIR
        drive, cc, ocv = _existing([d / DST, d / "cc_cycle.csv", d / "ocv_charge.csv"])
        return ["identify", "--drive", str(drive), "--cc", str(cc), "--ocv", str(ocv),
                "-o", str(output)]
    d = data / DFN_DIR
    pulse = _existing([d / "id_pulse_discharge.csv.gz", d / "id_pulse_charge.csv.gz"])
    cc = sorted(d.glob("id_cc_*.csv.gz"))
    if len(cc) != 6:
        raise BenchmarkError(f"{d}: expected 6 id_cc_*.csv.gz files, found {len(cc)}")
    ocv = _existing([d / "id_ocv_c20_discharge.csv.gz", d / "id_ocv_c20_charge.csv.gz"])
    return ["identify", "--pulse", *map(str, pulse), "--cc", *map(str, cc),
            "--ocv", *map(str, ocv), "-o", str(output)]


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else "(no output)"


def _load(name: str, path: Path, command: str | None, identify_s: float | None) -> Cell:
    try:
        params = load_cell(path)
    except CellFileError as exc:
        raise BenchmarkError(f"{name} cell: {_last_line(str(exc))}") from None
    return Cell(name, str(path), params, command, identify_s)


def identify_cell(cell: str, data: Path, out_dir: Path) -> Cell:
    """Identify ``cell`` with ``python -m bms_node identify`` (a subprocess, cwd the
    repository root) into ``out_dir/<cell>.yaml``; raises :class:`BenchmarkError` with
    identify's last error line."""
    output = out_dir / f"{cell}.yaml"
    args = identify_args(cell, data, output)
    command = [sys.executable, "-m", "bms_node", *args]
    start = time.perf_counter()
    try:
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True,
                              timeout=IDENTIFY_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise BenchmarkError(f"identify ({cell}) did not finish in "
                             f"{IDENTIFY_TIMEOUT_S:.0f} s") from None
    if done.returncode != 0:
        skip = " or --skip-dfn" if cell == DFN else ""
        raise BenchmarkError(f"identify ({cell}) failed (exit {done.returncode}): "
                             f"{_last_line(done.stderr or done.stdout)} "
                             f"(--{cell}-cell PATH{skip} runs without identifying)")
    return _load(cell, output, "bms-node " + " ".join(args), time.perf_counter() - start)


def get_cells(given: dict[str, Path | None], data: Path, out_dir: Path,
              jobs: int) -> dict[str, Cell]:
    """Each cell in ``given`` (name → cell file, None: identify it into ``out_dir``),
    identifications run ``jobs`` at a time."""
    def one(name: str) -> Cell:
        path = given[name]
        return identify_cell(name, data, out_dir) if path is None else _load(
            name, path, None, None)

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return dict(zip(given, pool.map(one, given), strict=True))


def read_recording(path: Path) -> Recording:
    """A recording CSV (plain or ``.csv.gz``) that must have a ``soc_true`` column."""
    recording = read_csv(path)
    if recording.soc_true is None:
        raise RecordingError(f"{path}: no soc_true column (the benchmark scores against it)")
    return recording


def cut_at_soc(recording: Recording, soc: float) -> Recording:
    """``recording`` from its first sample with true SOC ≤ ``soc`` (fraction) on."""
    hits = np.flatnonzero(recording.soc_true <= soc)
    if not hits.size:
        raise BenchmarkError(f"{recording.source}: true SOC never reaches {100 * soc:g} %")
    return recording.slice(int(hits[0]), len(recording))


def cutoff_index(voltage_v: np.ndarray, cutoff_v: float = CUTOFF_V,
                 tol_v: float = CUTOFF_TOL_V) -> int | None:
    """The first sample with voltage ≤ ``cutoff_v`` + ``tol_v`` (V); None if there is none."""
    hits = np.flatnonzero(voltage_v <= cutoff_v + tol_v)
    return int(hits[0]) if hits.size else None


def dst_cases(recording: Recording) -> list[Case]:
    """The real cell's DST cases: true start, cut at ≤ 80 % and ≤ 50 %, each from every
    estimator start of :data:`DST_EST_STARTS`."""
    out = []
    for cut in DST_CUTS:
        rec = recording if cut is None else cut_at_soc(recording, cut)
        name = "dst-full" if cut is None else f"dst-{100 * cut:.0f}"
        out += [Case(CALCE, name, rec, est) for est in DST_EST_STARTS]
    return out


def run_case(case: Case, config: str, cell: CellParams) -> Row:
    """Run ``config`` over ``case`` on ``cell`` and score it."""
    rec = case.recording
    (result,) = evaluate([config], cell, rec, case.soc0_est)
    t = result.trace
    error = 100.0 * (t.soc - rec.soc_true)
    whole = metrics.compute(t.time_s, t.soc, rec.soc_true, t.soc_std, band_pct=math.inf)
    k = cutoff_index(rec.voltage_v)
    return Row(case.cell, case.name, result.config.name, case.soc0_true, case.soc0_est,
               len(rec), result.metrics, whole,
               None if k is None else float(t.time_s[k] - t.time_s[0]),
               None if k is None else float(error[k]), float(error[-1]),
               float(100.0 * t.soc_std[-1]), t.mismatch_share, result.elapsed_s)


def run_benchmark(cases: Sequence[Case], configs: Sequence[str], cells: dict[str, Cell],
                  jobs: int = 1) -> list[Row]:
    """A row per case × config (case-major); ``jobs`` > 1 runs them in that many processes,
    the longest recordings first."""
    tasks = [(c, cfg) for c in cases for cfg in configs]
    if jobs <= 1:
        return [run_case(c, cfg, cells[c.cell].params) for c, cfg in tasks]
    order = sorted(range(len(tasks)), key=lambda i: -len(tasks[i][0].recording))
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {i: pool.submit(run_case, tasks[i][0], tasks[i][1],
                                  cells[tasks[i][0].cell].params) for i in order}
        return [futures[i].result() for i in range(len(tasks))]


def voltage_information(case: Case, cell: Cell, window_s: float = 1800.0) -> dict:
    """What the voltage can tell in the case's first ``window_s`` (s): the true SOC's start
    and end there (fractions) and the span of the cell file's OCV along it (V), i.e. how far
    apart the rested voltages of the SOCs it passes lie."""
    rec = case.recording
    inside = rec.time_s - rec.time_s[0] <= window_s
    soc = rec.soc_true[inside]
    ocv = np.interp(soc, cell.params.soc_axis, cell.params.ocv_v)
    return {"cell": case.cell, "case": case.name, "window_s": window_s,
            "soc_start": float(soc[0]), "soc_end": float(soc[-1]),
            "ocv_span_v": float(ocv.max() - ocv.min())}


def key_parameters(cell: Cell) -> dict[str, float]:
    """Capacity (Ah), Rb, Rp,t (Ω), Cp (F), τ = Rp,t·Cp (s) at 50 % SOC, rb_step_ratio, and
    any hysteresis half-gap (V) the cell file has (a top-level key naming ``half_gap`` or
    ``hyst``; a table is read at 50 % SOC)."""
    p = cell.params

    def at50(table: Sequence[float]) -> float:
        return float(np.interp(0.5, p.soc_axis, table))

    out = {"capacity_ah": p.capacity_ah, "rb_ohm_50": at50(p.rb_ohm),
           "rpt_ohm_50": at50(p.rpt_ohm), "cp_f_50": at50(p.cp_f),
           "tau_s_50": at50(p.rpt_ohm) * at50(p.cp_f), "rb_step_ratio": p.rb_step_ratio}
    raw = yaml.safe_load(Path(cell.path).read_text())
    for key, value in raw.items():
        if "half_gap" in key or "hyst" in key:
            out[key] = at50(value) if isinstance(value, list) else float(value)
    return out


@dataclass(frozen=True)
class Target:
    """One target check for one configuration: what, PASS or not, the figures behind it."""

    target: str
    config: str
    passed: bool
    detail: str


def _f(value: float | None, fmt: str = ".2f", unit: str = " %") -> str:
    return "—" if value is None else f"{value:{fmt}}{unit}"


def _full_start(rows: Sequence[Row]) -> list[Target]:
    out = []
    for r in rows:
        if r.cell == CALCE and r.case == "dst-full" and not r.off_start:
            m = r.metrics
            ok = m.mean_error_pct is not None and m.mean_error_pct <= 1.0 \
                and m.max_error_pct <= 2.0
            out.append(Target("real, true full start: mean ≤ 1.0 %, max ≤ 2.0 %", r.config,
                              ok, f"mean {_f(m.mean_error_pct)}, max {_f(m.max_error_pct)}"))
    return out


def _off_starts(rows: Sequence[Row]) -> list[Target]:
    out = []
    for config in dict.fromkeys(r.config for r in rows):
        mine = [r for r in rows if r.cell == CALCE and r.config == config and r.off_start]
        if not mine:
            continue
        ok = [r for r in mine if r.cutoff_error_pct is not None
              and abs(r.cutoff_error_pct) <= 3.0 and r.whole_run.within_2sigma >= 0.9]
        worst = max((abs(r.cutoff_error_pct) for r in mine if r.cutoff_error_pct is not None),
                    default=None)
        share = min(r.whole_run.within_2sigma for r in mine)
        out.append(Target("real, off starts: |e| ≤ 3 % at cut-off, |e| ≤ 2σ ≥ 90 %", config,
                          len(ok) == len(mine),
                          f"{len(ok)}/{len(mine)} runs; worst |e| at cut-off {_f(worst)}, "
                          f"lowest |e|≤2σ {100 * share:.0f} %"))
    return out


def _dfn(rows: Sequence[Row]) -> list[Target]:
    out = []
    for r in rows:
        if r.cell == DFN:
            m, share = r.metrics, r.whole_run.within_2sigma
            ok = m.convergence_s is not None and m.convergence_s <= 1800.0 \
                and m.mean_error_pct <= 1.0 and m.max_error_pct <= 2.5 and share >= 0.9
            out.append(Target("DFN: converged ≤ 1800 s, mean ≤ 1.0 %, max ≤ 2.5 %, "
                              "|e| ≤ 2σ ≥ 90 %", r.config, ok,
                              f"conv {_f(m.convergence_s, '.0f', ' s')}, "
                              f"mean {_f(m.mean_error_pct)}, max {_f(m.max_error_pct)}, "
                              f"|e|≤2σ {100 * share:.0f} %"))
    return out


def check_targets(rows: Sequence[Row]) -> list[Target]:
    """The issue-10 targets, per configuration (see :data:`TARGET_NOTES`)."""
    return [*_full_start(rows), *_off_starts(rows), *_dfn(rows)]


TARGET_NOTES = (
    "Targets: 'true full start' = dst-full with the estimator at 100 %, mean/max after "
    "convergence (— = FAIL);",
    f"'off starts' = the real-cell runs whose estimator start is > {100 * OFF_START:g} % "
    "from the true start; DFN 2σ share over",
    "the whole run. Exit status 0 whatever they say.",
)


def dpr_vs_thevenin(rows: Sequence[Row]) -> dict[str, dict[str, float]] | None:
    """Per config of ``ekf-dpr``/``ekf-thevenin``, over the real cell's runs: the mean of
    the whole-run mean |e| (%), of the whole-run |e| ≤ 2σ share, and of |e| at cut-off (%).
    None unless both ran."""
    out = {}
    for config in ("ekf-dpr", "ekf-thevenin"):
        mine = [r for r in rows if r.cell == CALCE and r.config == config]
        if not mine:
            return None
        out[config] = {
            "runs": len(mine),
            "mean_abs_error_pct": float(np.mean([r.whole_run.mean_error_pct for r in mine])),
            "within_2sigma": float(np.mean([r.whole_run.within_2sigma for r in mine])),
            "abs_cutoff_error_pct": float(np.mean([abs(r.cutoff_error_pct) for r in mine
                                                   if r.cutoff_error_pct is not None])),
        }
    return out


def format_table(rows: Sequence[Row]) -> str:
    """One line per row and the definitions underneath."""
    header = (f"{'cell':<5} {'case':<9} {'config':<13} {'true0':>5} {'est0':>4} "
              f"{'conv s':>6} {'mean %':>6} {'max %':>6} {'|e|cut':>6} {'|e|end':>6} "
              f"{'|e|≤2σ':>6} {'flag':>4} {'σ end':>5} {'run s':>6}")
    lines = [header, "-" * len(header)]
    for r in rows:
        m = r.metrics
        cut = None if r.cutoff_error_pct is None else abs(r.cutoff_error_pct)
        lines.append(
            f"{r.cell:<5} {r.case:<9} {r.config:<13} {100 * r.soc0_true:>5.1f} "
            f"{100 * r.soc0_est:>4.0f} {_f(m.convergence_s, '.0f', ''):>6} "
            f"{_f(m.mean_error_pct, '.2f', ''):>6} {_f(m.max_error_pct, '.2f', ''):>6} "
            f"{_f(cut, '.2f', ''):>6} {abs(r.end_error_pct):>6.2f} "
            f"{100 * r.whole_run.within_2sigma:>5.0f}% {100 * r.mismatch_share:>3.0f}% "
            f"{r.end_soc_std_pct:>5.2f} {r.elapsed_s:>6.1f}")
    lines += [
        "",
        "e = estimate − true SOC (percentage points), σ = the filter's 1σ; true0, est0: true "
        "and estimator start SOC (%).",
        f"conv s: first time |e| < {metrics.BAND_PCT:g} % that holds {metrics.HOLD_S:g} s or "
        "to the end (— = never); mean %, max %: of |e| from then on",
        "(bms_node.evaluation.metrics, as `bms-node evaluate`). |e|cut: |e| at the cut-off "
        f"sample, the first with voltage ≤ {CUTOFF_V:.1f} V",
        f"+ {1000 * CUTOFF_TOL_V:g} mV (dst: the last DST sample, before the final rest; "
        "— = never reached). |e|end: |e| at the last sample.",
        "|e|≤2σ: share of samples over the whole run (≈ 95 % if σ is honest). flag: share of "
        "samples flagged as model mismatch.",
        "σ end: 1σ at the last sample (%). run s: the estimator's wall time for the run.",
    ]
    return "\n".join(lines)


def _cell_line(cell: dict) -> str:
    p = cell["parameters"]
    extra = "".join(f", {k} {v:.4g}" for k, v in p.items()
                    if "half_gap" in k or "hyst" in k)
    how = ("given" if cell["command"] is None
           else f"identified in {cell['identify_s']:.1f} s")
    return (f"  {cell['name']}: {cell['path']} ({how}): Q {p['capacity_ah']:.4f} Ah, at 50 %: "
            f"Rb {1000 * p['rb_ohm_50']:.1f} mΩ, Rp,t {1000 * p['rpt_ohm_50']:.1f} mΩ, "
            f"Cp {p['cp_f_50']:.0f} F (τ {p['tau_s_50']:.1f} s), rb_step_ratio "
            f"{p['rb_step_ratio']:.3f}{extra}")


def format_report(report: dict) -> str:
    """The text form of a run (the ``--json`` dict)."""
    rows = [Row(**{**r, "metrics": metrics.Metrics(**r["metrics"]),
                   "whole_run": metrics.Metrics(**r["whole_run"])}) for r in report["rows"]]
    lines = [f"real cells — code {report['code']}, data {report['data']}", "cells:"]
    lines += [_cell_line(c) for c in report["cells"]]
    lines += [f"  {c['command']}" for c in report["cells"] if c["command"]]
    lines += [f"  {s}" for s in report["skipped"]]
    lines += ["", format_table(rows)]
    versus = report["dpr_vs_thevenin"]
    if versus:
        d, t = versus["ekf-dpr"], versus["ekf-thevenin"]
        lines += ["", f"DPR vs Thevenin, real cell (mean over its {d['runs']} runs, whole run): "
                  f"mean |e| {d['mean_abs_error_pct']:.2f} vs {t['mean_abs_error_pct']:.2f} %, "
                  f"|e|≤2σ {100 * d['within_2sigma']:.0f} vs {100 * t['within_2sigma']:.0f} %, "
                  f"|e| at cut-off {d['abs_cutoff_error_pct']:.2f} vs "
                  f"{t['abs_cutoff_error_pct']:.2f} % (ekf-dpr vs ekf-thevenin)"]
    info = report.get("voltage_information", [])
    if info:
        lines += ["", "voltage information (the cell file's OCV along the true SOC in each run's "
                  "first 1800 s: how far apart the rested voltages of the SOCs it passes lie):"]
        lines += [f"  {v['cell']:5s} {v['case']:9s} true SOC {100 * v['soc_start']:5.1f} → "
                  f"{100 * v['soc_end']:5.1f} %, OCV span {1000 * v['ocv_span_v']:6.1f} mV"
                  for v in info]
    if report["targets"]:
        lines += ["", "targets:"]
        lines += [f"  {'PASS' if t['passed'] else 'FAIL'}  {t['config']:<13} {t['target']}: "
                  f"{t['detail']}" for t in report["targets"]]
        lines += [f"  {note}" for note in TARGET_NOTES]
    lines += ["", f"total wall time {report['wall_s']:.1f} s ({len(rows)} runs, "
              f"jobs {report['jobs']})"]
    return "\n".join(lines)


def build_report(args: argparse.Namespace, scratch: Path) -> dict:
    """Identify (or load) the cells, run every case × config, score; the ``--json`` dict."""
    start = time.perf_counter()
    data = data_dir(args.data)
    given: dict[str, Path | None] = {CALCE: args.calce_cell}
    skipped = []
    if args.skip_dfn:
        skipped.append("dfn: skipped (--skip-dfn)")
    else:
        given[DFN] = args.dfn_cell
    cells_dir = scratch if args.cells_dir is None else args.cells_dir
    cells_dir.mkdir(parents=True, exist_ok=True)
    cells = get_cells(given, data, cells_dir, args.jobs)
    cases = dst_cases(read_recording(_existing([data / CALCE_DIR / DST])[0]))
    if DFN in cells:
        udds = read_recording(_existing([data / DFN_DIR / UDDS])[0])
        cases.append(Case(DFN, "udds-95", udds, DFN_EST_START))
    rows = run_benchmark(cases, args.config, cells, args.jobs)
    return {
        "code": code_version(ROOT), "data": str(data), "jobs": args.jobs,
        "band_pct": metrics.BAND_PCT, "hold_s": metrics.HOLD_S, "cutoff_v": CUTOFF_V,
        "cutoff_tol_v": CUTOFF_TOL_V,
        "cells": [{"name": c.name, "path": c.path, "command": c.command,
                   "identify_s": c.identify_s, "parameters": key_parameters(c)}
                  for c in cells.values()],
        "skipped": skipped,
        "rows": [{**asdict(r), "metrics": r.metrics.to_dict(),
                  "whole_run": r.whole_run.to_dict()} for r in rows],
        "dpr_vs_thevenin": dpr_vs_thevenin(rows),
        "voltage_information": [voltage_information(c, cells[c.cell]) for c in
                                {(c.cell, c.name): c for c in cases}.values()],
        "targets": [asdict(t) for t in check_targets(rows)],
        "wall_s": time.perf_counter() - start,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code (0 whatever the targets say; 2 on errors)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", nargs="+", default=list(DEFAULT_CONFIGS), metavar="NAME|PATH",
                   help=f"estimator configurations (default: {' '.join(DEFAULT_CONFIGS)})")
    p.add_argument("--data", type=Path,
                   help=f"shared data directory (default {DEFAULT_DATA})")
    p.add_argument("--calce-cell", type=Path, metavar="PATH",
                   help="use this cell file for the real cell instead of identifying it")
    p.add_argument("--dfn-cell", type=Path, metavar="PATH",
                   help="use this cell file for the DFN cell instead of identifying it")
    p.add_argument("--cells-dir", type=Path, metavar="DIR",
                   help="write the identified cell files (calce.yaml, dfn.yaml) here "
                        "(default: a temporary directory, removed at the end)")
    p.add_argument("--skip-dfn", action="store_true", help="leave the DFN cell out")
    p.add_argument("--jobs", type=int, default=1,
                   help="identifications and runs in parallel processes (default 1)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    try:
        with tempfile.TemporaryDirectory(prefix="realcell-") as scratch:
            report = build_report(args, Path(scratch))
    except (BenchmarkError, RecordingError, EstimatorConfigError) as exc:
        print(f"realcell: {_last_line(str(exc))}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
