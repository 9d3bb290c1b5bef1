"""The state of power scored on the simulated plant (``evaluate`` on a ``profile:`` input).

Every :data:`EVERY_S` of the recording the estimator's limits
(:mod:`bms_node.estimation.power`, the configuration's horizons and confidence) are taken;
each horizon's charge and discharge limit is then applied to the plant (``sim.cell``, from
its true state at that sample, re-integrated over the true current) as a constant current
for the horizon. Scored per horizon: how often the true voltage crossed its limit, how far
inside it the voltage ended where a voltage limit (not the current limit) set the published
current, and the published current over the true one (the plant's own limit by bisection,
capped at the same current limit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from bms_node.estimation import power
from bms_node.model.params import CellParams

if TYPE_CHECKING:
    from sim.cell import SimCellParams

#: How often (s of the recording) the limits are taken and tried on the plant.
EVERY_S = 300.0
PLANT_DT_S = 0.1
BISECTIONS = 20


@dataclass(frozen=True)
class Plant:
    """The simulated cell a recording came from: its parameters, the true current (A) at
    the recording's times (s) and its start SOC (fraction, rested, no hysteresis)."""

    params: SimCellParams
    time_s: np.ndarray
    current_a: np.ndarray
    soc0: float


class PowerProbe:
    """Collects the estimator's limits every :data:`EVERY_S` of a run (:meth:`observe` is
    called after each sample with its index and time)."""

    def __init__(self, estimator: power.PowerSource) -> None:
        self.estimator = estimator
        self.taken: list[tuple[int, power.PowerLimits]] = []
        self._next_s = EVERY_S

    def observe(self, k: int, time_s: float) -> None:
        """After sample ``k`` at ``time_s`` (s)."""
        if time_s >= self._next_s:
            self.taken.append((k, power.of(self.estimator)))
            self._next_s = time_s + EVERY_S


def score(cell: CellParams, plant: Plant, taken: list[tuple[int, power.PowerLimits]]
          ) -> list[dict[str, Any]]:
    """The closed-loop scores per horizon (module docstring) of the limits ``taken``."""
    from sim.cell import _integrate, _State  # the simulator only for simulated inputs

    p = plant.params
    start = _State(plant.soc0, 0.0, (0.0,) * len(p.branches))

    def margin(state: _State, sign: float, magnitude_a: float, horizon_s: float) -> float:
        """How far inside its limit (V) the plant's voltage stays under sign·magnitude."""
        n = max(1, round(horizon_s / PLANT_DT_S))
        arrays, _ = _integrate(p, np.arange(1, n + 1) * PLANT_DT_S,
                               np.full(n, sign * magnitude_a), state, dt0_s=PLANT_DT_S)
        v = arrays["voltage_v"]
        return (cell.limits.voltage_max_v - float(v.max()) if sign > 0
                else float(v.min()) - cell.limits.voltage_min_v)

    rows: dict[float, list[tuple[float, bool, float]]] = {}
    for k, lim in taken:
        _, state = _integrate(p, plant.time_s[:k + 1], plant.current_a[:k + 1], start)
        for h, horizon in enumerate(lim.horizons_s):
            for current, by_current, cap in (
                    (lim.pack_charge_current_a[h], lim.charge_by_current[h, 0],
                     cell.limits.current_max_a),
                    (lim.pack_discharge_current_a[h], lim.discharge_by_current[h, 0],
                     cell.limits.current_min_a)):
                sign, published = (1.0 if cap > 0 else -1.0), abs(float(current))
                got = margin(state, sign, published, horizon)
                lo, hi = 0.0, abs(cap)
                if margin(state, sign, hi, horizon) >= 0.0:
                    lo = hi
                for _ in range(BISECTIONS if lo < hi else 0):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if margin(state, sign, mid, horizon) >= 0.0 else (lo, mid)
                ratio = published / lo if lo > 0 else 1.0
                rows.setdefault(horizon, []).append((got, bool(by_current), ratio))
    out = []
    for horizon, trials in rows.items():
        margins = np.array([t[0] for t in trials])
        voltage_set = np.array([not t[1] for t in trials])
        ratios = np.array([t[2] for t in trials])
        ends = 1e3 * margins[voltage_set & (margins >= 0.0)]
        out.append({
            "horizon_s": horizon, "trials": len(trials),
            "crossed_pct": float(100.0 * np.mean(margins < 0.0)),
            "voltage_limited": int(voltage_set.sum()),
            "end_margin_mv_mean": float(ends.mean()) if ends.size else None,
            "end_margin_mv_max": float(ends.max()) if ends.size else None,
            "limit_over_true_min": float(ratios.min()),
        })
    return out
