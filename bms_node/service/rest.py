"""How far a resting cell's voltage still is from its OCV, from the rest's own samples.

After a load the terminal voltage relaxes toward the OCV as a sum of exponentials. While
they all relax the same way (one sign) with time constants of at most τ, what is left to
come is at most τ × the present rate of change: Σ aᵢ·e^(−t/τᵢ) ≤ τ·Σ (aᵢ/τᵢ)·e^(−t/τᵢ).
:class:`RelaxationFit` fits a straight line to the rest's (time, voltage) samples by least
squares (running sums, no sample kept) and gives that bound with the rate taken 2 standard
errors high, so sensor noise widens it instead of hiding a relaxation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Relaxation:
    """The rest's fitted voltage at its last sample (V), the fitted rate (V/s, + = rising),
    its standard error (V/s) and the bound on the relaxation still to come (V, >= 0)."""

    voltage_v: float
    rate_v_per_s: float
    rate_se_v_per_s: float
    remaining_v: float


class RelaxationFit:
    """Least-squares line through a rest's samples, fed one at a time."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget the samples (the rest was broken by a load)."""
        self._n = 0
        self._t0_s = self._v0_v = 0.0
        self._sums = [0.0] * 5  # Σt, Σv, Σt², Σt·v, Σv² (t, v relative to the first sample)
        self._last_t_s = 0.0

    @property
    def samples(self) -> int:
        """Samples since the last :meth:`reset`."""
        return self._n

    def add(self, time_s: float, voltage_v: float) -> None:
        """One sample at ``time_s`` (s, any origin, increasing) with ``voltage_v`` (V)."""
        if self._n == 0:
            self._t0_s, self._v0_v = time_s, voltage_v
        t, v = time_s - self._t0_s, voltage_v - self._v0_v
        s = self._sums
        s[0] += t
        s[1] += v
        s[2] += t * t
        s[3] += t * v
        s[4] += v * v
        self._n += 1
        self._last_t_s = t

    def relaxation(self, tau_s: float) -> Relaxation:
        """The fit so far and the relaxation left for time constants up to ``tau_s`` (s).

        :raises ValueError: fewer than 3 samples, or all at one time."""
        n = self._n
        st, sv, stt, stv, svv = self._sums
        if n < 3:
            raise ValueError(f"a rest fit needs at least 3 samples, has {n}")
        t_mean, v_mean = st / n, sv / n
        s_tt = stt - n * t_mean * t_mean
        if not s_tt > 0.0:
            raise ValueError("a rest fit needs samples at different times")
        s_tv = stv - n * t_mean * v_mean
        s_vv = svv - n * v_mean * v_mean
        rate = s_tv / s_tt
        scatter = max(s_vv - rate * s_tv, 0.0) / (n - 2)
        se = math.sqrt(scatter / s_tt)
        end = self._v0_v + v_mean + rate * (self._last_t_s - t_mean)
        return Relaxation(end, rate, se, tau_s * (abs(rate) + 2.0 * se))
