"""OCV(SOC) and capacity from low-rate OCV branches (or, failing those, from rested points).

A *branch* is a sustained low-rate run (|I| between ``rest_c`` and ``low_rate_max_c`` C, at
least ``low_rate_min_s`` long) that moves at least :data:`BRANCH_MIN_SPAN` of the capacity:
a full discharge or a full charge. A rest is never a branch. The branches may come from
one file or several (one branch each), and one direction may be missing.

Both branches: the OCV is their mean at each SOC (the resistive drop and a symmetric
hysteresis cancel) and capacity the mean charge they moved, so a constant current-sensor
offset cancels too (and is estimated). One branch: the capacity is its charge, and the
OCV midline is the branch less its resistive drop and the hysteresis half-gap
(:meth:`OcvModel.midline`; the half-gap is estimated elsewhere, :mod:`.hysteresis`).
Sign: current positive = charge; the charge branch lies above the midline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bms_node.identification.segments import Detection, IdentificationError, Run, find_runs
from bms_node.recording import Recording

#: SOC resolution of the dense OCV curve used inside identification.
FINE_SOC = np.linspace(0.0, 1.0, 401)
#: A branch moves at least this share of the capacity (or of the largest run's charge).
BRANCH_MIN_SPAN = 0.5
#: The half-gap is the median over this SOC range (the branches' ends are steep).
HALF_GAP_SOC = (0.1, 0.9)


@dataclass(frozen=True)
class OcvCurve:
    """A dense OCV curve (V on ``FINE_SOC``) and how it was made."""

    ocv_v: np.ndarray
    method: str

    def __call__(self, soc: np.ndarray | float) -> np.ndarray:
        """OCV (V) at ``soc``, linear between points, clamped at the ends."""
        return np.interp(soc, FINE_SOC, self.ocv_v)


@dataclass(frozen=True)
class Branch:
    """One low-rate branch: voltage (V) on ``FINE_SOC`` (SOC from the branch's own
    normalized charge), its current (A, sign = direction), charge moved (Ah, unsigned),
    duration (s) and file."""

    voltage_v: np.ndarray
    current_a: float
    charge_ah: float
    duration_s: float
    source: str


def charge_ah(time_s: np.ndarray, current_a: np.ndarray, run: Run) -> float:
    """Charge moved during a run (Ah, signed: charge positive), trapezoidal."""
    t = time_s[run.start:run.stop]
    i = current_a[run.start:run.stop]
    return float(np.sum(0.5 * (i[1:] + i[:-1]) * np.diff(t)) / 3600.0)


def branch_runs(recordings: list[Recording], capacity_ah: float | None, d: Detection
                ) -> dict[int, tuple[Recording, Run]]:
    """The longest-charge branch per direction (-1 discharge, +1 charge) over all files.

    Without ``capacity_ah`` the scale is the largest charge any run of at least
    ``low_rate_min_s`` moves in these files (the branch itself), or the mean of the
    largest discharge and charge where both are comparable (a current offset makes one
    direction move more than the other)."""
    found = [(rec, run, abs(charge_ah(np.asarray(rec.time_s), np.asarray(rec.current_a),
                                      run)))
             for rec in recordings for run in find_runs(rec, d)
             if run.duration_s >= d.low_rate_min_s]
    if not found:
        return {}
    largest = [max((q for _, run, q in found if np.sign(run.current_a) == sign), default=0.0)
               for sign in (-1, 1)]
    scale = capacity_ah or (float(np.mean(largest)) if min(largest) >= BRANCH_MIN_SPAN
                            * max(largest) / 2 else max(largest))
    out: dict[int, tuple[Recording, Run, float]] = {}
    for rec, run, q in found:
        if (d.rest_c * scale <= abs(run.current_a) <= d.low_rate_max_c * scale
                and q >= BRANCH_MIN_SPAN * scale):
            sign = 1 if run.current_a > 0 else -1
            if sign not in out or q > out[sign][2]:
                out[sign] = (rec, run, q)
    return {sign: (rec, run) for sign, (rec, run, _) in out.items()}


def require_branches(recordings: list[Recording], found: dict) -> None:
    """Raise, naming the files, if OCV recordings were given but hold no branch."""
    if recordings and not found:
        raise IdentificationError(
            f"{', '.join(r.source for r in recordings)}: no low-rate OCV branch (a run "
            "between 0.01C and 0.1C for >= 3 h moving >= half the capacity; a rest is no "
            "branch)")


def capacity_from_branches(branches: dict[int, Branch]) -> tuple[float, float | None]:
    """(capacity Ah, current offset A or None) from the branches: with both, the mean of
    their charges and the offset (charge Ah − discharge Ah)/2 over their mean duration;
    with one, its charge and no offset (one branch cannot tell it)."""
    if len(branches) == 2:
        d_b, c_b = branches[-1], branches[1]
        hours = 0.5 * (d_b.duration_s + c_b.duration_s) / 3600.0
        return 0.5 * (d_b.charge_ah + c_b.charge_ah), (c_b.charge_ah - d_b.charge_ah) / 2 / hours
    (only,) = branches.values()
    return only.charge_ah, None


def make_branch(rec: Recording, run: Run) -> Branch:
    """The branch of ``run`` in ``rec``, binned onto :data:`FINE_SOC`."""
    time, current = np.asarray(rec.time_s), np.asarray(rec.current_a)
    t, i = time[run.start:run.stop], current[run.start:run.stop]
    q = np.concatenate(([0.0], np.cumsum(0.5 * (i[1:] + i[:-1]) * np.diff(t))))
    s = q / q[-1] if run.current_a > 0 else 1.0 - q / q[-1]
    order = np.argsort(s, kind="stable")
    voltage = _binned(s[order], np.asarray(rec.voltage_v)[run.start:run.stop][order])
    return Branch(voltage, run.current_a, abs(charge_ah(time, current, run)), run.duration_s,
                  rec.source)


def _binned(soc: np.ndarray, voltage: np.ndarray) -> np.ndarray:
    """Branch voltage on :data:`FINE_SOC`: the mean of the samples within half a grid step
    of each point (sensor noise averages out), by interpolation where a bin is empty."""
    step = FINE_SOC[1] - FINE_SOC[0]
    index = np.clip(np.rint(soc / step).astype(int), 0, len(FINE_SOC) - 1)
    count = np.bincount(index, minlength=len(FINE_SOC))
    total = np.bincount(index, weights=voltage, minlength=len(FINE_SOC))
    filled = count > 0
    means = total[filled] / count[filled]
    return np.interp(FINE_SOC, FINE_SOC[filled], means)


def monotone(values: np.ndarray) -> np.ndarray:
    """Make strictly increasing by the least upward nudge (1 µV steps)."""
    return np.maximum.accumulate(values) + 1e-6 * np.arange(len(values))


@dataclass(frozen=True)
class OcvModel:
    """The OCV midline from the branches, for given resistances and half-gap.

    ``branches``: -1 and/or +1 → :class:`Branch`; empty when the OCV comes from rested
    points (``rested``)."""

    branches: dict[int, Branch]
    rested: OcvCurve | None = None

    @property
    def one_branch(self) -> int:
        """The direction of the only branch (0: two branches or none)."""
        return next(iter(self.branches)) if len(self.branches) == 1 else 0

    def drop_v(self, sign: int, resistance_ohm: np.ndarray) -> np.ndarray:
        """Resistive drop I·R (V, on ``FINE_SOC``) of branch ``sign`` with the low-rate
        resistance R(SOC) on ``FINE_SOC``."""
        return self.branches[sign].current_a * resistance_ohm

    def raw_half_gap_v(self) -> np.ndarray:
        """Half the charge-branch minus discharge-branch voltage on ``FINE_SOC`` (V)."""
        return 0.5 * (self.branches[1].voltage_v - self.branches[-1].voltage_v)

    def half_gap_from_branches(self, resistance_ohm: dict[int, np.ndarray]) -> float:
        """Hysteresis half-gap (V, >= 0) of two branches: half their difference less the
        mean resistive drop (``resistance_ohm``: each branch's low-rate resistance on
        ``FINE_SOC``), median over :data:`HALF_GAP_SOC`."""
        drops = 0.5 * (self.drop_v(1, resistance_ohm[1]) - self.drop_v(-1, resistance_ohm[-1]))
        inner = (HALF_GAP_SOC[0] <= FINE_SOC) & (HALF_GAP_SOC[1] >= FINE_SOC)
        return max(0.0, float(np.median((self.raw_half_gap_v() - drops)[inner])))

    def midline(self, resistance_ohm: np.ndarray | float, half_gap_v: float) -> np.ndarray:
        """OCV midline (V on ``FINE_SOC``; monotone only in :meth:`curve`): both branches'
        mean; one branch less its resistive drop and ``sign·half_gap_v``; else the rested
        points' curve."""
        if self.rested is not None:
            return self.rested.ocv_v
        if len(self.branches) == 2:
            return 0.5 * (self.branches[-1].voltage_v + self.branches[1].voltage_v)
        sign = self.one_branch
        resistance = np.broadcast_to(np.asarray(resistance_ohm, float), FINE_SOC.shape)
        return (self.branches[sign].voltage_v - self.drop_v(sign, resistance)
                - sign * half_gap_v)

    def curve(self, resistance_ohm: np.ndarray | float, half_gap_v: float) -> OcvCurve:
        """:meth:`midline` made strictly increasing, with how it was made."""
        if self.rested is not None:
            return self.rested
        if len(self.branches) == 2:
            method = (f"mean of low-rate charge and discharge branches "
                      f"({self.branches[1].source}, {self.branches[-1].source})")
        else:
            sign = self.one_branch
            name = "charge" if sign > 0 else "discharge"
            method = (f"low-rate {name} branch only ({self.branches[sign].source}) less its "
                      f"I·(Rb + Rp) drop and {'+' if sign > 0 else '-'}half-gap "
                      f"{half_gap_v * 1e3:.1f} mV")
        return OcvCurve(monotone(self.midline(resistance_ohm, half_gap_v)), method)


def ocv_from_rests(points_soc: np.ndarray, points_v: np.ndarray, source: str) -> OcvCurve:
    """OCV through rested points (SOC, V): linear between them, extended at the ends
    with the slope of the outermost pair."""
    if len(points_soc) < 2:
        raise IdentificationError(f"{source}: fewer than 2 rested points for the OCV")
    order = np.argsort(points_soc)
    s, v = np.asarray(points_soc)[order], np.asarray(points_v)[order]
    ocv = np.interp(FINE_SOC, s, v)
    for mask, (i, j) in ((s[0] > FINE_SOC, (0, 1)), (s[-1] < FINE_SOC, (-2, -1))):
        slope = (v[j] - v[i]) / (s[j] - s[i])
        ocv[mask] = v[i] + slope * (FINE_SOC[mask] - s[i])
    return OcvCurve(monotone(ocv), "rested points (end of each long rest)")
