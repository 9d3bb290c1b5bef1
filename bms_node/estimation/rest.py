"""Rest checks: a rested cell's voltage says where its SOC can be.

:class:`RestCheck` follows the measurements; whenever the cell rests (|I| ≤ ``current_c`` ×
capacity) it compares the estimate with the SOC range the rested voltage allows: that
voltage is the OCV to within the cell's hysteresis half-gap (``ocv_hysteresis_v``), a
tolerance (sensor, OCV table) and the relaxation still to come (:class:`RelaxationFit`).
With ``hysteresis_soc`` set, the side of the hysteresis the cell is on follows the current
(:func:`hysteresis_side`): after several ``hysteresis_soc`` of discharge the rested voltage
lies a half-gap below the OCV, not anywhere within ± that half-gap.
From :data:`EARLY_S` into a rest an estimate whose ± ``sigmas`` σ lies wholly outside that
range contradicts it (checked every sample, acted on once per rest before the first full
check); at ``check_s``, 2×, 4×, 8× ... that long into the rest the full check also narrows
the estimate where the range is narrower than ± ``sigmas`` σ. Each full check fits only the
samples since the one before (the second half of the rest so far; the first check, the
whole rest), and early checks wait until that window spans :data:`EARLY_S`: over a window
that ends now, the fitted rate of a sum of decaying exponentials of one sign is at least
its present rate, so the bound holds, and the fast relaxation right after the load no
longer inflates it (a 50 mV, 20 s relaxation: 0.16 V of bound at 240 s fitted over the
whole rest, 1.3 mV over its second half). Nothing here changes the
estimate: the estimator acts on the verdicts. One check follows the C cells of a series pack
at once (one current, a voltage each: arrays of C); a single cell is C = 1. Pure
arithmetic: no clock, no I/O.

How far a resting cell's voltage still is from its OCV, from the rest's own samples: after
a load the terminal voltage relaxes toward the OCV as a sum of exponentials. While
they all relax the same way (one sign) with time constants of at most τ, what is left to
come has the sign of the present rate of change and is at most τ × that rate:
Σ aᵢ·e^(−t/τᵢ) ≤ τ·Σ (aᵢ/τᵢ)·e^(−t/τᵢ). So a rising voltage says the OCV lies above it (by
0 to τ × the rate), a falling one below. :class:`RelaxationFit` fits a straight line to the
rest's (time, voltage) samples by least squares (running sums, no sample kept) and gives
that range with the rate taken anywhere within 2 standard errors, so sensor noise widens
it (to both sides while the rate is not clearly non-zero) instead of hiding a relaxation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bms_node.model.params import CellParams

#: From this long into a rest (s) the rested voltage may contradict the estimate.
EARLY_S = 30.0
#: The hysteresis state h is taken within ± (1 − |ĥ| + this) of the tracked ĥ: a cell whose
#: hysteresis moves slower than ``hysteresis_soc`` says is still covered once ĥ is settled.
HYSTERESIS_MARGIN = 0.25
#: Time constant (s) of the rest's lagging voltage average: the line's end overshoots a
#: curved relaxation (10 mV 120 s after 60 s at 4C), the average lags it; the OCV lies
#: beyond both, the way the voltage moves, so each edge starts from the farther of the two.
RECENT_TAU_S = 10.0
#: Outcomes of a check, by code: nothing to say (an early check that found no
#: contradiction), the SOC restarts on the voltage's range, is narrowed to where both agree,
#: or stays as it is.
NONE, RESTART, NARROW, AGREE = range(4)
OUTCOMES = ("none", "restart", "narrow", "agree")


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
    :param hysteresis_soc: the hysteresis state moves e-fold toward the side of the current
        per this much SOC throughput (fraction; one-state model, the slowest expected);
        0: the side is never taken as known (the rested voltage is the OCV ± the half-gap).
    """

    current_c: float = 0.05
    check_s: float = 120.0
    voltage_tolerance_v: float = 0.005
    relaxation_tau_s: float = 1800.0
    sigmas: float = 3.0
    hysteresis_soc: float = 0.0


