"""benchmarks/realcell.py plumbing on project-made data (never ../shared): cuts, cut-off
sample, gzip reading, a row per case and config, targets, CLI output and errors.

A simulated 2C discharge of the lfp-8ah cell from full stands in for the real cell's DST
block; no accuracy thresholds (those are the benchmark's figures).
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bms_node.model import load_cell
from bms_node.recording import Recording, RecordingError, write_csv
from sim import profiles
from sim.scenario import make_recording

from benchmark_scripts import load_script

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "realcell.py"
CELL = ROOT / "config" / "cells" / "lfp-8ah.yaml"


realcell = load_script(SCRIPT, "realcell_benchmark")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)


@pytest.fixture(scope="module")
def drive() -> Recording:
    """60 s rest at full, then 2C (16 A) for 1500 s (to ~17 %), sampled as the real DST
    block is: 5 s at rest, 1 s under load."""
    profile = profiles.concatenate([profiles.rest(60.0), profiles.constant(-16.0, 1500.0,
                                                                           "dst")])
    rec = make_recording(profile, soc0=1.0, seed=3)
    keep = np.flatnonzero(np.where(rec.segment == "rest", rec.time_s % 5.0 < 0.05,
                                   rec.time_s % 1.0 < 0.05))
    return Recording(rec.time_s[keep], rec.current_a[keep], rec.voltage_v[keep],
                     rec.soc_true[keep], None, rec.segment[keep])


def _write_dst(drive: Recording, data: Path) -> Path:
    (data / realcell.CALCE_DIR).mkdir(parents=True)
    write_csv(drive, data / realcell.CALCE_DIR / realcell.DST)
    return data


def test_cut_at_soc_starts_at_the_first_sample_at_or_below(drive):
    cut = realcell.cut_at_soc(drive, 0.8)
    k = len(drive) - len(cut)
    assert cut.soc_true[0] <= 0.8 < drive.soc_true[k - 1]
    assert cut.time_s[0] == drive.time_s[k]  # raw time kept
    with pytest.raises(realcell.BenchmarkError, match="never reaches 5 %"):
        realcell.cut_at_soc(drive, 0.05)


def test_cutoff_index_is_the_first_sample_near_the_cut_off_voltage():
    v = np.array([3.3, 2.5, 2.02, 2.009, 1.99, 2.7])
    assert realcell.cutoff_index(v) == 3  # 2.0 V + 10 mV
    assert realcell.cutoff_index(v, tol_v=0.0) == 4
    assert realcell.cutoff_index(v[:3]) is None


def test_read_recording_gzip_equals_plain_and_needs_soc_true(drive, tmp_path):
    plain = tmp_path / "run.csv"
    write_csv(drive, plain)
    packed = tmp_path / "packed" / "run.csv.gz"
    packed.parent.mkdir()
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    a = realcell.read_recording(plain)
    b = realcell.read_recording(packed)
    np.testing.assert_array_equal(a.voltage_v, b.voltage_v)
    assert b.source == str(packed)
    write_csv(dataclasses.replace(drive, soc_true=None), plain)
    with pytest.raises(RecordingError, match="no soc_true column"):
        realcell.read_recording(plain)


def test_rows_metrics_and_targets(drive, tmp_path):
    # the last sample reads the cut-off voltage, so the cut-off is the end
    low = drive.voltage_v.copy()
    low[-1] = 2.0
    cases = realcell.dst_cases(dataclasses.replace(drive, voltage_v=low))
    assert [(c.name, c.soc0_est) for c in cases] == [
        (n, s) for n in ("dst-full", "dst-80", "dst-50") for s in (0.5, 1.0)]
    assert cases[2].soc0_true <= 0.8 and cases[4].soc0_true <= 0.5
    cell = realcell.Cell("calce", str(CELL), load_cell(CELL), None, None)
    rows = realcell.run_benchmark(cases, ["ekf-dpr"], {"calce": cell})
    assert [(r.case, r.soc0_est, r.config) for r in rows] == [
        (c.name, c.soc0_est, "ekf-dpr") for c in cases]
    truth = rows[1]  # dst-full, estimator at 100 % = the truth
    assert not truth.off_start and truth.metrics.convergence_s == 0.0
    assert [r.off_start for r in rows] == [True, False, True, True, False, True]
    for r in rows:
        assert 0.0 <= r.whole_run.within_2sigma <= 1.0
        assert r.cutoff_error_pct == r.end_error_pct
        assert r.cutoff_time_s == pytest.approx(drive.time_s[-1]
                                                - drive.time_s[len(drive) - r.samples])
    targets = realcell.check_targets(rows)
    assert [(t.config, t.target.split(":")[0]) for t in targets] == [
        ("ekf-dpr", "real, true full start"), ("ekf-dpr", "real, off starts")]
    assert re.match(r"\d/4 runs", targets[1].detail)
    table = realcell.format_table(rows)
    assert len([line for line in table.splitlines() if line.startswith("calce ")]) == 6


def test_cli_table_and_json(drive, tmp_path):
    data = _write_dst(drive, tmp_path / "data")
    common = ("--data", str(data), "--calce-cell", str(CELL), "--skip-dfn",
              "--config", "ekf-thevenin", "ekf-dpr")
    out = _run(*common, "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert len(report["rows"]) == 12 and report["skipped"] == ["dfn: skipped (--skip-dfn)"]
    (cell,) = report["cells"]
    assert cell["parameters"]["capacity_ah"] == pytest.approx(8.0, rel=0.02)
    assert set(report["dpr_vs_thevenin"]) == {"ekf-dpr", "ekf-thevenin"}
    assert {t["config"] for t in report["targets"]} == {"ekf-dpr", "ekf-thevenin"}
    info = report["voltage_information"]  # one per recording, not per estimator start
    assert [v["case"] for v in info] == ["dst-full", "dst-80", "dst-50"]
    full = info[0]
    assert full["soc_start"] == pytest.approx(1.0) and full["soc_end"] < 0.95
    inside = drive.time_s - drive.time_s[0] <= 1800.0
    ocv = np.interp(drive.soc_true[inside], load_cell(CELL).soc_axis, load_cell(CELL).ocv_v)
    assert full["ocv_span_v"] == pytest.approx(ocv.max() - ocv.min())

    out = _run(*common, "--jobs", "2")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "DPR vs Thevenin" in text and "targets:" in text
    assert "voltage information" in text and "OCV span" in text
    assert text.splitlines()[-1].startswith("total wall time")


def test_cli_errors_are_one_line(drive, tmp_path):
    out = _run("--data", str(tmp_path / "nowhere"), "--skip-dfn")
    assert out.returncode == 2 and "no shared data at" in out.stderr
    assert len(out.stderr.splitlines()) == 1

    data = tmp_path / "bad"
    (data / realcell.CALCE_DIR).mkdir(parents=True)
    for name in (realcell.DST, "cc_cycle.csv", "ocv_charge.csv"):
        (data / realcell.CALCE_DIR / name).write_text("not,a\nrecording\n")
    out = _run("--data", str(data), "--skip-dfn")
    assert out.returncode == 2, out.stdout
    assert "identify (calce) failed" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.splitlines()) == 1
