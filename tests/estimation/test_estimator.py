"""The single-cell estimator facade: step, predict_only, init_from_voltage, snapshots."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from estimation_data import make_cell, model_recording

from bms_node.estimation import Estimate, load_config, make_estimator
from bms_node.evaluation.run import run


@pytest.mark.parametrize("name", ["ekf-thevenin", "ekf-dpr", "ekpf-dpr"])
def test_step_returns_estimate_in_range(cell, name):
    est = make_estimator(name, cell, soc0=0.5, seed=1)
    e = est.step(-8.0, 3.25, 0.1)
    assert isinstance(e, Estimate)
    assert 0.0 <= e.soc <= 1.0 and e.soc_std > 0 and math.isfinite(e.innovation_v)
    assert (e.wp == 0.0) if name == "ekf-thevenin" else (0.0 <= e.wp <= 1.0)


@pytest.mark.parametrize("name", ["ekf-dpr", "ekpf-dpr"])
def test_converges_from_40_percent_error(cell, name):
    rec = model_recording(cell, duration_s=1200.0, soc0=0.15)
    est = make_estimator(name, cell, soc0=0.55, seed=3)
    trace = run(est, rec)
    error = np.abs(trace.soc - rec.soc_true)
    assert np.max(error[-3000:]) < 0.02  # the last 300 s
    assert np.all(trace.soc_std[-3000:] > 0)


def test_predict_only_grows_uncertainty_and_counts_coulombs(cell):
    est = make_estimator("ekf-dpr", cell, soc0=0.5)
    before = est.step(-8.0, 3.28, 0.1)
    after = None
    for _ in range(100):
        after = est.predict_only(-8.0, 0.1)
    assert after.soc_std > before.soc_std
    assert after.soc == pytest.approx(before.soc - 8.0 * 10.0 / 28800.0, abs=1e-4)
    assert math.isnan(after.innovation_v)


def test_init_from_voltage_inverts_ocv_and_widens_sigma_on_plateau(cell):
    est = make_estimator("ekf-dpr", cell)
    steep = est.init_from_voltage(3.05)      # between 2.9 V at 0 % and 3.2 V at 10 %
    assert steep.soc == pytest.approx(0.05, abs=1e-9)
    flat = est.init_from_voltage(3.295)      # 0.05 V over 40 % SOC
    assert flat.soc == pytest.approx(0.5, abs=1e-9)
    assert flat.soc_std > 5 * steep.soc_std


@pytest.mark.parametrize("name", ["ekf-dpr", "ekpf-dpr"])
def test_snapshot_is_json_and_resumes_exactly(cell, name):
    rec = model_recording(cell, duration_s=120.0)
    a = make_estimator(name, cell, soc0=0.4, seed=5)
    for k in range(600):
        a.step(rec.current_a[k], rec.voltage_v[k], 0.1)
    snap = json.loads(json.dumps(a.snapshot()))
    b = make_estimator(name, cell, soc0=0.9, seed=99)
    b.restore(snap)
    for k in range(600, 1200):
        ea = a.step(rec.current_a[k], rec.voltage_v[k], 0.1)
        eb = b.step(rec.current_a[k], rec.voltage_v[k], 0.1)
        assert ea == eb


def test_restore_rejects_bad_snapshots_and_keeps_state(cell):
    est = make_estimator("ekpf-dpr", cell, soc0=0.4)
    good = est.snapshot()
    before = est.step(-1.0, 3.27, 0.1)
    ekf = make_estimator("ekf-dpr", cell).snapshot()
    bad_shape = dict(good, state=[row[:10] for row in good["state"]])
    bad_soc = dict(good, state=[[1.5] * 200, *good["state"][1:]])
    bad_cov = dict(good, state=[*good["state"][:3], [-1.0] * 200, *good["state"][4:]])
    for snap, message in [(ekf, "particles"), (bad_shape, "shape"), (bad_soc, "SOC"),
                          (bad_cov, "positive definite"), ({"version": 1}, "malformed")]:
        with pytest.raises(ValueError, match=message):
            est.restore(snap)
    est.restore(good)
    assert est.step(-1.0, 3.27, 0.1) == before


@pytest.mark.parametrize(("args", "message"), [
    ((float("nan"), 3.3, 0.1), "current_a"),
    ((1.0, float("inf"), 0.1), "voltage_v"),
    ((1.0, 3.3, 0.0), "dt_s"),
    ((1.0, 3.3, -0.1), "dt_s"),
])
def test_bad_inputs_raise_and_leave_state_alone(cell, args, message):
    est = make_estimator("ekpf-dpr", cell, soc0=0.4)
    snap = est.snapshot()
    with pytest.raises(ValueError, match=message):
        est.step(*args)
    assert est.snapshot() == snap


def test_long_gap_is_integrated_in_substeps(cell):
    est = make_estimator("ekf-dpr", cell, soc0=0.5)
    est.step(0.0, 3.295, 0.1)
    e = est.predict_only(-8.0, 900.0)  # 15 min at -1 C: a = dt/(Rp·Cp) ≫ 2 without substeps
    # the current ramps from 0 to -8 A over the gap (trapezoid, as every Heun step)
    assert e.soc == pytest.approx(0.5 - 4.0 * 900.0 / 28800.0, abs=1e-9)
    assert -0.2 < e.up_v < 0.0


@pytest.mark.parametrize("name", ["ekf-dpr", "ekpf-dpr"])
def test_voltage_the_model_cannot_explain_is_reported_and_widens_sigma(cell, name):
    # at rest, 0.2 V above the OCV of a full cell: no SOC explains it, the bias takes it
    config = load_config(name)
    over = float(cell.ocv_v[-1]) + 0.2
    ends = {}
    for sigma in (0.0, config.mismatch_bias_sigma):
        est = make_estimator(dataclasses.replace(config, mismatch_bias_sigma=sigma), cell,
                             soc0=0.9, seed=1)
        trace = [est.step(0.0, over, 0.1) for _ in range(3000)]
        assert all(e.model_mismatch_v >= 0.0 for e in trace)
        ends[sigma] = trace[-1]
    plain, flagged = ends[0.0], ends[config.mismatch_bias_sigma]
    assert plain.model_mismatch_v == 0.0 and flagged.model_mismatch_v > 0.05
    assert plain.soc == flagged.soc  # the estimate itself is the same ...
    assert plain.soc_std < 0.02 < 0.04 < flagged.soc_std  # ... its σ is not
    # the OCV within the excess of OCV(SOC = 1) spans down to about 90 % SOC
    ocv = np.interp(flagged.soc, cell.soc_axis, cell.ocv_v)
    low = np.interp(ocv - flagged.model_mismatch_v, cell.ocv_v, cell.soc_axis)
    assert flagged.soc_std == pytest.approx(math.hypot(plain.soc_std, 1.0 - low), rel=1e-6)


@pytest.mark.parametrize("name", ["ekf-dpr", "ekpf-dpr"])
def test_model_consistent_voltage_reports_no_mismatch(cell, name):
    rec = model_recording(cell, duration_s=600.0, soc0=0.6)
    est = make_estimator(name, cell, soc0=0.6, seed=1)
    assert all(est.step(i, v, 0.1).model_mismatch_v == 0.0
               for i, v in zip(rec.current_a, rec.voltage_v, strict=True))


def test_start_from_voltage_under_load_is_honest(cell):
    """ekpf-dpr restarted from the first voltage mid-drive (under -16 A, polarized, on the
    plateau): the first estimate does not read the loaded voltage as an OCV at rest, and
    |e| <= 2σ from the first sample on (the tangent-update configurations still invert the
    OCV, as after rest)."""
    rec = model_recording(cell, duration_s=900.0, soc0=0.8)
    start = 50  # 5 s into a -16 A pulse: Up is well away from 0
    assert rec.current_a[start] < -15.0 and rec.up_true_v[start] < -0.01
    est = make_estimator("ekpf-dpr", cell, seed=2)
    est.init_from_voltage(rec.voltage_v[start])
    errors, sigmas = [], []
    for k in range(start, len(rec)):
        e = est.step(rec.current_a[k], rec.voltage_v[k], 0.1)
        errors.append(e.soc - rec.soc_true[k])
        sigmas.append(e.soc_std)
    errors, sigmas = np.abs(errors), np.array(sigmas)
    assert np.all(errors <= 2.0 * sigmas)
    assert errors[-1] < errors[0]
    ekf = make_estimator("ekf-dpr", cell)
    loaded = ekf.init_from_voltage(rec.voltage_v[start])  # read as a rested OCV: far too low
    assert loaded.soc < rec.soc_true[start] - 0.2


def test_a_start_wrong_by_anything_is_still_covered(cell):
    """ekpf-dpr started at 0 % with the cell at 80 %: the share of particles placed evenly
    over [0, 1] reaches the truth, so the estimate finds it and its σ covers the error; a
    cloud only around the wrong start cannot (measured: |e| <= 2σ on 100 % vs 49 %)."""
    rec = model_recording(cell, duration_s=1200.0, soc0=0.8)
    config = load_config("ekpf-dpr")
    assert config.particles.initial_uniform > 0.0
    covered = {}
    for share in (config.particles.initial_uniform, 0.0):
        cfg = dataclasses.replace(config, particles=dataclasses.replace(
            config.particles, initial_uniform=share))
        trace = run(make_estimator(cfg, cell, soc0=0.0, seed=3), rec)
        error = np.abs(trace.soc - rec.soc_true)
        covered[share] = float(np.mean(error <= 2.0 * trace.soc_std))
    assert covered[config.particles.initial_uniform] >= 0.9
    assert covered[0.0] < 0.5


def test_a_state_from_another_cell_file_is_refused(cell):
    """A snapshot names the cell parameters it was made with; an estimator on a different
    cell file (here 100 Ah, OCV +0.3 V) refuses it, naming both, and keeps its own state.
    A snapshot from before this check (no cell key) still resumes; the name alone does not
    count (the same parameters under another name resume)."""
    est = make_estimator("ekf-dpr", cell, soc0=0.4)
    est.step(-8.0, 3.27, 0.1)
    snap = json.loads(json.dumps(est.snapshot()))
    foreign = make_cell(capacity_ah=100.0, ocv_v=np.asarray(cell.ocv_v) + 0.3)
    other = make_estimator("ekf-dpr", foreign, soc0=0.7)
    before = other.snapshot()
    with pytest.raises(ValueError, match=r"another cell \('.*', parameters [0-9a-f]{16}\)"):
        other.restore(snap)
    assert other.snapshot() == before
    old = {k: v for k, v in snap.items() if k not in ("cell", "cell_name")}
    other.restore(old)
    renamed = make_estimator("ekf-dpr", dataclasses.replace(cell, name="renamed"), soc0=0.7)
    renamed.restore(snap)
    assert renamed.snapshot()["state"] == snap["state"]


@pytest.mark.parametrize("name", ["ekf-dpr", "ekpf-dpr"])
def test_widen_soc_grows_the_soc_variance_and_keeps_the_rest(cell, name):
    """widen_soc(0.05) at 50 % ± 2 %: SOC σ² grows by 0.05² (exactly for the EKF; the EKPF
    within the sampling error of 200 random shifts), the mean stays (±1 %), Up and bias
    stay; a negative or NaN width is refused."""
    config = dataclasses.replace(load_config(name), soc0_std=0.02)
    if config.particles is not None:
        config = dataclasses.replace(config, particles=dataclasses.replace(
            config.particles, initial_uniform=0.0))
    est = make_estimator(config, cell, soc0=0.5, seed=3)
    est.step(0.0, 3.311, 0.1)
    before = est.snapshot()
    std0 = est.predict_only(0.0, 1e-9).soc_std
    est.restore(before)
    est.widen_soc(0.05)
    state, old = np.array(est.snapshot()["state"]), np.array(before["state"])
    assert np.array_equal(state[1:3], old[1:3])  # Up and bias means
    after = est.predict_only(0.0, 1e-9)
    rel = 1e-6 if name == "ekf-dpr" else 0.2
    assert after.soc_std**2 - std0**2 == pytest.approx(0.05**2, rel=rel)
    assert after.soc == pytest.approx(0.5, abs=0.01)
    for bad in (-0.01, float("nan")):
        with pytest.raises(ValueError, match="extra_std"):
            est.widen_soc(bad)


@pytest.mark.parametrize("name", ["ekf-dpr", "ekpf-dpr"])
def test_restrict_soc_makes_the_soc_uniform_on_the_band(cell, name):
    """restrict_soc(0.82, 0.94) after a wide start: the SOC is the band's mean with the
    band's uniform σ (width/√12; the EKPF's particles evenly over it), Up kept, the bias
    restarted at 0; the next step starts from there; a band outside [0, 1] is refused."""
    est = make_estimator(name, cell, soc0=0.3, seed=1)
    est.step(-8.0, 3.2, 0.1)
    up_before = np.array(est.snapshot()["state"])[1]
    est.restrict_soc(0.82, 0.94)
    state = np.array(est.snapshot()["state"])
    assert np.array_equal(state[1], up_before) and not state[2].any()  # Up kept, bias 0
    assert state[0].min() >= 0.82 and state[0].max() <= 0.94
    out = est.predict_only(0.0, 1e-9)
    assert out.soc == pytest.approx(0.88, abs=1e-6)
    assert out.soc_std == pytest.approx(0.12 / np.sqrt(12.0), rel=1e-3)
    for low, high in ((-0.1, 0.5), (0.6, 0.5), (0.5, 1.2), (float("nan"), 0.5)):
        with pytest.raises(ValueError, match="SOC band"):
            est.restrict_soc(low, high)