@dataclass(frozen=True)
class RestVerdict:
    """One cell's check: the rest so far, the SOC range its voltage allows, the estimate's,
    and the outcome (:data:`OUTCOMES`, not "none") with the SOC band it leaves (fractions;
    for ``agree``, the estimate's own ± ``sigmas`` σ). ``final``: a full check (not an
    early one). The voltage's SOC range runs from the lower of ``voltage_v`` (the fitted
    line's end) and ``recent_v`` (the lagging average, :data:`RECENT_TAU_S`) +
    ``remaining_low_v`` + ``hysteresis_shift_v`` − ``band_v`` to the higher of the two +
    ``remaining_high_v`` + ``hysteresis_shift_v`` + ``band_v`` (V, through the OCV)."""

    outcome: str
    final: bool
    rested_s: float
    voltage_v: float
    recent_v: float
    rate_v_per_s: float
    rate_se_v_per_s: float
    remaining_low_v: float
    remaining_high_v: float
    hysteresis_shift_v: float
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
                f"(last {RECENT_TAU_S:g} s {self.recent_v:.4f} V; relaxation left "
                f"{1000 * self.remaining_low_v:+.1f} to "
                f"{1000 * self.remaining_high_v:+.1f} mV), says SOC {100 * low:.1f}-"
                f"{100 * high:.1f} % (that OCV {1000 * self.hysteresis_shift_v:+.1f} ± "
                f"{1000 * self.band_v:.1f} mV), the "
                f"estimate {100 * self.estimate_soc:.1f} % ± {100 * self.estimate_spread:.1f} "
                f"% ({self.sigmas:g} σ)")


@dataclass(frozen=True)
class Relaxation:
    """Per cell (arrays of C): the rest's fitted voltage at its last sample (V), the fitted
    rate (V/s, + = rising), its standard error (V/s) and the range of the relaxation still
    to come (V: the OCV lies between ``voltage_v`` + ``remaining_low_v`` (<= 0) and
    ``voltage_v`` + ``remaining_high_v`` (>= 0))."""

    voltage_v: np.ndarray
    rate_v_per_s: np.ndarray
    rate_se_v_per_s: np.ndarray
    remaining_low_v: np.ndarray
    remaining_high_v: np.ndarray


@dataclass(frozen=True)
class RestVerdicts:
    """A check of C cells (arrays of C; see :class:`RestVerdict` for the fields): the
    outcome code of each (:data:`OUTCOMES`), the voltage's SOC range, the estimate and its
    ± ``sigmas`` σ, and the band each outcome leaves."""

    final: bool
    rested_s: float
    sigmas: float
    outcome: np.ndarray
    fit: Relaxation
    recent_v: np.ndarray
    hysteresis_shift_v: np.ndarray
    band_v: np.ndarray
    voltage_low: np.ndarray
    voltage_high: np.ndarray
    estimate_soc: np.ndarray
    estimate_spread: np.ndarray
    band_low: np.ndarray
    band_high: np.ndarray

    def cell(self, index: int) -> RestVerdict | None:
        """Cell ``index``'s verdict (None: nothing to say)."""
        code = int(self.outcome[index])
        if code == NONE:
            return None
        f = self.fit
        return RestVerdict(
            OUTCOMES[code], self.final, self.rested_s, float(f.voltage_v[index]),
            float(self.recent_v[index]),
            float(f.rate_v_per_s[index]), float(f.rate_se_v_per_s[index]),
            float(f.remaining_low_v[index]), float(f.remaining_high_v[index]),
            float(self.hysteresis_shift_v[index]), float(self.band_v[index]),
            (float(self.voltage_low[index]), float(self.voltage_high[index])),
            float(self.estimate_soc[index]), float(self.estimate_spread[index]),
            self.sigmas, (float(self.band_low[index]), float(self.band_high[index])))


