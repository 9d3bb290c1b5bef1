"""Systematic resampling and weight normalization, of one row of weights or several."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.estimation.resampling import normalize_log_weights, systematic_resample


def test_exact_multiples_of_one_over_m_are_copied_exactly():
    weights = np.array([0.5, 0.25, 0.0, 0.25])
    values = np.array([1.0, 2.0, 7.0, 4.0])
    for u in (0.0, 0.3, 0.999):
        index = systematic_resample(weights, u)
        assert np.bincount(index, minlength=4).tolist() == [2, 1, 0, 1]
        assert values[index].mean() == pytest.approx(weights @ values)


def test_copies_are_floor_or_ceil_of_m_times_weight():
    rng = np.random.default_rng(7)
    for _ in range(200):
        weights = rng.dirichlet(np.full(50, 0.3))
        counts = np.bincount(systematic_resample(weights, rng.random()), minlength=50)
        assert counts.sum() == 50
        assert np.all(counts >= np.floor(50 * weights) - 1e-9)
        assert np.all(counts <= np.ceil(50 * weights) + 1e-9)


def test_weighted_mean_is_kept_in_expectation():
    rng = np.random.default_rng(11)
    weights = rng.dirichlet(np.ones(40))
    values = rng.normal(0.5, 0.2, 40)
    means = [values[systematic_resample(weights, rng.random())].mean() for _ in range(4000)]
    # systematic resampling is unbiased: the average over u is the weighted mean
    assert np.mean(means) == pytest.approx(weights @ values, abs=3e-4)
    assert np.std(means) < 0.02


def test_normalization_of_one_row_and_of_rows():
    w = normalize_log_weights(np.array([-1000.0, -1000.0 + np.log(3.0)]))
    np.testing.assert_allclose(w, [0.25, 0.75])
    rows = normalize_log_weights(np.array([[0.0, np.log(3.0)], [5.0, 5.0]]))
    np.testing.assert_allclose(rows, [[0.25, 0.75], [0.5, 0.5]])


def test_rows_are_resampled_each_as_alone():
    """Several rows (a pack's cells) at once: each row's indices are those of resampling it
    alone with its own u."""
    rng = np.random.default_rng(5)
    weights = rng.dirichlet(np.full(30, 0.5), size=4)
    u = rng.random(4)
    np.testing.assert_array_equal(systematic_resample(weights, u),
                                  [systematic_resample(w, v) for w, v in zip(weights, u,
                                                                             strict=True)])
