"""Table 7 metric definitions."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.evaluation import metrics


def test_convergence_needs_the_band_held_for_hold_s():
    t = np.arange(0, 1000.0, 1.0)
    err = np.full(len(t), 5.0)
    err[100:150] = 1.0   # enters the band for 50 s only
    err[200:] = 1.5      # enters for good at 200 s
    err[600] = 2.5       # one excursion at 600 s
    assert metrics.convergence_index(t, err, 2.0, 300.0) == 200  # 400 s until the exit
    assert metrics.convergence_index(t, err, 2.0, 500.0) == 601  # to the end counts
    assert metrics.convergence_index(t, err, 2.0, 30.0) == 100
    assert metrics.convergence_index(t, err, 3.0, 900.0) == 200
    assert metrics.convergence_index(t, np.full(len(t), 9.0)) is None


def test_compute_scores_from_convergence_on():
    t = np.arange(0, 2000.0, 1.0)
    true = np.full(len(t), 0.5)
    est = true + np.where(t < 100, 0.3, 0.01)
    est[1500] = true[1500] + 0.015  # inside the band, counts in max
    std = np.full(len(t), 0.0101)
    m = metrics.compute(t, est, true, std)
    assert m.convergence_s == 100.0
    assert m.max_error_pct == pytest.approx(1.5)
    assert m.mean_error_pct == pytest.approx(1.0, abs=1e-3)
    assert m.rms_z == pytest.approx(1.0 / 1.01, abs=1e-3)
    assert m.within_1sigma == pytest.approx(1899 / 1900)
    assert m.mean_soc_std_pct == pytest.approx(1.01)


def test_never_converging_run_has_no_scores():
    t = np.arange(0, 100.0, 1.0)
    m = metrics.compute(t, np.full(100, 0.9), np.full(100, 0.1), np.full(100, 0.01))
    assert m.convergence_s is None and m.max_error_pct is None
