"""benchmarks/ceiling.py plumbing: the two cells, the scenarios, one short run, the CLI's
argument errors. No accuracy thresholds (those are the benchmark's figures)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmark_scripts import load_script

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "ceiling.py"

ceiling = load_script(SCRIPT, "ceiling_benchmark")


def test_known_slow_drops_only_the_hysteresis_and_the_slow_branch():
    full, known = ceiling.sim_cell("simulated"), ceiling.sim_cell("known-slow")
    assert full.hysteresis_v > 0.0 and known.hysteresis_v == 0.0
    assert [b.tau_s for b in full.branches] == [2.0, 40.0, 800.0]
    assert known.branches == full.branches[:2]
    assert (known.ohmic, list(known.ocv_v)) == (full.ohmic, list(full.ocv_v))
    with pytest.raises(ValueError, match="unknown cell 'x'"):
        ceiling.sim_cell("x")


def test_the_start_under_load_scenario_ends_with_a_ten_minute_rest():
    rec = ceiling.recording("start-30a", ceiling.sim_cell("known-slow"))
    assert rec.current_a[0] < -29.0
    rest = np.asarray(rec.segment) == "rest"
    assert rest[-6000:].all() and rest.sum() == 6000  # the last 600 s at 10 Hz
    assert np.all(np.abs(rec.current_a[rest]) < 0.2)  # sensor noise and offset only
    with pytest.raises(ValueError, match="unknown scenario"):
        ceiling.recording("nosuch", ceiling.sim_cell("simulated"))


def test_the_parked_demo_is_the_demo_drive_then_bms_sims_park():
    cell = ceiling.sim_cell("simulated")
    drive, parked = ceiling.recording("demo-udds", cell), ceiling.recording("demo-park", cell)
    n = len(drive)
    assert len(parked) == n + 6000 and set(np.asarray(parked.segment)[n:]) == {"park"}
    np.testing.assert_array_equal(parked.current_a[:n], drive.current_a)
    assert parked.time_s[n - 1] < ceiling.CHECK_AT_S["demo-park"] < parked.time_s[-1]


def test_one_run_gives_a_finite_row_and_the_table_renders_it():
    row = ceiling.run_case("known-slow", "start-30a", 40.0)
    assert (row.cell, row.scenario, row.bias_mv) == ("known-slow", "start-30a", 40.0)
    assert np.isfinite([row.end_error_pct, row.end_std_pct]).all() and row.end_std_pct > 0
    assert 0.0 <= row.within_2sigma <= 1.0
    assert row.at_s == pytest.approx(1259.9)  # no checkpoint: the end of the run
    table = ceiling.format_table([row])
    assert "known-slow" in table and "start-30a" in table


@pytest.mark.parametrize("args, message", [(["--bias-mv", "0"], "--bias-mv must be finite"),
                                           (["--jobs", "0"], "--jobs must be >= 1")])
def test_bad_arguments_exit_2_naming_the_flag(args, message):
    out = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True,
                         text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and message in out.stderr
