#!/usr/bin/env python3
"""How far the voltage can take an honest EKPF-DPR on the simulated cell's flat plateau.

The shipped ``ekpf-dpr`` allows 40 mV of slow model error (its voltage-bias state; the real
LFP cell needs it). This script runs three scenarios against two simulated cells and a few
bias σ to show what the plateau gives back when the model error shrinks:

- cells: ``simulated`` (``sim/cells/lfp-8ah-sim.yaml`` as shipped: 5 mV one-state
  hysteresis and an 800 s RC branch, which the cell file's identified slow branch follows)
  and ``known-slow`` (the same cell without its hysteresis and its 800 s branch, the cell
  file without its slow branch: what the estimator would see if it modelled both
  exactly);
- scenarios: ``table6`` (the validation profile from 10 %, estimator at 50 %; convergence
  and mean/max after it as ``bms-node evaluate``), ``demo-udds`` (one UDDS from 90 %, the
  estimator started from the first, loaded voltage as the demo does; error ± σ at the end,
  1369 s), ``demo-park`` (the same UDDS, then parked as ``bms-sim`` plays it by default:
  600 s at 0 A; error ± σ at 1800 s of profile time) and ``start-30a`` (no state, first
  sample at −30 A from 90 %: 60 s at −30 A, 600 s of UDDS, 600 s rest; error ± σ at the end
  of the rest);
- ``process_noise.bias_std_v``: the shipped 40 mV and smaller values (``--bias-mv``).

Every row also gives |e| ≤ 2σ over the run and the time its error ± σ is taken at. The
estimator's cell file is the shipped ``lfp-8ah`` (identified from the full simulated cell)
in every row, without its slow branch on ``known-slow``. Run from the repository root::

    nice python benchmarks/ceiling.py --jobs 2 [--bias-mv 40 10 3] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))  # benchmark the tree this file is in

from benchmarks.common import code_version  # noqa: E402
from bms_node.estimation import Estimator, load_config  # noqa: E402
from bms_node.evaluation import metrics  # noqa: E402
from bms_node.evaluation.run import run  # noqa: E402
from bms_node.model import load_cell  # noqa: E402
from bms_node.recording import Recording  # noqa: E402
from bms_node.resources import cell_path  # noqa: E402
from sim import profiles  # noqa: E402
from sim.cell import SimCellParams, load_params  # noqa: E402
from sim.node import PARK_S  # noqa: E402
from sim.scenario import make_recording  # noqa: E402

CELLS = ("simulated", "known-slow")
SCENARIOS = ("table6", "demo-udds", "demo-park", "start-30a")
CHECK_AT_S = {"demo-park": 1800.0}  # the "end" figures at this profile time (else the end)
CONFIG = "ekpf-dpr"
SLOW_BRANCH_S = 300.0  # branches slower than this are the "slow" ones known-slow drops


@dataclasses.dataclass(frozen=True)
class Row:
    """One run: error and σ in % of SOC, times in s."""

    cell: str
    scenario: str
    bias_mv: float
    convergence_s: float | None
    mean_pct: float | None
    max_pct: float | None
    at_s: float
    end_error_pct: float
    end_std_pct: float
    within_2sigma: float
    wall_s: float


def sim_cell(name: str) -> SimCellParams:
    """The simulated cell as shipped, or without its hysteresis and slow branches."""
    params = load_params()
    if name == "simulated":
        return params
    if name == "known-slow":
        fast = tuple(b for b in params.branches if b.tau_s < SLOW_BRANCH_S)
        return dataclasses.replace(params, hysteresis_v=0.0, branches=fast)
    raise ValueError(f"unknown cell {name!r} (use one of {', '.join(CELLS)})")


def recording(scenario: str, cell: SimCellParams) -> Recording:
    """The scenario's noisy recording of ``cell`` (fixed seeds)."""
    if scenario == "table6":
        return make_recording("validation", seed=0, cell_params=cell)
    if scenario in ("demo-udds", "demo-park"):
        return make_recording("udds", soc0=0.9, seed=1, cell_params=cell,
                              park_s=PARK_S if scenario == "demo-park" else 0.0)
    if scenario == "start-30a":
        udds = profiles.drive_cycle("udds")
        segments = [profiles.constant(-30.0, 60.0, "d30"),
                    profiles.Segment(udds.current_a[:6000], "udds"), profiles.rest(600.0)]
        return make_recording(profiles.concatenate(segments), soc0=0.9, seed=1,
                              cell_params=cell)
    raise ValueError(f"unknown scenario {scenario!r} (use one of {', '.join(SCENARIOS)})")


