"""RelaxationFit: the line through a rest's samples and the range of what is left to relax."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.estimation.rest import RelaxationFit


def fit_of(time_s, voltage_v) -> RelaxationFit:
    fit = RelaxationFit()
    for t, v in zip(time_s, voltage_v, strict=True):
        fit.add(float(t), float(v))
    return fit


def test_a_steady_voltage_has_nothing_left_to_relax():
    t = np.arange(0.1, 120.05, 0.1)
    r = fit_of(t, np.full_like(t, 3.3)).relaxation(1800.0)
    assert r.voltage_v == pytest.approx(3.3)
    assert r.remaining_low_v == pytest.approx(0.0, abs=1e-9)
    assert r.remaining_high_v == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("taus, amplitudes", [((800.0,), (0.04,)),
                                              ((2.0, 40.0, 800.0), (0.01, 0.03, 0.04)),
                                              ((1800.0,), (0.02,))])
@pytest.mark.parametrize("sign", [1.0, -1.0])  # after a discharge (rising), after a charge
def test_the_range_covers_a_relaxation_of_one_sign(taus, amplitudes, sign):
    """After an hour, a minute or a second of rest, exponentials of one sign with τ up to
    1800 s: what is still to come at the fit's end (OCV − voltage) always lies in the range,
    even with 1 mV of sensor noise, and the range is one-sided once the rate is clear."""
    rng = np.random.default_rng(3)
    for start_s in (1.0, 60.0, 3600.0):
        t = np.arange(0.1, 120.05, 0.1)
        left = sign * sum(a * np.exp(-(start_s + t) / tau)
                          for a, tau in zip(amplitudes, taus, strict=True))
        v = 3.3 - left + rng.normal(0.0, 0.001, t.size)
        r = fit_of(start_s + t, v).relaxation(1800.0)
        assert r.remaining_low_v <= left[-1] <= r.remaining_high_v, (taus, start_s)
        if abs(r.rate_v_per_s) > 2.0 * r.rate_se_v_per_s:
            side = r.remaining_low_v if sign > 0 else r.remaining_high_v
            assert side == 0.0 and np.sign(r.rate_v_per_s) == sign


def test_noise_widens_the_range_to_both_sides_through_the_rates_standard_error():
    t = np.arange(0.1, 120.05, 0.1)
    noisy = fit_of(t, 3.3 + np.random.default_rng(1).normal(0.0, 0.001, t.size))
    r = noisy.relaxation(1800.0)
    assert r.rate_se_v_per_s == pytest.approx(0.001 / np.sqrt(np.sum((t - t.mean()) ** 2)),
                                              rel=0.1)
    assert r.remaining_low_v < 0.0 < r.remaining_high_v  # no clear rate: either way
    assert r.remaining_high_v - r.remaining_low_v == pytest.approx(
        1800.0 * 4.0 * r.rate_se_v_per_s)  # 1800 s x (rate ± 2 se)


def test_reset_and_too_few_samples():
    fit = fit_of([0.0, 1.0, 2.0], [3.0, 3.1, 3.2])
    assert fit.relaxation(10.0).rate_v_per_s == pytest.approx(0.1)
    fit.reset()
    assert fit.samples == 0
    fit.add(5.0, 3.0)
    fit.add(6.0, 3.0)
    with pytest.raises(ValueError, match="at least 3 samples"):
        fit.relaxation(10.0)
    fit2 = fit_of([1.0, 1.0, 1.0], [3.0, 3.0, 3.0])
    with pytest.raises(ValueError, match="different times"):
        fit2.relaxation(10.0)
