"""A cell file's slow branch: the estimators see the measured voltage less its voltage,
exactly, and a state file carries it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from estimation_data import make_cell, model_recording
from test_pack_estimator import scaled

from bms_node.estimation import Estimator, load_config
from bms_node.estimation.kernel import PackEstimator
from bms_node.model import slow
from bms_node.model.params import SlowBranch

BRANCH = SlowBranch(4.5e-3, 800.0)


def as_estimated(current_a: np.ndarray, dt_s: float = 0.1) -> np.ndarray:
    """The slow branch as a filter steps it: each sample's step ends on that sample, the
    first one with its own current over the interval before it."""
    us, out = 0.0, []
    for k, i in enumerate(current_a):
        us = slow.step(us, float(current_a[max(k - 1, 0)]), float(i), dt_s, BRANCH)
        out.append(us)
    return np.array(out)


@pytest.fixture(scope="module")
def drive():
    """Pulses made by the DPR model plus the slow branch (20 min, 10 Hz)."""
    cell = dataclasses.replace(make_cell(), slow_branch=BRANCH)
    rec = model_recording(make_cell(), soc0=0.6)
    return cell, rec, rec.voltage_v + slow.voltage(BRANCH, rec.time_s, rec.current_a)


@pytest.mark.parametrize("name", ["ekf-dpr", "ekpf-dpr"])
def test_the_filter_runs_on_the_voltage_less_the_slow_branch(drive, name):
    cell, rec, voltage = drive
    with_branch = Estimator(load_config(name), cell, soc0=0.4, seed=3)
    without = Estimator(load_config(name), make_cell(), soc0=0.4, seed=3)
    us = as_estimated(rec.current_a)
    for k in range(len(rec.time_s)):
        a = with_branch.step(float(rec.current_a[k]), float(voltage[k]), 0.1)
        b = without.step(float(rec.current_a[k]), float(voltage[k] - us[k]), 0.1)
        assert (a.soc, a.soc_std, a.up_v) == pytest.approx((b.soc, b.soc_std, b.up_v),
                                                           rel=1e-9, abs=1e-12)
        assert a.voltage_pred_v == pytest.approx(b.voltage_pred_v + us[k], abs=1e-12)
    assert abs(a.soc - rec.soc_true[-1]) <= 2.0 * a.soc_std  # and it is honest about the cell


def test_a_snapshot_carries_the_slow_branch_and_older_ones_resume_at_zero(drive):
    cell, rec, voltage = drive
    a = Estimator(load_config("ekf-dpr"), cell, soc0=0.6)
    for k in range(6000):
        a.step(float(rec.current_a[k]), float(voltage[k]), 0.1)
    snap = json.loads(json.dumps(a.snapshot()))
    assert snap["slow_v"] == pytest.approx(as_estimated(rec.current_a[:6000])[-1], abs=1e-12)
    b = Estimator(load_config("ekf-dpr"), cell, soc0=0.6)
    b.restore(snap)
    for k in range(6000, 7000):
        ea = a.step(float(rec.current_a[k]), float(voltage[k]), 0.1)
        eb = b.step(float(rec.current_a[k]), float(voltage[k]), 0.1)
        assert ea.soc == eb.soc
    older = {key: value for key, value in snap.items() if key != "slow_v"}
    b.restore(older)
    assert b.snapshot()["slow_v"] == 0.0
    with pytest.raises(ValueError, match="slow_v not finite"):
        b.restore({**snap, "slow_v": float("nan")})


def test_a_pack_takes_each_cells_share_of_the_slow_branch_off(drive):
    """A pack of one with resistance factor 1.2 equals the single-cell filter on the cell
    scaled by 1.2, its slow branch's r included."""
    cell, rec, voltage = drive
    pack = PackEstimator(load_config("ekpf-dpr"), cell, 1, soc0=0.6, seed=4,
                         resistance_factors=[1.2])
    big = dataclasses.replace(scaled(cell, 1.0, 1.2), slow_branch=SlowBranch(1.2 * BRANCH.r_ohm,
                                                                            BRANCH.tau_s))
    plain = Estimator(load_config("ekpf-dpr"), big, soc0=0.6, seed=4)
    for k in range(3000):
        i, v = float(rec.current_a[k]), float(voltage[k])
        assert pack.step(i, [v], 0.1).soc[0] == pytest.approx(plain.step(i, v, 0.1).soc,
                                                             rel=1e-9, abs=1e-12)