def run_case(cell_name: str, scenario: str, bias_mv: float) -> Row:
    """Run ``ekpf-dpr`` with ``bias_std_v`` = ``bias_mv`` on one scenario."""
    started = time.perf_counter()
    config = dataclasses.replace(load_config(CONFIG), bias_std_v=bias_mv / 1000.0)
    rec = recording(scenario, sim_cell(cell_name))
    cell_file = load_cell(cell_path("lfp-8ah"))
    if cell_name == "known-slow":  # the simulator has no slow branch left to follow
        cell_file = dataclasses.replace(cell_file, slow_branch=None)
    estimator = Estimator(config, cell_file, soc0=0.5)
    if scenario != "table6":  # the daemon's start without state: the first voltage
        estimator.init_from_voltage(float(rec.voltage_v[0]))
    trace = run(estimator, rec)
    error = trace.soc - rec.soc_true
    m = metrics.compute(rec.time_s, trace.soc, rec.soc_true, trace.soc_std)
    at = min(int(np.searchsorted(rec.time_s, CHECK_AT_S.get(scenario, math.inf))),
             len(rec.time_s) - 1)
    return Row(cell_name, scenario, bias_mv, m.convergence_s, m.mean_error_pct,
               m.max_error_pct, float(rec.time_s[at]), 100.0 * float(error[at]),
               100.0 * float(trace.soc_std[at]),
               float(np.mean(np.abs(error) <= 2.0 * trace.soc_std)),
               time.perf_counter() - started)


def run_all(bias_mv: Sequence[float], jobs: int = 1) -> list[Row]:
    """Every cell × bias σ × scenario, in that order."""
    cases = [(c, s, b) for c in CELLS for b in bias_mv for s in SCENARIOS]
    if jobs <= 1:
        return [run_case(*case) for case in cases]
    with ProcessPoolExecutor(jobs) as pool:
        return list(pool.map(run_case, *zip(*cases, strict=True)))


def _number(value: float | None, digits: int) -> str:
    return "never" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def format_table(rows: Sequence[Row]) -> str:
    """One line per run."""
    lines = [f"{'cell':11s} {'bias σ':>7s} {'scenario':10s} {'conv s':>7s} {'mean %':>7s} "
             f"{'max %':>6s} {'at s':>6s} {'e ± σ %':>15s} {'|e|≤2σ':>7s} {'wall s':>6s}"]
    for r in rows:
        lines.append(f"{r.cell:11s} {r.bias_mv:5.0f}mV {r.scenario:10s} "
                     f"{_number(r.convergence_s, 0):>7s} {_number(r.mean_pct, 2):>7s} "
                     f"{_number(r.max_pct, 2):>6s} {r.at_s:6.0f} "
                     f"{r.end_error_pct:+7.2f} ± {r.end_std_pct:5.2f} "
                     f"{100 * r.within_2sigma:6.1f}% {r.wall_s:6.1f}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bias-mv", type=float, nargs="+", default=[40.0, 10.0, 3.0],
                        help="process_noise.bias_std_v values in mV (default 40 10 3)")
    parser.add_argument("--jobs", type=int, default=1, help="parallel runs (default 1)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args(argv)
    bad = [b for b in args.bias_mv if not (math.isfinite(b) and b > 0.0)]
    if bad or args.jobs < 1:
        parser.error(f"--bias-mv must be finite and > 0 (got {bad})" if bad
                     else f"--jobs must be >= 1, got {args.jobs}")
    rows = run_all(args.bias_mv, args.jobs)
    if args.json:
        print(json.dumps([dataclasses.asdict(r) for r in rows], indent=1))
    else:
        print(f"benchmarks/ceiling.py at {code_version(ROOT)}: {CONFIG}, cell file lfp-8ah")
        print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
