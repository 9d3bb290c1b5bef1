"""The slow RC branch: exact steps, the vectorized series equals them, the step response."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.model import slow
from bms_node.model.params import SlowBranch

BRANCH = SlowBranch(4.5e-3, 800.0)


def test_a_steady_current_settles_at_r_times_i_with_tau():
    t = np.arange(0.0, 5000.0, 1.0)
    us = slow.voltage(BRANCH, t, np.full(t.shape, -16.0))
    np.testing.assert_allclose(us, -16.0 * 4.5e-3 * (1.0 - np.exp(-t / 800.0)), atol=1e-15)
    assert slow.step(0.01, 0.0, 0.0, 800.0, BRANCH) == pytest.approx(0.01 / np.e)


def test_a_current_ramp_is_integrated_exactly_whatever_the_step():
    """0 → 10 A linearly over 100 s: one 100 s step equals a thousand 0.1 s ones."""
    coarse = slow.step(0.0, 0.0, 10.0, 100.0, BRANCH)
    fine_t = np.linspace(0.0, 100.0, 1001)
    fine = slow.voltage(BRANCH, fine_t, fine_t / 10.0)[-1]
    exact = 4.5e-3 * 0.1 * (100.0 - 800.0 * (1.0 - np.exp(-100.0 / 800.0)))
    assert coarse == pytest.approx(exact, rel=1e-12) and fine == pytest.approx(exact, rel=1e-12)


def test_the_vectorized_series_equals_step_by_step_on_irregular_hours():
    """Jittered 0.05-2 s samples over ~60 h (far more than the recursion's block of 600 τ
    for a 60 s branch), a 300 s gap logged as two samples, a start from 10 mV."""
    rng = np.random.default_rng(0)
    t = np.r_[0.0, np.cumsum(rng.uniform(0.05, 2.0, 200_000))]
    t = np.r_[t, t[-1] + 300.0, t[-1] + 301.0]
    i = rng.normal(0.0, 10.0, t.size)
    for branch in (BRANCH, SlowBranch(1e-3, 60.0)):
        vector = slow.voltage(branch, t, i, 0.01)
        us, loop = 0.01, [0.01]
        for k in range(1, t.size):
            us = slow.step(us, i[k - 1], i[k], t[k] - t[k - 1], branch)
            loop.append(us)
        np.testing.assert_allclose(vector, loop, rtol=0.0, atol=1e-15)
