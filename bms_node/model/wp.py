"""The polarization weight ``wp`` of the DPR model: Eq. 6 rate law and its e30/dI/dt tracker."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from bms_node.model.params import WpLaw


def wp_rate_per_s(law: WpLaw, current_c: np.ndarray | float, e30_c: np.ndarray | float,
                  didt_c_per_s: np.ndarray | float) -> np.ndarray | np.float64:
    """dwp/dt in 1/s by Eq. 6, from the current (C-rate, charge > 0), e30 (C) and dI/dt (C/s).

    Branches: ``e30 >= e30_threshold_c`` → ``fall_fluct_per_s``; else ``|dI/dt| >
    didt_fall_c_per_s`` → ``fall_step_per_s``; else ``|dI/dt| > didt_hold_c_per_s`` → 0; else
    ``a·I² + b·I + c``.
    """
    if (isinstance(current_c, float | int) and isinstance(e30_c, float | int)
            and isinstance(didt_c_per_s, float | int)):
        return np.float64(_rate(law, current_c, e30_c, didt_c_per_s))
    current_c = np.asarray(current_c, dtype=float)
    slope = np.abs(np.asarray(didt_c_per_s, dtype=float))
    a, b, c = law.rise_poly
    rise = (a * current_c + b) * current_c + c
    calm = np.where(slope > law.didt_fall_c_per_s, law.fall_step_per_s,
                    np.where(slope > law.didt_hold_c_per_s, 0.0, rise))
    return np.where(np.asarray(e30_c) >= law.e30_threshold_c, law.fall_fluct_per_s, calm)


def _rate(law: WpLaw, current_c: float, e30_c: float, didt_c_per_s: float) -> float:
    """Scalar form of :func:`wp_rate_per_s` (same branches), for the per-sample tracker."""
    if e30_c >= law.e30_threshold_c:
        return law.fall_fluct_per_s
    slope = abs(didt_c_per_s)
    if slope > law.didt_fall_c_per_s:
        return law.fall_step_per_s
    if slope > law.didt_hold_c_per_s:
        return 0.0
    a, b, c = law.rise_poly
    return (a * current_c + b) * current_c + c


@dataclass
class WpTracker:
    """Integrates ``wp`` from a stream of (current_a, dt_s) samples; no clocks, no I/O.

    e30 (Eq. 5) is the time-weighted standard deviation of the current over the last
    ``law.window_s`` seconds (each sample weighted by its ``dt_s``); dI/dt is the difference
    to the previous sample over ``dt_s``. ``wp`` is clamped to [0, 1].
    """

    law: WpLaw
    capacity_ah: float
    wp: float = 0.0

    def __post_init__(self) -> None:
        self._window: deque[tuple[float, float]] = deque()
        self._sums = [0.0, 0.0, 0.0]  # Σw, Σw·I, Σw·I² over the window (w = dt_s)
        self._updates = 0
        self.previous_current_a: float | None = None
        self.e30_c = 0.0
        self.didt_c_per_s = 0.0

    def update(self, current_a: float, dt_s: float) -> float:
        """Take one sample (current in A, charge > 0; ``dt_s`` since the previous); return wp."""
        self._window.append((current_a, dt_s))
        self._add(current_a, dt_s, 1.0)
        while len(self._window) > 1 and self._sums[0] - self._window[0][1] >= self.law.window_s:
            self._add(*self._window.popleft(), -1.0)
        self._updates += 1
        if self._updates % 1024 == 0:
            self._resum()
        self.e30_c = self._std_a() / self.capacity_ah
        previous = self.previous_current_a
        self.didt_c_per_s = (0.0 if previous is None or dt_s <= 0
                             else (current_a - previous) / dt_s / self.capacity_ah)
        self.previous_current_a = current_a
        rate = _rate(self.law, current_a / self.capacity_ah, self.e30_c, self.didt_c_per_s)
        self.wp = min(1.0, max(0.0, self.wp + rate * dt_s))
        return self.wp

    def _add(self, current_a: float, dt_s: float, sign: float) -> None:
        sums = self._sums
        sums[0] += sign * dt_s
        sums[1] += sign * dt_s * current_a
        sums[2] += sign * dt_s * current_a * current_a

    def _resum(self) -> None:
        """Recompute the running sums from the window (bounds floating-point drift)."""
        self._sums = [0.0, 0.0, 0.0]
        for current_a, dt_s in self._window:
            self._add(current_a, dt_s, 1.0)

    def _std_a(self) -> float:
        total, first, second = self._sums
        if total <= 0:
            return 0.0
        mean = first / total
        return max(second / total - mean * mean, 0.0) ** 0.5

    def state(self) -> dict[str, float | list[float] | list[list[float]] | None]:
        """JSON-serializable state; :meth:`set_state` restores it exactly."""
        return {"wp": self.wp, "previous_current_a": self.previous_current_a,
                "updates": self._updates, "sums": list(self._sums),
                "window": [[i, w] for i, w in self._window]}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`state` dict (raises ValueError on a malformed one)."""
        try:
            window = [(float(i), float(w)) for i, w in state["window"]]
            wp = float(state["wp"])
            prev = state["previous_current_a"]
            prev = None if prev is None else float(prev)
            updates = int(state["updates"])
            sums = [float(v) for v in state["sums"]]
            if len(sums) != 3:
                raise ValueError("sums must hold 3 numbers")
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"wp tracker state malformed: {exc!r}") from None
        if not 0.0 <= wp <= 1.0:
            raise ValueError(f"wp tracker state: wp {wp!r} outside [0, 1]")
        self.wp, self.previous_current_a = wp, prev
        self._window = deque(window)
        self._updates = updates
        self._sums = sums
        self.e30_c = self._std_a() / self.capacity_ah