class RelaxationFit:
    """Least-squares line through a rest's samples of C voltages, fed one sample at a time
    (one time, C voltages)."""

    def __init__(self, cells: int = 1) -> None:
        self.cells = cells
        self.reset()

    def reset(self) -> None:
        """Forget the samples (the rest was broken by a load)."""
        self._n = 0
        self._t0_s = self._last_t_s = self._st = self._stt = 0.0
        zeros = np.zeros(self.cells)
        # Σv, Σt·v, Σv² per cell (t, v relative to the first sample)
        self._v0_v, self._sv, self._stv, self._svv = (zeros.copy() for _ in range(4))

    @property
    def samples(self) -> int:
        """Samples since the last :meth:`reset`."""
        return self._n

    def add(self, time_s: float, voltage_v: float | np.ndarray) -> None:
        """One sample at ``time_s`` (s, any origin, increasing) with each cell's voltage
        (V, C values or one number for one cell)."""
        voltage = np.broadcast_to(np.asarray(voltage_v, dtype=float), (self.cells,))
        if self._n == 0:
            self._t0_s = time_s
            self._v0_v = voltage.copy()
        t = time_s - self._t0_s
        v = voltage - self._v0_v
        self._st += t
        self._stt += t * t
        self._sv += v
        self._stv += t * v
        self._svv += v * v
        self._n += 1
        self._last_t_s = t

    def state(self) -> dict[str, Any]:
        """JSON-able state for :meth:`set_state`."""
        return {"n": self._n, "t0_s": self._t0_s, "last_t_s": self._last_t_s, "st": self._st,
                "stt": self._stt, "v0_v": self._v0_v.tolist(), "sv": self._sv.tolist(),
                "stv": self._stv.tolist(), "svv": self._svv.tolist()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`; raises ValueError (unchanged) if malformed."""
        try:
            n = state["n"]
            times = [float(state[k]) for k in ("t0_s", "last_t_s", "st", "stt")]
            arrays = [np.array(state[k], dtype=float) for k in ("v0_v", "sv", "stv", "svv")]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"relaxation fit state malformed ({exc!r})") from None
        if (isinstance(n, bool) or not isinstance(n, int) or n < 0
                or any(a.shape != (self.cells,) for a in arrays)
                or not all(math.isfinite(v) for v in times)
                or not all(np.all(np.isfinite(a)) for a in arrays)):
            raise ValueError(f"relaxation fit state implausible: {state!r}")
        self._n = n
        self._t0_s, self._last_t_s, self._st, self._stt = times
        self._v0_v, self._sv, self._stv, self._svv = arrays

    def relaxation(self, tau_s: float) -> Relaxation:
        """The fit so far and the relaxation left for time constants up to ``tau_s`` (s).

        :raises ValueError: fewer than 3 samples, or all at one time."""
        n = self._n
        if n < 3:
            raise ValueError(f"a rest fit needs at least 3 samples, has {n}")
        t_mean = self._st / n
        s_tt = self._stt - n * t_mean * t_mean
        if not s_tt > 0.0:
            raise ValueError("a rest fit needs samples at different times")
        v_mean = self._sv / n
        s_tv = self._stv - n * t_mean * v_mean
        s_vv = self._svv - n * v_mean * v_mean
        rate = s_tv / s_tt
        scatter = np.maximum(s_vv - rate * s_tv, 0.0) / (n - 2)
        se = np.sqrt(scatter / s_tt)
        end = self._v0_v + v_mean + rate * (self._last_t_s - t_mean)
        return Relaxation(end, rate, se, tau_s * np.minimum(rate - 2.0 * se, 0.0),
                          tau_s * np.maximum(rate + 2.0 * se, 0.0))


def hysteresis_side(side: float, current_a: float, dt_s: float, capacity_ah: float,
                    settle_soc: float) -> float:
    """The one-state hysteresis ĥ ∈ [−1, 1] after ``dt_s`` (s) at ``current_a`` (A, charge >
    0): it moves toward sign(I) e-fold per ``settle_soc`` of the ``capacity_ah`` (Ah)
    charged or discharged (dĥ/dq = (sign(I) − ĥ)/settle_soc)."""
    if current_a == 0.0 or settle_soc <= 0.0:
        return side
    target = math.copysign(1.0, current_a)
    throughput = abs(current_a) * dt_s / (3600.0 * capacity_ah)
    return target + (side - target) * math.exp(-throughput / settle_soc)


class RestCheck:
    """Follows the samples of C cells and judges their estimates at rest (module
    docstring).

    :meth:`observe` every sample; when it returns True, :meth:`judge` the estimates before
    the sample's own update."""

    def __init__(self, settings: RestSettings, cell: CellParams, cells: int = 1) -> None:
        self.settings = settings
        self.cells = cells
        self._cell = cell
        self._fit = RelaxationFit(cells)
        self.forget()

    def forget(self) -> None:
        """The history is unknown (a start, time unobserved): the rest is broken and the
        hysteresis side no longer known."""
        self._side = 0.0  # hysteresis ĥ: 0 = either side
        self.reset()

    def reset(self) -> None:
        """The rest (if any) is broken: by a load, or by time that passed unobserved."""
        self._rested_s = 0.0
        self._next_check_s = self.settings.check_s
        self._window_s = 0.0  # rest time at which the fitted samples begin
        self._recent_v: np.ndarray | None = None  # lagging average of the rest's voltages
        # cells an early contradiction has restarted in this rest
        self._restarted = np.zeros(self.cells, dtype=bool)
        if self._fit.samples:
            self._fit.reset()

    @property
    def hysteresis_side(self) -> float:
        """The tracked one-state hysteresis ĥ (−1 discharge side, +1 charge side, 0 unknown)."""
        return self._side

    def follow(self, current_a: float, dt_s: float) -> None:
        """Move the hysteresis side over ``dt_s`` (s) at ``current_a`` (A, charge > 0) without
        a voltage (:meth:`observe` does this for every sample it counts)."""
        self._side = hysteresis_side(self._side, current_a, dt_s, self._cell.capacity_ah,
                                     self.settings.hysteresis_soc)

    @property
    def rested_s(self) -> float:
        """Measurement time (s) of the current rest; 0 under load."""
        return self._rested_s

    def observe(self, current_a: float, voltage_v: float | np.ndarray, dt_s: float) -> bool:
        """Count one sample (A, charge > 0; each cell's V, NaN where missing: the sample
        then counts as rest time but is not fitted; s since the last); True if a check is
        due."""
        self.follow(current_a, dt_s)
        if abs(current_a) > self.settings.current_c * self._cell.capacity_ah:
            if self._rested_s > 0.0:
                self.reset()
            return False
        self._rested_s += dt_s
        voltage = np.asarray(voltage_v, dtype=float)
        if np.all(np.isfinite(voltage)):
            self._fit.add(self._rested_s, voltage)
            if self._recent_v is None:
                self._recent_v = np.broadcast_to(voltage, (self.cells,)).copy()
            else:
                weight = -math.expm1(-dt_s / RECENT_TAU_S)
                self._recent_v += weight * (voltage - self._recent_v)
        if self._fit.samples < 3 or self._rested_s - self._window_s < EARLY_S - 1e-9:
            return False
        return self._rested_s >= self._next_check_s - 1e-9 or not self._restarted.all()

    def judge(self, soc: float | np.ndarray, soc_std: float | np.ndarray) -> RestVerdicts | None:
        """The check that :meth:`observe` said is due, for estimates ``soc`` ± ``soc_std``
        (fractions, C values); None for an early check that found no contradiction."""
        rest, cell = self.settings, self._cell
        soc = np.broadcast_to(np.asarray(soc, dtype=float), (self.cells,))
        soc_std = np.broadcast_to(np.asarray(soc_std, dtype=float), (self.cells,))
        final = self._rested_s >= self._next_check_s - 1e-9
        fit = self._fit.relaxation(rest.relaxation_tau_s)
        hysteresis_v = (np.interp(fit.voltage_v, cell.ocv_v, cell.ocv_hysteresis_v)
                        if np.ndim(cell.ocv_hysteresis_v) else float(cell.ocv_hysteresis_v))
        # rested V = OCV + half-gap·h, h within HYSTERESIS_MARGIN + 1 − |ĥ| of ĥ
        width = 1.0 - abs(self._side) + HYSTERESIS_MARGIN
        side_low, side_high = max(self._side - width, -1.0), min(self._side + width, 1.0)
        shift_v = np.broadcast_to(-hysteresis_v * 0.5 * (side_low + side_high) + 0.0,
                                  (self.cells,))
        band_v = np.broadcast_to(hysteresis_v * 0.5 * (side_high - side_low)
                                 + rest.voltage_tolerance_v, (self.cells,))
        recent_v = fit.voltage_v if self._recent_v is None else self._recent_v.copy()
        level_low = np.minimum(fit.voltage_v, recent_v) + shift_v
        level_high = np.maximum(fit.voltage_v, recent_v) + shift_v
        low = np.interp(level_low + fit.remaining_low_v - band_v, cell.ocv_v, cell.soc_axis)
        high = np.interp(level_high + fit.remaining_high_v + band_v, cell.ocv_v, cell.soc_axis)
        spread = rest.sigmas * soc_std
        contradicts = (soc + spread < low) | (high < soc - spread)
        if final:
            while self._next_check_s <= self._rested_s + 1e-9:
                self._next_check_s *= 2.0
            self._fit.reset()  # the next checks fit only the samples after this one
            self._window_s = self._rested_s
            narrows = ~contradicts & (high - low < 2.0 * spread)
            outcome = np.where(contradicts, RESTART, np.where(narrows, NARROW, AGREE))
        else:
            contradicts &= ~self._restarted
            if not contradicts.any():
                return None
            outcome = np.where(contradicts, RESTART, NONE)
        self._restarted |= contradicts
        chosen = [outcome == RESTART, outcome == NARROW]  # else: the estimate's own range
        band_low = np.select(chosen, [low, np.maximum(low, soc - spread)],
                             np.maximum(soc - spread, 0.0))
        band_high = np.select(chosen, [high, np.minimum(high, soc + spread)],
                              np.minimum(soc + spread, 1.0))
        return RestVerdicts(final, self._rested_s, rest.sigmas, outcome, fit, recent_v, shift_v,
                            band_v, low, high, soc, spread, band_low, band_high)

    def state(self) -> dict[str, Any]:
        """JSON-able state for :meth:`set_state`."""
        return {"rested_s": self._rested_s, "next_check_s": self._next_check_s,
                "window_s": self._window_s, "hysteresis_side": self._side,
                "recent_v": None if self._recent_v is None else self._recent_v.tolist(),
                "restarted": self._restarted.tolist(), "fit": self._fit.state()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`; raises ValueError (unchanged) if malformed."""
        try:
            rested, nxt = float(state["rested_s"]), float(state["next_check_s"])
            window = float(state["window_s"])
            side = float(state.get("hysteresis_side", 0.0))  # absent in older state files
            recent = state.get("recent_v")  # absent in older ones: the fit's end alone
            recent_v = None if recent is None else np.array(recent, dtype=float)
            restarted = state["restarted"]
            fit = RelaxationFit(self.cells)
            fit.set_state(state["fit"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"rest check state malformed ({exc!r})") from None
        if not (math.isfinite(rested) and rested >= 0.0 and math.isfinite(nxt) and nxt > 0.0
                and 0.0 <= window <= rested and -1.0 <= side <= 1.0
                and (recent_v is None or (recent_v.shape == (self.cells,)
                                          and bool(np.all(np.isfinite(recent_v)))))
                and isinstance(restarted, list)
                and len(restarted) == self.cells
                and all(isinstance(r, bool) for r in restarted)):
            raise ValueError(f"rest check state implausible: {state!r}")
        self._rested_s, self._next_check_s, self._window_s = rested, nxt, window
        self._restarted = np.array(restarted, dtype=bool)
        self._fit = fit
        self._side = side
        self._recent_v = recent_v
