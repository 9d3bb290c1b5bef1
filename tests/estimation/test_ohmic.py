"""Online ohmic tracking: the step ratio, the tracker, and the estimator using it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml
from estimation_data import make_cell, model_recording

from bms_node.estimation import EstimatorConfigError, load_config, make_estimator
from bms_node.estimation.config import config_from_dict, resolve_config_path
from bms_node.estimation.ohmic import OhmicSettings, OhmicTracker, step_ratio
from bms_node.evaluation.run import run


def rb_at(cell, soc):
    return np.interp(soc, cell.soc_axis, cell.rb_ohm)


def test_step_ratio_of_the_model_itself_is_one_and_scales_with_rb():
    cell = make_cell()
    rec = model_recording(cell)
    k, used = step_ratio([(rec.current_a, rec.voltage_v, rb_at(cell, rec.soc_true))], 0.005)
    assert used >= 10 and k == pytest.approx(1.0, abs=0.02)
    aged = make_cell(rb_ohm=1.4 * cell.rb_ohm)
    rec = model_recording(aged)
    k, _ = step_ratio([(rec.current_a, rec.voltage_v, rb_at(cell, rec.soc_true))], 0.005)
    assert k == pytest.approx(1.4, abs=0.03)


def test_step_ratio_without_steps_says_why():
    flat = np.zeros(100)
    with pytest.raises(ValueError, match="no current step"):
        step_ratio([(flat, flat + 3.3, flat + 0.01)], 0.005)


def feed(tracker, steps, k, rb=0.01, step_a=10.0):
    current, voltage = 0.0, 3.3
    tracker.update(current, voltage, rb, 0.1)
    for n in range(steps):
        new = step_a if n % 2 == 0 else 0.0
        voltage += k * rb * (new - current)
        current = new
        tracker.update(current, voltage, rb, 0.1)


def test_tracker_finds_the_ratio_relative_to_the_reference_with_a_dead_band():
    settings = OhmicSettings(prior_steps=10, deadband=0.08)
    tracker = OhmicTracker(settings, reference=0.9)
    assert tracker.scale == 1.0
    feed(tracker, 2000, 0.9 * 1.4)
    assert tracker.ratio == pytest.approx(1.26, rel=0.01)
    assert tracker.scale == pytest.approx(1.4, rel=0.01)
    near = OhmicTracker(settings, reference=0.9)
    feed(near, 2000, 0.9 * 1.05)  # within the dead band: Rb as in the file
    assert near.scale == 1.0
    ramp = OhmicTracker(settings, reference=1.0)
    feed(ramp, 2000, 1.12)  # halfway up the ramp (8 % → 16 %)
    assert ramp.scale == pytest.approx(1.06, abs=0.005)


def test_tracker_bounds_small_steps_and_gaps():
    settings = OhmicSettings(prior_steps=1, scale_max=2.0)
    tracker = OhmicTracker(settings)
    feed(tracker, 500, 5.0)
    assert tracker.scale == 2.0
    quiet = OhmicTracker(settings)
    feed(quiet, 500, 5.0, step_a=0.2)  # 2 mV predicted steps: below min_step_v
    assert quiet.steps == 0 and quiet.scale == 1.0
    gapped = OhmicTracker(settings)
    gapped.update(0.0, 3.3, 0.01, 0.1)
    gapped.update(10.0, 3.5, 0.01, 5.0)  # 5 s later: no step
    gapped.gap()
    gapped.update(0.0, 3.3, 0.01, 0.1)  # first sample after a gap: no step
    assert gapped.steps == 0


def test_tracker_gap_test_tolerates_logger_jitter():
    """A 1 s logger (max_gap_s 1.0) whose samples come 1.001–1.01 s apart: every step
    counts; a 5 % longer interval is still jitter, a 1.2 s one is a gap."""
    settings = OhmicSettings(prior_steps=1, max_gap_s=1.0)
    jitter = np.random.default_rng(3).uniform(1.001, 1.01, 400)
    tracker = OhmicTracker(settings)
    for n, dt in enumerate(jitter):
        tracker.update(10.0 * (n % 2), 3.3 + 0.1 * (n % 2), 0.01, float(dt))
    assert tracker.steps == len(jitter) - 1
    for dt, counted in ((1.05, 1), (1.2, 0)):
        edge = OhmicTracker(settings)
        edge.update(0.0, 3.3, 0.01, 1.0)
        edge.update(10.0, 3.4, 0.01, dt)
        assert edge.steps == counted, dt


def test_tracker_says_rescaled_once_per_move_past_the_dead_band():
    tracker = OhmicTracker(OhmicSettings(prior_steps=1, deadband=0.08))
    assert not tracker.rescaled()
    feed(tracker, 500, 1.4)
    assert tracker.rescaled() and not tracker.rescaled()
    feed(tracker, 20000, 1.45)  # a move within the dead band of the new anchor
    assert not tracker.rescaled()


def test_tracker_state_round_trip_and_malformed_state():
    tracker = OhmicTracker(OhmicSettings(prior_steps=1))
    feed(tracker, 300, 1.3)
    copy = OhmicTracker(OhmicSettings(prior_steps=1))
    copy.set_state(tracker.state())
    assert copy.ratio == tracker.ratio and copy.steps == tracker.steps
    with pytest.raises(ValueError, match="ohmic tracker state"):
        copy.set_state({"sxx": -1.0, "sxy": 0.0, "steps": 0, "last": None})
    assert copy.ratio == tracker.ratio  # unchanged


# ekf-dpr only: since issue 10 ekpf-dpr runs without ohmic tracking (its cloud spans the
# cell file's SOC-dependent Rb, so the tracker has no reference; see docs/estimators.md)
@pytest.mark.parametrize("name", ["ekf-dpr"])
def test_estimator_with_tracking_follows_an_aged_cell(name):
    """Data from a cell with 1.4× Rb: the tracker's scale reaches ~1.4, the SOC error is
    smaller than with the file's Rb, and the reported σ covers more of it (model mismatch
    while current flows); on the file's own cell the scale stays 1."""
    cell = make_cell()
    # 20 % → ~3 % SOC in 1800 s (the pulses discharge on balance); scored from 300 s on
    aged = model_recording(make_cell(rb_ohm=1.4 * cell.rb_ohm), duration_s=1800.0)
    cfg = load_config(name)
    errors, scales, cover = {}, {}, {}
    for label, ohmic in (("off", None), ("on", cfg.ohmic)):
        est = make_estimator(dataclasses.replace(cfg, ohmic=ohmic), cell, soc0=0.5, seed=1)
        trace = run(est, aged)
        late = slice(3000, None)
        error = np.abs(trace.soc - aged.soc_true)[late]
        errors[label], scales[label] = error.mean(), trace.rb_scale[-1]
        cover[label] = np.mean(error <= 2 * trace.soc_std[late])
    assert scales["off"] == 1.0 and scales["on"] == pytest.approx(1.4, abs=0.05)
    assert errors["on"] < 0.5 * errors["off"]  # measured 5.9 → 1.7 %
    assert cover["on"] >= 0.5 and cover["on"] > cover["off"] + 0.15  # measured 39 → 63 %
    same = run(make_estimator(cfg, cell, soc0=0.5, seed=1), model_recording(cell))
    assert np.all(same.rb_scale == 1.0)


