"""Run finding: a CC-CV charge is a constant-current run and a taper, not one run."""

import numpy as np
import pytest

from bms_node.identification.segments import Detection, constant_current_runs, find_runs
from bms_node.recording import Recording


def cc_cv(dt_s: float, noise_a: float = 0.0) -> Recording:
    """120 s rest, 1C (1.1 A) charge for 3000 s, CV taper 1.1 A → 0.05 A (τ 600 s)."""
    t = np.arange(0.0, 120 + 3000 + 1900, dt_s)
    taper = 1.1 * np.exp(-(t - 3120) / 600.0)
    i = np.where(t < 120, 0.0, np.where(t < 3120, 1.1, np.maximum(taper, 0.05)))
    i = i + np.random.default_rng(1).normal(0.0, noise_a, len(t))
    return Recording(t, i, np.full(len(t), 3.4), source="cccv.csv")


@pytest.mark.parametrize(("dt_s", "noise_a"), [(5.0, 0.0), (1.0, 2e-3), (0.1, 5e-3)])
def test_cc_cv_charge_splits_into_cc_and_taper(dt_s, noise_a):
    rec = cc_cv(dt_s, noise_a)
    runs = find_runs(rec, Detection())
    cc = constant_current_runs(runs, 1.1, Detection())
    assert len(cc) == 1
    run = cc[0]
    assert run.current_a == pytest.approx(1.1, rel=0.01)
    assert rec.time_s[run.start] == pytest.approx(120.0, abs=dt_s)
    # ends where the taper has fallen at most 5 % (+ the 5-sample smoothing)
    assert 3120 - dt_s <= rec.time_s[run.stop - 1] <= 3120 + 600 * 0.052 + 5 * dt_s
    # the taper is many runs, each within the drift tolerance (or the noise floor) of
    # where it started: none is taken for a constant-current run
    taper = [r for r in runs if rec.time_s[r.start] > 3120 + 60]
    assert len(taper) >= 5
    assert [r.current_a for r in taper] == sorted((r.current_a for r in taper), reverse=True)


def test_a_constant_run_with_noise_is_not_split():
    t = np.arange(0.0, 3600.0, 0.1)
    i = -8.0 + np.random.default_rng(2).normal(0.0, 0.01, len(t))
    assert len(find_runs(Recording(t, i, np.full(len(t), 3.3)), Detection())) == 1
