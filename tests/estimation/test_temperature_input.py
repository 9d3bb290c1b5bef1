"""Temperature input rules: a stuck, missing or implausible sensor gets its status and a
substitute with a widened sigma, never a silent wrong parameter set."""

from __future__ import annotations

import numpy as np

from bms_node.estimation.temperature_input import MISSING, OK, RANGE, STALE, choose


def test_good_readings_are_used_as_they_are():
    got = choose(np.array([1.0, 2.0]), np.array([0.1, 0.2]), np.full(2, np.nan), 25.0)
    np.testing.assert_array_equal(got.temperature_c, [1.0, 2.0])
    np.testing.assert_array_equal(got.status, [OK, OK])
    np.testing.assert_array_equal(got.std_k, [0.0, 0.0])


def test_bad_readings_get_a_status_and_the_packs_median_with_a_wider_sigma():
    readings = np.array([-40.0, 3.0, np.nan, 5.0, 4.0, 120.0])
    ages = np.array([0.1, 2.0, np.inf, 0.1, 0.1, 0.1])
    got = choose(readings, ages, np.full(6, 10.0), 25.0)
    np.testing.assert_array_equal(got.status, [RANGE, STALE, MISSING, OK, OK, RANGE])
    np.testing.assert_array_equal(got.temperature_c, [4.5, 4.5, 4.5, 5.0, 4.0, 4.5])
    assert np.all(got.std_k[[0, 1, 2, 5]] > 0) and np.all(got.std_k[[3, 4]] == 0)


def test_without_any_good_reading_the_last_good_one_then_the_reference():
    got = choose(np.array([np.nan, -40.0]), np.array([np.inf, 0.0]),
                 np.array([7.0, np.nan]), 25.0)
    np.testing.assert_array_equal(got.temperature_c, [7.0, 25.0])
    np.testing.assert_array_equal(got.status, [MISSING, RANGE])
