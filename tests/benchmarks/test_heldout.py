"""benchmarks/heldout.py plumbing: variants load, rows for every case, CLI output and errors.

Short profiles only (seconds); no accuracy thresholds (those are the benchmark's figures).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmark_scripts import load_script

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "heldout.py"
HELDOUT = ("aged", "flat-hysteresis", "sensor-offset-gain", "shifted-ocv", "slow-diffusion")


heldout = load_script(SCRIPT, "heldout_benchmark")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)


def test_every_shipped_variant_loads_and_differs_from_nominal():
    assert heldout.available_variants() == ["nominal", *HELDOUT]
    nominal = heldout.load_variant("nominal")
    for name in HELDOUT:
        v = heldout.load_variant(name)
        assert v.stresses
        assert (v.cell.capacity_ah, len(v.cell.branches), list(v.cell.ocv_v),
                v.cell.hysteresis_v, v.cell.ohmic, v.sensor) != (
            nominal.cell.capacity_ah, len(nominal.cell.branches), list(nominal.cell.ocv_v),
            nominal.cell.hysteresis_v, nominal.cell.ohmic, nominal.sensor), name


def test_sensor_variant_applies_offset_and_gain():
    v = heldout.load_variant("sensor-offset-gain")
    assert (v.sensor.current_offset_a, v.sensor.current_gain_error) == (0.1, 0.01)
    (scenario,) = heldout.make_scenarios(["udds"], duration_s=300)
    from sim.scenario import make_recording

    truth = make_recording(scenario.profile, soc0=0.9, noise=False, cell_params=v.cell)
    measured = make_recording(scenario.profile, soc0=0.9, seed=1, cell_params=v.cell,
                              sensor_params=v.sensor)
    residual = measured.current_a - 1.01 * truth.current_a
    assert np.mean(residual) == pytest.approx(0.1, abs=2e-3)


def test_run_benchmark_gives_a_row_per_variant_profile_and_config():
    variants = [heldout.load_variant(n) for n in ("nominal", "aged")]
    scenarios = heldout.make_scenarios(duration_s=30)
    assert [len(s.profile) for s in scenarios] == [301, 301]
    configs = ["ekf-thevenin", "ekpf-dpr"]
    rows = heldout.run_benchmark(variants, scenarios, configs)
    assert [(r.variant, r.profile, r.config) for r in rows] == [
        (v, p, c) for v in ("nominal", "aged") for p in ("validation", "udds") for c in configs]
    for r in rows:
        assert r.whole_run.convergence_s == 0.0  # whole run: every sample counts
        assert 0.0 <= r.whole_run.within_2sigma <= 1.0
        assert r.samples == 301
    table = heldout.format_table(rows)
    assert len([line for line in table.splitlines() if line.startswith(("nominal ", "aged "))]
               ) == len(rows)
    assert "Summary over the held-out rows" in table


def test_identify_sees_the_aged_cell():
    """--identify: the aged variant's own tests give its capacity and 40 % more resistance
    than the committed cell (which was identified the same way on the nominal cell)."""
    aged = heldout.identified_cell(heldout.load_variant("aged"))
    nominal = heldout.load_cell(heldout.DEFAULT_CELL)
    assert aged.capacity_ah == pytest.approx(7.36, rel=2e-3)
    for name in ("rb_ohm", "rpt_ohm"):
        ratio = np.mean(getattr(aged, name)) / np.mean(getattr(nominal, name))
        assert ratio == pytest.approx(1.4, abs=0.05), name
    np.testing.assert_allclose(aged.ocv_v, nominal.ocv_v, atol=0.01)  # same OCV


def test_cli_table_json_and_load(tmp_path):
    out = _run("--duration", "20", "--variants", "shifted-ocv", "--configs", "ekf-dpr")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert [line.split()[:3] for line in lines if line.startswith("shifted-ocv ")] == [
        ["shifted-ocv", "validation", "ekf-dpr"], ["shifted-ocv", "udds", "ekf-dpr"]]
    assert lines[-1].startswith("total wall time")

    out = _run("--duration", "20", "--variants", "nominal", "--profiles", "udds", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert [r["config"] for r in data["rows"]] == ["ekf-thevenin", "ekf-dpr", "ekpf-dpr"]
    assert data["profiles"][0]["samples"] == 201
    assert set(data["rows"][0]["metrics"]) >= {"convergence_s", "within_2sigma", "rms_z"}
    assert data["wall_s"] > 0

    saved = tmp_path / "run.json"
    saved.write_text(out.stdout)
    out = _run("--load", str(saved))
    assert out.returncode == 0, out.stderr
    assert [line.split()[2] for line in out.stdout.splitlines()
            if line.startswith("nominal ")] == ["ekf-thevenin", "ekf-dpr", "ekpf-dpr"]


def test_cli_errors_name_what_is_wrong(tmp_path):
    out = _run("--variants", "no-such-cell")
    assert out.returncode == 2
    assert "unknown variant 'no-such-cell'" in out.stderr and "aged" in out.stderr

    bad = tmp_path / "bad.yaml"
    text = (ROOT / "sim" / "cells" / "heldout" / "sensor-offset-gain.yaml").read_text()
    bad.write_text(text.replace("current_gain_error", "current_gain"))
    out = _run("--variants", str(bad), "--duration", "5")
    assert out.returncode == 2
    assert str(bad) in out.stderr and "current_gain" in out.stderr

    out = _run("--configs", "no-such-config", "--duration", "5", "--variants", "nominal")
    assert out.returncode == 2 and "no-such-config" in out.stderr

    out = _run("--load", str(bad))
    assert out.returncode == 2 and "not a saved --json run" in out.stderr
