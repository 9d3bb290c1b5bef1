"""Eq. 6 wp law, branch by branch, and the e30 / dI/dt tracker."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.model import WpLaw, WpTracker, wp_rate_per_s

LAW = WpLaw()


@pytest.mark.parametrize(("current_c", "e30_c", "didt", "expected"), [
    (2.0, 0.0, 0.0, 2.06e-4 * 4 + 2.46e-5 * 2 + 5.99e-4),    # calm: polynomial, C-rate
    (-2.0, 0.49, 0.3, 2.06e-4 * 4 - 2.46e-5 * 2 + 5.99e-4),  # |dI/dt| = 0.3 still rises
    (1.0, 0.1, 0.35, 0.0),                                   # 0.3 < |dI/dt| <= 0.4: hold
    (1.0, 0.1, -0.4, 0.0),
    (1.0, 0.1, 0.41, -0.1),                                  # > 0.4 C/s: falls
    (1.0, 0.1, -5.0, -0.1),
    (1.0, 0.5, 0.0, -0.2),                                   # e30 >= 0.5C: fluctuating
    (0.0, 2.0, 9.0, -0.2),
])
def test_rate_branches(current_c, e30_c, didt, expected):
    assert wp_rate_per_s(LAW, current_c, e30_c, didt) == pytest.approx(expected, rel=1e-12)
    vector = wp_rate_per_s(LAW, np.array([current_c]), np.array([e30_c]), np.array([didt]))
    assert vector[0] == pytest.approx(expected, rel=1e-12)


def test_two_c_rise_takes_about_680_s():
    tracker = WpTracker(LAW, capacity_ah=8.0)
    steps = 0
    while tracker.update(16.0, 0.1) < 1.0:
        steps += 1
    assert 660 < steps * 0.1 < 700


def test_tracker_e30_is_std_of_last_window():
    tracker = WpTracker(LAW, capacity_ah=8.0)
    for k in range(600):  # square wave ±4 A, 1 s half period, over 60 s
        tracker.update(4.0 if (k // 10) % 2 else -4.0, 0.1)
    assert tracker.e30_c == pytest.approx(4.0 / 8.0, rel=1e-9)
    for _ in range(300):  # after 30 s of constant current the window is flat again
        tracker.update(2.0, 0.1)
    assert tracker.e30_c == pytest.approx(0.0, abs=1e-6)


def test_tracker_fluctuating_current_drives_wp_to_zero_and_clamps():
    tracker = WpTracker(LAW, capacity_ah=8.0, wp=0.8)
    for k in range(100):
        tracker.update(8.0 if k % 2 else -8.0, 0.1)
    assert tracker.wp == 0.0
    assert tracker.didt_c_per_s == pytest.approx(20.0)  # 16 A per 0.1 s on 8 Ah


def test_tracker_step_in_current_falls_then_holds():
    tracker = WpTracker(LAW, capacity_ah=8.0)
    for _ in range(300):  # 30 s at rest fills the e30 window
        tracker.update(0.0, 0.1)
    tracker.wp = 0.5
    tracker.update(8.0, 0.1)  # 1 C in 0.1 s: 10 C/s > 0.4 → −0.1 /s · 0.1 s
    assert tracker.wp == pytest.approx(0.5 - 0.01)
    tracker.update(8.0 + 0.35 * 0.8, 0.1)  # 0.35 C/s: hold
    assert tracker.wp == pytest.approx(0.49)


def test_tracker_state_round_trip_is_exact():
    rng = np.random.default_rng(1)
    a, b = WpTracker(LAW, 8.0), WpTracker(LAW, 8.0)
    for i in rng.normal(0, 2, 500):
        a.update(float(i), 0.1)
    b.set_state(a.state())
    for i in rng.normal(0, 2, 2000):
        assert a.update(float(i), 0.1) == b.update(float(i), 0.1)
    with pytest.raises(ValueError, match="wp"):
        b.set_state({"wp": 2.0, "previous_current_a": None, "updates": 0,
                     "sums": [0, 0, 0], "window": []})
