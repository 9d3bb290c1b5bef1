"""identify's model error: measured from residuals whose statistics are known."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.identification import model_error as me
from bms_node.identification.segments import IdentificationError


def gauss_markov(n: int, dt_s: float, std: float, tau_s: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.exp(-dt_s / tau_s)
    x = np.empty(n)
    x[0] = std * rng.standard_normal()
    noise = std * np.sqrt(1.0 - a * a) * rng.standard_normal(n)
    for k in range(1, n):
        x[k] = a * x[k - 1] + noise[k]
    return x


def scored(residual: np.ndarray, dt_s: float, soc: float, current_a: float,
           source: str = "r.csv") -> me.Scored:
    n = len(residual)
    return me.Scored(source, "check", True, np.arange(n) * dt_s, np.full(n, soc),
                     np.full(n, current_a), residual)


def test_a_known_slow_error_is_measured():
    # 12 h at 1 s of a Gauss-Markov error, σ 8 mV, τ 2000 s, at rest on the plateau, plus
    # 2 mV white sensor noise
    rng = np.random.default_rng(3)
    slow = gauss_markov(43200, 1.0, 0.008, 2000.0, seed=1)
    s = scored(slow + 0.002 * rng.standard_normal(43200), 1.0, 0.5, 0.0)
    e = me.measure([s], capacity_ah=8.0)
    plateau = e.bias_std_v[2, 0]  # SOC band 20-80 %, lowest current band
    assert plateau == pytest.approx(0.008, rel=0.35)
    assert 1000.0 <= e.bias_tau_s <= 4000.0
    assert e.bias_soc_length >= 1.0  # no throughput at rest: nothing decorrelates with it
    assert e.voltage_std_v == pytest.approx(0.002, rel=0.3)
    # only that band was measured: every other band takes it, as the rule says
    np.testing.assert_allclose(e.bias_std_v, plateau)
    assert e.scored == ("check r.csv (out of sample)",)


def test_bands_are_filled_from_lower_currents_and_made_monotone():
    rms = np.array([[np.nan, np.nan, np.nan],
                    [0.004, np.nan, 0.003],
                    [np.nan, 0.02, np.nan]])
    out = me._fill(rms)
    np.testing.assert_allclose(out[1], [0.004, 0.004, 0.004])  # filled, then non-decreasing
    np.testing.assert_allclose(out[2], [0.02, 0.02, 0.02])  # the next higher band filled 0
    np.testing.assert_allclose(out[0], out[1])  # no data at all: the nearest SOC band


def test_a_larger_error_at_high_current_shows_in_its_band():
    quiet = scored(gauss_markov(20000, 1.0, 0.004, 1000.0, seed=2), 1.0, 0.5, 0.0, "a.csv")
    loud = scored(gauss_markov(20000, 1.0, 0.04, 1000.0, seed=4), 1.0, 0.5, -24.0, "b.csv")
    e = me.measure([quiet, loud], capacity_ah=8.0)  # -24 A on 8 Ah: 3C
    assert e.bias_std_v[2, 0] < 0.008 and e.bias_std_v[2, -1] > 0.025


def test_nothing_to_measure_is_an_identification_error():
    with pytest.raises(IdentificationError, match="no recording"):
        me.measure([], capacity_ah=8.0)
