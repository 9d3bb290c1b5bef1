"""Conditioning the SOC on a band: the truncated-Gaussian moments of each row, the weights
× mass, the share of the cloud made even over the band, the restart of a cell with no
mass inside."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bms_node.estimation import gaussian
from bms_node.estimation.gaussian import (
    BIAS,
    P00,
    P01,
    P02,
    P11,
    P12,
    P22,
    ROWS,
    SOC,
    UP,
)
from bms_node.estimation.kernel import condition_on_band


def one_row(soc=0.5, soc_std=0.1, up=0.01, bias=0.02, corr_up=0.5, corr_b=-0.3) -> np.ndarray:
    s = np.zeros((ROWS, 1))
    s[SOC], s[UP], s[BIAS] = soc, up, bias
    s[P00], s[P11], s[P22] = soc_std**2, 0.02**2, 0.03**2
    s[P01] = corr_up * soc_std * 0.02
    s[P02] = corr_b * soc_std * 0.03
    s[P12] = 0.1 * 0.02 * 0.03
    return s


def test_the_normal_cdf_is_within_1e_7_of_erf():
    x = np.linspace(-8.0, 8.0, 2001)
    exact = np.array([0.5 * (1.0 + math.erf(v / math.sqrt(2.0))) for v in x])
    assert np.max(np.abs(gaussian._normal_cdf(x) - exact)) < 1e-7


def test_a_row_truncated_to_a_band_has_the_moments_of_the_conditioned_gaussian():
    """Against Monte Carlo of the same 3-D Gaussian kept where SOC is in [0.45, 0.7]."""
    s = one_row()
    mean = s[[SOC, UP, BIAS], 0]
    cov = np.array([[s[P00, 0], s[P01, 0], s[P02, 0]], [s[P01, 0], s[P11, 0], s[P12, 0]],
                    [s[P02, 0], s[P12, 0], s[P22, 0]]])
    draws = np.random.default_rng(0).multivariate_normal(mean, cov, 2_000_000)
    kept = draws[(draws[:, 0] >= 0.45) & (draws[:, 0] <= 0.7)]
    mass = gaussian.truncate_soc(s, 0.45, 0.7)
    assert mass[0] == pytest.approx(len(kept) / len(draws), abs=1e-3)
    assert s[[SOC, UP, BIAS], 0] == pytest.approx(kept.mean(axis=0), abs=3e-4)
    got = np.array([[s[P00, 0], s[P01, 0], s[P02, 0]], [s[P01, 0], s[P11, 0], s[P12, 0]],
                    [s[P02, 0], s[P12, 0], s[P22, 0]]])
    np.testing.assert_allclose(got, np.cov(kept.T), rtol=0.02, atol=2e-8)


def test_a_row_far_outside_the_band_has_no_mass_and_is_clipped_into_it():
    s = one_row(soc=0.1, soc_std=0.01)
    mass = gaussian.truncate_soc(s, 0.6, 0.8)
    assert mass[0] == 0.0 and s[SOC, 0] == 0.6 and s[P00, 0] == pytest.approx(1e-4)


def cloud(cells: int, m: int, centre: float, seed: int = 1):
    rng = np.random.default_rng(seed)
    s = np.zeros((ROWS, cells, m))
    s[SOC] = np.clip(centre + 0.1 * rng.standard_normal((cells, m)), 0.0, 1.0)
    s[P00], s[P11], s[P22] = 1e-4, 1e-4, 4e-4
    w = rng.random((cells, m))
    return s, w / w.sum(axis=1, keepdims=True)


def test_conditioning_weights_by_mass_and_keeps_a_share_even_over_the_band():
    """Two cells of 50 particles, 10 to be even over the band: the first cell is
    conditioned on [0.5, 0.6] (its 10 lightest particles even over it, 10/50 of the weight,
    the rest × their mass); the second is not listed and unchanged."""
    s, w = cloud(2, 50, 0.55)
    before, w_before = s.copy(), w.copy()
    mass = gaussian.truncate_soc(before[:, 0, :].copy(), 0.5, 0.6)
    new_w = condition_on_band(s, w, np.array([0]), np.array([0.5]), np.array([0.6]), 10, 0.03)
    np.testing.assert_array_equal(s[:, 1], before[:, 1])
    np.testing.assert_array_equal(new_w[1], w_before[1])
    assert new_w[0].sum() == pytest.approx(1.0)
    assert np.all((s[SOC, 0] >= 0.5) & (s[SOC, 0] <= 0.6))
    even = np.isclose(new_w[0], 1.0 / 50)
    assert even.sum() >= 10
    light = np.argsort(w_before[0] * mass)[:10]
    np.testing.assert_allclose(np.sort(s[SOC, 0, light]), 0.5 + 0.1 * (np.arange(10) + 0.5)
                               / 10)
    assert np.all(s[BIAS, 0, light] == 0.0) and np.all(s[P22, 0, light] == 0.03**2)
    others = np.setdiff1d(np.arange(50), light)
    expected = w_before[0, others] * mass[others]
    np.testing.assert_allclose(new_w[0, others], expected / expected.sum() * 0.8, rtol=1e-9)


def test_a_cell_with_no_mass_in_its_band_restarts_even_over_it():
    s, w = cloud(1, 20, 0.2)
    s[SOC] = 0.2
    new_w = condition_on_band(s, w, np.array([0]), np.array([0.8]), np.array([0.9]), 4, 0.03)
    np.testing.assert_allclose(new_w[0], 1.0 / 20)
    np.testing.assert_allclose(np.sort(s[SOC, 0]), 0.8 + 0.1 * (np.arange(20) + 0.5) / 20)
