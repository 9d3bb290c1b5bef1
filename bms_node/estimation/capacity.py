"""Online capacity: each cell's charge capacity from its SOC at rests against the charge
counted between them.

At a rest the rested voltage says where a cell's SOC lies, whatever the filter believes
(the rest check's voltage range [low, high], :mod:`.rest`): taken as uniform on it, SOC
``(low + high)/2`` with variance ``(high − low)²/12``. Between two such anchors the pack
current moved the SOC by ΔSOC = ΔQ / Q, where ΔQ (A·h, charge > 0, coulombic efficiency on
charge) is the counted charge and Q the cell's capacity. Every pair of consecutive rests of
a cell is one point (x = ΔSOC, y = ΔQ) with errors in both: x from the two anchors, y from
the current sensor (the configuration's SOC random walk ``soc_var_per_s`` and
``soc_var_per_as`` in A·h). The capacity is the weighted total-least-squares fit y = Q·x
over the points (the approximate WTLS of Plett 2011: weights 1 / (σy² + Q²·σx²), refitted
as Q moves), with the cell file's capacity as a prior of relative σ ``prior_std``. A point
whose residual lies beyond ``gate_sigma`` of what the fit expects is refused and counted (a
glitch, a misjudged rest): one rest cannot move the capacity, and two only by what their
voltages say. Old points fade: a point's weight halves every ``memory_fec`` full equivalent
cycles of throughput after it (a capacity that fades with age is followed).

While the capacity is uncertain (relative σ r) a cell's SOC can drift by r × the net charge
since its last anchor (in capacity): :meth:`CapacityLearner.soc_variance_growth` is the
variance that adds at each step (never negative), which the filter adds to every particle.

Pure arithmetic over C cells: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Points kept per cell (the oldest beyond this are dropped; their weight has faded).
MAX_POINTS = 64
#: Fixed-point iterations of the reweighted fit (each halves the error of the last).
FIT_ITERATIONS = 8


@dataclass(frozen=True)
class CapacitySettings:
    """How each cell's capacity is learned (section ``capacity_learning``).

    :param prior_std: relative σ of the cell file's capacity for a cell in service
        (fraction; a fresh cell's file on a cell aged toward its end of life).
    :param gate_sigma: a rest-to-rest point whose residual exceeds this many σ of the fit's
        expectation is refused.
    :param memory_fec: a point's weight halves every this many full equivalent cycles of
        throughput after it (2 × capacity per cycle).
    :param min_soc_change: rests whose anchors lie closer than this (SOC fraction) make no
        point (their ΔSOC says nothing about the capacity, only about the anchors).
    """

    prior_std: float = 0.10
    gate_sigma: float = 4.0
    memory_fec: float = 50.0
    min_soc_change: float = 0.05


class CapacityLearner:
    """The capacity of C series cells (A·h each, module docstring).

    :param settings: learning settings.
    :param capacity_ah: each cell's prior capacity (A·h, C values: the cell file's × its
        configured factor).
    :param coulombic_efficiency: share of charge current stored (discharge counts fully).
    :param soc_var_per_s: the current sensor's SOC random walk per second (fraction²/s).
    :param soc_var_per_as: and per ampere-second of |I| (fraction²/(A·s)).
    """

    def __init__(self, settings: CapacitySettings, capacity_ah: np.ndarray,
                 coulombic_efficiency: float, soc_var_per_s: float,
                 soc_var_per_as: float) -> None:
        self.settings = settings
        self.prior_ah = np.asarray(capacity_ah, dtype=float).copy()
        self.cells = self.prior_ah.size
        self._efficiency = coulombic_efficiency
        self._var_per_s, self._var_per_as = soc_var_per_s, soc_var_per_as
        self.reset()

    def fresh(self) -> CapacityLearner:
        """A learner with these settings and priors that has learned nothing."""
        return CapacityLearner(self.settings, self.prior_ah, self._efficiency,
                               self._var_per_s, self._var_per_as)

    def reset(self) -> None:
        """Back to the prior: nothing learned."""
        c = self.cells
        self.capacity_ah = self.prior_ah.copy()
        self.capacity_var_ah2 = (self.settings.prior_std * self.prior_ah) ** 2
        self.charge_ah = 0.0  # counted since the start (A·h, pack current)
        self.throughput_ah = 0.0  # |charge| counted since the start (A·h)
        self.sensor_var = 0.0  # the counter's variance since the start (SOC fraction²)
        self.net_soc = np.zeros(c)  # net SOC moved since each cell's last anchor
        self.refused = 0  # points refused by the gate
        self._moved = True  # the current left rest since the last anchor
        # anchors: [soc, var, charge_ah, sensor_var, throughput_ah] of the last rest before
        # this one (previous) and of this rest (pending), NaN: none
        self._previous = np.full((5, c), np.nan)
        self._pending = np.full((5, c), np.nan)
        self._points: list[list[tuple[float, ...]]] = [[] for _ in range(c)]

    def stored_ah(self, current_a: float, dt_s: float) -> float:
        """Charge (A·h) one sample of ``current_a`` (A, charge > 0) over ``dt_s`` (s) stores."""
        return current_a * (self._efficiency if current_a > 0.0 else 1.0) * dt_s / 3600.0

    def soc_variance_growth(self, stored_ah: float) -> np.ndarray:
        """SOC variance (fraction², C values, >= 0) the capacity's σ adds while ``stored_ah``
        (A·h) more moves the SOC: r²·(n'² − n²) for net SOC n since the last anchor."""
        relative_var = self.capacity_var_ah2 / (self.capacity_ah * self.capacity_ah)
        after = self.net_soc + stored_ah / self.capacity_ah
        return relative_var * np.maximum(after * after - self.net_soc * self.net_soc, 0.0)

    def count(self, current_a: float, dt_s: float, rest_current_a: float) -> None:
        """Count one sample: ``current_a`` (A, charge > 0) over ``dt_s`` (s); a current
        beyond ``rest_current_a`` (A) ends the rest in progress."""
        stored = self.stored_ah(current_a, dt_s)
        self.charge_ah += stored
        self.throughput_ah += abs(stored)
        self.sensor_var += self._var_per_s * dt_s + self._var_per_as * abs(current_a) * dt_s
        self.net_soc += stored / self.capacity_ah
        if abs(current_a) > rest_current_a:
            self._moved = True

    def gap(self) -> None:
        """Time passed unobserved (a restart, a gap): the last rest's point is final, and
        no point spans the gap (its charge was not counted)."""
        self._commit()
        self._previous = np.full((5, self.cells), np.nan)
        self._pending = np.full((5, self.cells), np.nan)
        self._moved = True
        self.net_soc[:] = 0.0

    def anchor(self, soc_low: np.ndarray, soc_high: np.ndarray) -> np.ndarray:
        """A rest's voltage says each cell's SOC lies in [``soc_low``, ``soc_high``]
        (fractions, C values). The first check of a new rest starts a new anchor (the last
        rest's is then final and makes its point with the one before), later checks of
        the same rest replace it where they are narrower. Returns the cells whose
        capacity moved."""
        low, high = np.asarray(soc_low, dtype=float), np.asarray(soc_high, dtype=float)
        fresh = np.array([(low + high) / 2.0, (high - low) ** 2 / 12.0,
                          np.full(self.cells, self.charge_ah),
                          np.full(self.cells, self.sensor_var),
                          np.full(self.cells, self.throughput_ah)])
        if self._moved:  # a new rest: the last one's anchor is final
            self._commit()
            self._previous = self._pending
            self._pending = fresh
        else:
            narrower = ~(fresh[1] >= self._pending[1])  # NaN pending: take the fresh one
            self._pending = np.where(narrower, fresh, self._pending)
        self._moved = False
        self.net_soc[:] = 0.0
        return self._refit()

    def _point(self, cell: int) -> tuple[float, ...] | None:
        """The point (x, vx, y, vy, throughput_ah) of cell ``cell``'s last two anchors."""
        a, b = self._previous[:, cell], self._pending[:, cell]
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return None
        x = float(b[0] - a[0])
        if abs(x) < self.settings.min_soc_change:
            return None
        prior = float(self.prior_ah[cell])
        vy = float(b[3] - a[3]) * prior * prior  # the counter's σ in A·h²
        return x, float(a[1] + b[1]), float(b[2] - a[2]), vy, float(b[4])

    def _commit(self) -> None:
        """The pending rest's point is final: keep it unless the gate refuses it."""
        for cell in range(self.cells):
            point = self._point(cell)
            if point is None:
                continue
            if self._refused(cell, point):
                self.refused += 1
                continue
            points = self._points[cell]
            points.append(point)
            del points[:-MAX_POINTS]

    def _refused(self, cell: int, point: tuple[float, ...]) -> bool:
        """True if ``point`` lies beyond ``gate_sigma`` of what the committed fit expects."""
        q, vq = self._fit(self._points[cell], float(self.prior_ah[cell]))
        x, vx, y, vy, _ = point
        expected_var = vy + q * q * vx + x * x * vq
        return abs(y - q * x) > self.settings.gate_sigma * math.sqrt(expected_var)

    def _refit(self) -> np.ndarray:
        """Fit every cell on its committed points and its pending one; the cells that
        moved."""
        before = self.capacity_ah.copy()
        for cell in range(self.cells):
            points = list(self._points[cell])
            pending = self._point(cell)
            if pending is not None and not self._refused(cell, pending):
                points.append(pending)
            q, vq = self._fit(points, float(self.prior_ah[cell]))
            self.capacity_ah[cell], self.capacity_var_ah2[cell] = q, vq
        return self.capacity_ah != before

    def _fit(self, points: list[tuple[float, ...]], prior_ah: float) -> tuple[float, float]:
        """Weighted total least squares of y = Q·x with the prior (A·h, A·h²)."""
        prior_var = (self.settings.prior_std * prior_ah) ** 2
        if not points:
            return prior_ah, prior_var
        x, vx, y, vy, at = (np.array(v) for v in zip(*points, strict=True))
        fec = (self.throughput_ah - at) / (2.0 * prior_ah)
        age = np.exp2(-fec / self.settings.memory_fec)
        q = prior_ah
        for _ in range(FIT_ITERATIONS):
            w = age / (vy + q * q * vx)
            info = float(np.dot(w, x * x)) + 1.0 / prior_var
            q = (float(np.dot(w, x * y)) + prior_ah / prior_var) / info
            q = max(q, 0.1 * prior_ah)  # a capacity is positive: 90 % fade is a dead cell
        return q, 1.0 / info

    def state(self) -> dict[str, Any]:
        """JSON-able state for :meth:`set_state`."""
        def floats(array: np.ndarray) -> list:
            return [None if not math.isfinite(v) else v for v in array.ravel().tolist()]

        return {"capacity_ah": self.capacity_ah.tolist(),
                "capacity_var_ah2": self.capacity_var_ah2.tolist(),
                "charge_ah": self.charge_ah, "throughput_ah": self.throughput_ah,
                "sensor_var": self.sensor_var, "net_soc": self.net_soc.tolist(),
                "refused": self.refused, "moved": self._moved,
                "previous": floats(self._previous), "pending": floats(self._pending),
                "points": [[list(p) for p in points] for points in self._points]}

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`; raises ValueError (unchanged) if malformed."""
        c = self.cells
        try:
            capacity = np.array(state["capacity_ah"], dtype=float)
            variance = np.array(state["capacity_var_ah2"], dtype=float)
            net = np.array(state["net_soc"], dtype=float)
            scalars = [float(state[k]) for k in ("charge_ah", "throughput_ah", "sensor_var")]
            refused, moved = int(state["refused"]), state["moved"]
            anchors = [np.array([np.nan if v is None else v for v in state[k]],
                                dtype=float).reshape(5, c) for k in ("previous", "pending")]
            points = [[tuple(float(v) for v in p) for p in cell] for cell in state["points"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"capacity state malformed ({exc!r})") from None
        if not (capacity.shape == variance.shape == net.shape == (c,)
                and np.all(capacity > 0.0) and np.all(variance > 0.0)
                and np.all(np.isfinite(net)) and all(map(math.isfinite, scalars))
                and isinstance(moved, bool) and refused >= 0 and len(points) == c
                and all(len(p) == 5 for cell in points for p in cell)):
            raise ValueError("capacity state implausible (shapes, signs or finiteness)")
        self.capacity_ah, self.capacity_var_ah2, self.net_soc = capacity, variance, net
        self.charge_ah, self.throughput_ah, self.sensor_var = scalars
        self.refused, self._moved = refused, moved
        self._previous, self._pending = anchors
        self._points = [list(cell) for cell in points]
