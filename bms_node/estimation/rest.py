"""Rest checks: a rested cell's voltage says where its SOC can be.

:class:`RestCheck` follows the measurements; whenever the cell rests (|I| ≤ ``current_c`` ×
capacity) it compares the estimate with the SOC range the rested voltage allows: that
voltage is the OCV to within the cell's hysteresis half-gap (``ocv_hysteresis_v``), a
tolerance (sensor, OCV table) and the relaxation still to come (:class:`RelaxationFit`).
From :data:`EARLY_S` into a rest an estimate whose ± ``sigmas`` σ lies wholly outside that
range contradicts it (checked every sample, acted on once per rest before the first full
check); at ``check_s``, 2×, 4×, 8× ... that long into the rest the full check also narrows
the estimate where the range is narrower than ± ``sigmas`` σ. Nothing here changes the
estimate: the estimator acts on the :class:`RestVerdict`. Pure arithmetic: no clock, no I/O.

How far a resting cell's voltage still is from its OCV, from the rest's own samples: after
a load the terminal voltage relaxes toward the OCV as a sum of exponentials. While
they all relax the same way (one sign) with time constants of at most τ, what is left to
come is at most τ × the present rate of change: Σ aᵢ·e^(−t/τᵢ) ≤ τ·Σ (aᵢ/τᵢ)·e^(−t/τᵢ).
:class:`RelaxationFit` fits a straight line to the rest's (time, voltage) samples by least
squares (running sums, no sample kept) and gives that bound with the rate taken 2 standard
errors high, so sensor noise widens it instead of hiding a relaxation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bms_node.model.params import CellParams

#: From this long into a rest (s) the rested voltage may contradict the estimate.
EARLY_S = 30.0
#: Outcomes of a check: the SOC restarts on the voltage's range, is narrowed to where both
#: agree, or stays as it is.
OUTCOMES = ("restart", "narrow", "agree")


@dataclass(frozen=True)
class RestSettings:
    """When a rest is checked and how wide the rested voltage's SOC range is.

    :param current_c: |I| ≤ this × capacity (C-rate) is rest.
    :param check_s: the first full check this long into a rest (measurement time, s), the
        next ones at 2×, 4×, ... that.
    :param voltage_tolerance_v: the rested voltage is the OCV within the hysteresis
        half-gap + this (V) + the relaxation still to come.
    :param relaxation_tau_s: the slowest relaxation time constant (s): what is left to
        relax is at most this × the voltage's rate of change (+ 2 standard errors).
    :param sigmas: an estimate's range is ± this many σ.
    """

    current_c: float = 0.05
    check_s: float = 120.0
    voltage_tolerance_v: float = 0.005
    relaxation_tau_s: float = 1800.0
    sigmas: float = 3.0


@dataclass(frozen=True)
class RestVerdict:
    """One check: the rest so far, the SOC range its voltage allows, the estimate's, and
    the outcome (:data:`OUTCOMES`) with the SOC band it leaves (fractions; for ``agree``,
    the estimate's own ± ``sigmas`` σ). ``final``: a full check (not an early one)."""

    outcome: str
    final: bool
    rested_s: float
    voltage_v: float
    rate_v_per_s: float
    rate_se_v_per_s: float
    remaining_v: float
    band_v: float
    voltage_soc: tuple[float, float]
    estimate_soc: float
    estimate_spread: float
    sigmas: float
    soc_band: tuple[float, float]

    def describe(self) -> str:
        """What the rest said and what the estimate was, for a log line."""
        low, high = self.voltage_soc
        return (f"{self.voltage_v:.4f} V after {self.rested_s:.0f} s at rest, moving "
                f"{1e6 * self.rate_v_per_s:+.1f} ± {1e6 * self.rate_se_v_per_s:.1f} µV/s "
                f"(relaxation left ≤ {1000 * self.remaining_v:.1f} mV), says SOC "
                f"{100 * low:.1f}-{100 * high:.1f} % (OCV ± {1000 * self.band_v:.1f} mV), the "
                f"estimate {100 * self.estimate_soc:.1f} % ± {100 * self.estimate_spread:.1f} "
                f"% ({self.sigmas:g} σ)")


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

    def state(self) -> dict[str, Any]:
        """JSON-able state for :meth:`set_state`."""
        return {"n": self._n, "t0_s": self._t0_s, "v0_v": self._v0_v, "sums": list(self._sums),
                "last_t_s": self._last_t_s}

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`; raises ValueError (unchanged) if malformed."""
        try:
            n = state["n"]
            values = [float(state[k]) for k in ("t0_s", "v0_v", "last_t_s")]
            sums = [float(v) for v in state["sums"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"relaxation fit state malformed ({exc!r})") from None
        if (isinstance(n, bool) or not isinstance(n, int) or n < 0 or len(sums) != 5
                or not all(math.isfinite(v) for v in (*values, *sums))):
            raise ValueError(f"relaxation fit state implausible: {state!r}")
        self._n, self._sums = n, sums
        self._t0_s, self._v0_v, self._last_t_s = values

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


class RestCheck:
    """Follows the samples of one cell and judges its estimate at rest (module docstring).

    :meth:`observe` every sample with a voltage; when it returns True, :meth:`judge` the
    estimate before the sample's own update."""

    def __init__(self, settings: RestSettings, cell: CellParams) -> None:
        self.settings = settings
        self._cell = cell
        self._fit = RelaxationFit()
        self.reset()

    def reset(self) -> None:
        """The rest (if any) is broken: by a load, or by time that passed unobserved."""
        self._rested_s = 0.0
        self._next_check_s = self.settings.check_s
        self._restarted = False  # an early contradiction has restarted the SOC in this rest
        if self._fit.samples:
            self._fit.reset()

    @property
    def rested_s(self) -> float:
        """Measurement time (s) of the current rest; 0 under load."""
        return self._rested_s

    def observe(self, current_a: float, voltage_v: float, dt_s: float) -> bool:
        """Count one sample (A, charge > 0; V; s since the last); True if a check is due."""
        if abs(current_a) > self.settings.current_c * self._cell.capacity_ah:
            if self._rested_s > 0.0:
                self.reset()
            return False
        self._rested_s += dt_s
        self._fit.add(self._rested_s, voltage_v)
        if self._fit.samples < 3 or self._rested_s < EARLY_S - 1e-9:
            return False
        return self._rested_s >= self._next_check_s - 1e-9 or not self._restarted

    def judge(self, soc: float, soc_std: float) -> RestVerdict | None:
        """The check that :meth:`observe` said is due, for an estimate ``soc`` ± ``soc_std``
        (fractions); None for an early check that found no contradiction."""
        rest, cell = self.settings, self._cell
        final = self._rested_s >= self._next_check_s - 1e-9
        fit = self._fit.relaxation(rest.relaxation_tau_s)
        hysteresis_v = float(np.interp(fit.voltage_v, cell.ocv_v, cell.ocv_hysteresis_v)
                             if np.ndim(cell.ocv_hysteresis_v) else cell.ocv_hysteresis_v)
        band_v = hysteresis_v + rest.voltage_tolerance_v + fit.remaining_v
        low, high = (float(np.interp(v, cell.ocv_v, cell.soc_axis))
                     for v in (fit.voltage_v - band_v, fit.voltage_v + band_v))
        spread = rest.sigmas * soc_std
        contradicts = soc + spread < low or high < soc - spread
        if final:
            while self._next_check_s <= self._rested_s + 1e-9:
                self._next_check_s *= 2.0
        elif not contradicts or self._restarted:
            return None
        if contradicts:
            outcome, band = "restart", (low, high)
            self._restarted = True
        elif high - low < 2.0 * spread:
            outcome, band = "narrow", (max(low, soc - spread), min(high, soc + spread))
        else:
            outcome, band = "agree", (max(0.0, soc - spread), min(1.0, soc + spread))
        return RestVerdict(outcome, final, self._rested_s, fit.voltage_v, fit.rate_v_per_s,
                           fit.rate_se_v_per_s, fit.remaining_v, band_v, (low, high), soc,
                           spread, rest.sigmas, band)

    def state(self) -> dict[str, Any]:
        """JSON-able state for :meth:`set_state`."""
        return {"rested_s": self._rested_s, "next_check_s": self._next_check_s,
                "restarted": self._restarted, "fit": self._fit.state()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`; raises ValueError (unchanged) if malformed."""
        try:
            rested, nxt = float(state["rested_s"]), float(state["next_check_s"])
            restarted = state["restarted"]
            fit = RelaxationFit()
            fit.set_state(state["fit"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"rest check state malformed ({exc!r})") from None
        if not (math.isfinite(rested) and rested >= 0.0 and math.isfinite(nxt) and nxt > 0.0
                and isinstance(restarted, bool)):
            raise ValueError(f"rest check state implausible: {state!r}")
        self._rested_s, self._next_check_s, self._restarted = rested, nxt, restarted
        self._fit = fit
