"""OCV(SOC) and capacity from a low-rate run (or, failing that, from rested points).

Low-rate run: a full discharge and a full charge at a small constant current. The OCV is
the mean of the two voltage branches at each SOC (the resistive drop and a symmetric
hysteresis cancel). Capacity is the mean charge moved by the two branches, so a constant
current-sensor offset cancels too (and is estimated).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bms_node.identification.segments import IdentificationError, Run

#: SOC resolution of the dense OCV curve used inside identification.
FINE_SOC = np.linspace(0.0, 1.0, 401)


@dataclass(frozen=True)
class OcvCurve:
    """A dense OCV curve (V on ``FINE_SOC``) and how it was made."""

    ocv_v: np.ndarray
    method: str

    def __call__(self, soc: np.ndarray | float) -> np.ndarray:
        """OCV (V) at ``soc``, linear between points, clamped at the ends."""
        return np.interp(soc, FINE_SOC, self.ocv_v)


def charge_ah(time_s: np.ndarray, current_a: np.ndarray, run: Run) -> float:
    """Charge moved during a run (Ah, signed: charge positive), trapezoidal."""
    t = time_s[run.start:run.stop]
    i = current_a[run.start:run.stop]
    return float(np.sum(0.5 * (i[1:] + i[:-1]) * np.diff(t)) / 3600.0)


def capacity_from_low_rate(time_s: np.ndarray, current_a: np.ndarray, runs: list[Run],
                           source: str) -> tuple[float, float]:
    """(capacity in Ah, current offset in A) from a full low-rate discharge and charge.

    With only one branch the offset is unknown (returned as 0).
    """
    dis = [abs(charge_ah(time_s, current_a, r)) for r in runs if r.current_a < 0]
    chg = [charge_ah(time_s, current_a, r) for r in runs if r.current_a > 0]
    if not dis and not chg:
        raise IdentificationError(f"{source}: no low-rate run to take the capacity from")
    if dis and chg:
        d_run = max((r for r in runs if r.current_a < 0), key=lambda r: r.duration_s)
        c_run = max((r for r in runs if r.current_a > 0), key=lambda r: r.duration_s)
        d_ah, c_ah = max(dis), max(chg)
        hours = 0.5 * (d_run.duration_s + c_run.duration_s) / 3600.0
        return 0.5 * (d_ah + c_ah), (c_ah - d_ah) / 2.0 / hours
    return max(dis or chg), 0.0


def _branch(time_s: np.ndarray, current_a: np.ndarray, voltage: np.ndarray, run: Run
            ) -> tuple[np.ndarray, np.ndarray]:
    """(SOC, V) of one full branch, SOC from the branch's own normalized charge."""
    t, i = time_s[run.start:run.stop], current_a[run.start:run.stop]
    q = np.concatenate(([0.0], np.cumsum(0.5 * (i[1:] + i[:-1]) * np.diff(t))))
    s = q / q[-1] if run.current_a > 0 else 1.0 - q / q[-1]
    order = np.argsort(s, kind="stable")
    return s[order], voltage[run.start:run.stop][order]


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


def _monotone(values: np.ndarray) -> tuple[np.ndarray, bool]:
    """Make strictly increasing by the least upward nudge (1 µV steps); say if changed."""
    out = np.maximum.accumulate(values)
    out = out + 1e-6 * np.arange(len(out))
    return out, bool(np.any(np.diff(values) <= 0))


def ocv_from_low_rate(time_s: np.ndarray, current_a: np.ndarray, voltage: np.ndarray,
                      runs: list[Run], source: str) -> OcvCurve:
    """Mean of the low-rate discharge and charge branches on :data:`FINE_SOC`.

    Each branch is a full discharge (SOC 1 → 0) or charge (0 → 1): its SOC is its own
    normalized charge, so neither a current offset nor ampere-hour drift shifts it.
    """
    dis = [r for r in runs if r.current_a < 0]
    chg = [r for r in runs if r.current_a > 0]
    if not dis or not chg:
        raise IdentificationError(
            f"{source}: the low-rate OCV run needs both a discharge and a charge branch "
            f"(found {len(dis)} discharge, {len(chg)} charge runs)")
    branches = []
    for group in (dis, chg):
        s, v = _branch(time_s, current_a, voltage, max(group, key=lambda r: r.duration_s))
        branches.append(_binned(s, v))
    ocv, _ = _monotone(0.5 * (branches[0] + branches[1]))
    return OcvCurve(ocv, "mean of low-rate charge and discharge branches")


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
    ocv, _ = _monotone(ocv)
    return OcvCurve(ocv, "rested points (end of each long rest)")