def test_estimator_snapshot_carries_the_tracker_and_old_snapshots_still_load():
    cell = make_cell()
    rec = model_recording(make_cell(rb_ohm=1.4 * cell.rb_ohm), duration_s=600.0)
    cfg = load_config("ekf-dpr")
    est = make_estimator(dataclasses.replace(cfg, ohmic=dataclasses.replace(
        cfg.ohmic, prior_steps=5)), cell, soc0=0.5)
    run(est, rec)
    snap = est.snapshot()
    twin = make_estimator(est.config, cell, soc0=0.5)
    twin.restore(snap)
    a = est.step(-16.0, 3.1, 0.1)
    b = twin.step(-16.0, 3.1, 0.1)
    assert a == b and a.rb_scale > 1.2
    old = {k: v for k, v in snap.items() if k != "ohmic_tracker"}  # a session-3 state file
    fresh = make_estimator(est.config, cell, soc0=0.5)
    fresh.restore(old)
    assert fresh.step(-16.0, 3.1, 0.1).rb_scale == 1.0
    bad = dict(snap, ohmic_tracker={"sxx": "x"})
    with pytest.raises(ValueError, match="estimator snapshot: ohmic tracker state"):
        fresh.restore(bad)


def test_config_errors_name_the_ohmic_key():
    data = yaml.safe_load(resolve_config_path("ekf-dpr").read_text())
    data["ohmic_tracking"]["deadband"] = 0.9
    with pytest.raises(EstimatorConfigError, match=r"ohmic_tracking.deadband.*outside"):
        config_from_dict(data, "x.yaml")
    del data["ohmic_tracking"]["deadband"]
    with pytest.raises(EstimatorConfigError, match=r"ohmic_tracking.deadband.*missing"):
        config_from_dict(data, "x.yaml")
    data["ohmic_tracking"] = None
    assert config_from_dict(data, "x.yaml").ohmic is None
