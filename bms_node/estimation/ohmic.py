"""Ohmic resistance from voltage steps: a check of the cell file's Rb against the cell.

Between two samples 0.1 s apart, a current step ΔI (A) moves the terminal voltage by
about Rb·ΔI (V): OCV and the polarization voltages change little in 0.1 s. The ratio of
the measured steps ΔU to the steps the cell file predicts, x = Rb(SOC)·ΔI, is the least-
squares slope k = Σ x·ΔU / Σ x² over steps with |x| ≥ ``min_step_v`` (smaller steps are
mostly sensor noise). SOC errors, the bias and slow model error cancel in the
differences, so k says how the cell's resistance compares to its file's — an aged cell
(resistance up by 40 %: k up by 40 %) long before SOC error builds up.

The ratio is never exactly 1 even on the cell the file was fitted on (the one-sample
step sees part of the fast polarization that the pulse fit folds into Rb differently), so
``bms-node identify`` stores that cell's own ratio (``rb_step_ratio`` in the cell file)
and the filter scales Rb by k / ``rb_step_ratio`` (:class:`OhmicTracker`), past a dead
band. When that scale moves past the dead band, the estimator reopens its SOC variance to
the initial one and restarts the bias (what the old model concluded is void), and while
the scale is not 1 it counts |scale − 1|·Rp·|I| as model error (the polarization of a cell
whose ohmic resistance moved may be off by as much), which widens the SOC σ and reports
model mismatch.

Pure numerics: no I/O, no clocks. Sign: current positive = charge, U = Uocv + I·Rb + Up.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class OhmicSettings:
    """:param min_step_v: smallest predicted step |Rb·ΔI| (V) that counts.
    :param window_steps: the fit forgets with factor 1 − 1/window_steps per counted step.
    :param prior_steps: the fit starts at k = reference as if from this many steps of
        ``min_step_v`` (it moves only once the data outweigh that).
    :param scale_min: lowest applied scale (k / reference is clipped to it).
    :param scale_max: highest applied scale.
    :param deadband: deviations |k / reference − 1| up to this are left to the filter's
        noise model (its ``current_ohm`` allows ~10 % Rb error); the applied scale ramps
        from 1 at ``deadband`` to the full k / reference at twice it. The filter is
        sensitive to small Rb changes on a far-off start (the estimated SOC's Rb is then
        not the cell's), so only a clear resistance change (ageing, a wrong cell file) is
        acted on.
    :param max_gap_s: a sample further than this (s) from the previous one is no step;
        logger jitter is tolerated (:data:`GAP_JITTER`: a 1 s logger whose samples come
        1.001–1.01 s apart still counts against ``max_gap_s: 1.0``).
    """

    min_step_v: float = 0.005
    window_steps: float = 2000.0
    prior_steps: float = 50.0
    scale_min: float = 0.5
    scale_max: float = 3.0
    deadband: float = 0.08
    max_gap_s: float = 1.0


def step_ratio(recordings: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
               min_step_v: float) -> tuple[float, int]:
    """(k, steps used) over recordings of (current A, voltage V, the cell file's Rb in Ω at
    each sample's SOC): measured ΔU over predicted Rb·ΔI, one least-squares fit over all.

    Pass samples close enough (0.1 s) that OCV and Up barely move between two of them.

    :raises ValueError: no step reaches ``min_step_v``.
    """
    sxx = sxy = 0.0
    used = 0
    for current_a, voltage_v, rb_ohm in recordings:
        x = np.asarray(rb_ohm, dtype=float)[1:] * np.diff(np.asarray(current_a, dtype=float))
        y = np.diff(np.asarray(voltage_v, dtype=float))
        m = np.abs(x) >= min_step_v
        sxx += float(x[m] @ x[m])
        sxy += float(x[m] @ y[m])
        used += int(m.sum())
    if not used:
        raise ValueError(f"no current step moves the voltage by >= {min_step_v} V "
                         f"(Rb·ΔI): cannot compare the resistance")
    return sxy / sxx, used


#: Relative tolerance of the ``max_gap_s`` test (sample timing jitter).
GAP_JITTER = 0.05


class OhmicTracker:
    """Recursive :func:`step_ratio` with forgetting; :attr:`scale` is what Rb is multiplied
    by in the filter (k / ``reference``, bounded).

    :param reference: the ratio of the cell the file was identified on (``rb_step_ratio``).
    """

    def __init__(self, settings: OhmicSettings, reference: float = 1.0) -> None:
        if not (math.isfinite(reference) and reference > 0.0):
            raise ValueError(f"reference ratio must be > 0, got {reference!r}")
        self.settings = settings
        self.reference = reference
        prior = settings.prior_steps * settings.min_step_v**2
        self._sxx, self._sxy = prior, prior * reference
        self._last: tuple[float, float] | None = None  # (current A, voltage V) of the last sample
        self.steps = 0
        self._anchor = 1.0  # the scale the filter last reconverged at

    @property
    def ratio(self) -> float:
        """Fitted k = measured step / predicted step (1 = the cell file's Rb is right)."""
        return self._sxy / self._sxx

    @property
    def scale(self) -> float:
        """Rb multiplier for the filter: k / reference past the dead band, within bounds."""
        s = self.settings
        deviation = self.ratio / self.reference - 1.0
        if s.deadband > 0.0:
            deviation *= min(max(abs(deviation) / s.deadband - 1.0, 0.0), 1.0)
        return min(max(1.0 + deviation, s.scale_min), s.scale_max)

    def update(self, current_a: float, voltage_v: float, rb_ohm: float, dt_s: float) -> None:
        """One sample (A, V), the file's Rb (Ω) at the estimated SOC, Δt (s) since the last."""
        last, self._last = self._last, (current_a, voltage_v)
        if last is None or dt_s > self.settings.max_gap_s * (1.0 + GAP_JITTER):
            return
        x = rb_ohm * (current_a - last[0])
        if abs(x) < self.settings.min_step_v:
            return
        keep = 1.0 - 1.0 / self.settings.window_steps
        self._sxx = keep * self._sxx + x * x
        self._sxy = keep * self._sxy + x * (voltage_v - last[1])
        self.steps += 1

    def rescaled(self) -> bool:
        """True (once) when :attr:`scale` has moved more than the dead band since the last
        True: the model changed, and what the filter concluded with the old one is void."""
        scale = self.scale
        if abs(scale - self._anchor) <= self.settings.deadband:
            return False
        self._anchor = scale
        return True

    def gap(self) -> None:
        """No voltage for a while (stale input, restart from rest): the next sample is no step."""
        self._last = None

    def state(self) -> dict[str, Any]:
        """JSON-serializable state for :meth:`set_state`."""
        return {"sxx": self._sxx, "sxy": self._sxy, "steps": self.steps,
                "last": None if self._last is None else list(self._last),
                "anchor": self._anchor}

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`; raises ValueError (unchanged) on malformed input."""
        try:
            sxx, sxy, steps = float(state["sxx"]), float(state["sxy"]), int(state["steps"])
            last = state["last"]
            last = None if last is None else (float(last[0]), float(last[1]))
            anchor = float(state["anchor"])
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ValueError(f"ohmic tracker state malformed ({exc!r})") from None
        if not (math.isfinite(sxx) and sxx > 0.0 and math.isfinite(sxy)
                and math.isfinite(anchor) and anchor > 0.0):
            raise ValueError(f"ohmic tracker state: sums {sxx!r}, {sxy!r} or anchor "
                             f"{anchor!r} not usable")
        self._sxx, self._sxy, self.steps, self._last = sxx, sxy, steps, last
        self._anchor = anchor
