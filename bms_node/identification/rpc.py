"""Rp,c(SOC, I) from constant-current runs by Eq. 3: ``Rp,c = (Ut − Uocv)/I − Rb``.

Eq. 3 holds once the polarization has settled, so each run's first ``settle_s`` are left
out. Where Rp,c changes with SOC along the run, Up lags it by the RC time constant; the
lag is removed with the model's own RC equation, ``Rp = Up/(I − Cp·dUp/dt)`` with
``Up = Ut − Uocv − Rb·I`` (``dUp/dt`` a 60 s least-squares slope), which is Eq. 3 exactly
when Up is steady. Each SOC point takes a straight-line fit of the run's values within
``soc_halfwidth`` of it, evaluated at the point (unbiased where the run ends inside the
bin); a point whose fit is not positive and finite (e.g. where the voltage collapses at
an end of the SOC range) counts as not reached. Points the settled part of a run never
reaches take the value of the nearest point it does reach, scaled by the SOC shape of
Rp,t, ``Rp,t(SOC)/Rp,t(nearest)`` limited to [1/2, 2] (reported as not covered; pulse
Rp,t at the SOC ends can change forty-fold, more than says anything about a run that
never got there): a run that covers only part of the SOC range holds its nearest measured
value, it is never clamped to zero. One table row per distinct run current.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np

from bms_node.identification.segments import IdentificationError, Run

#: Bounds of the Rp,t shape ratio carried to points a run does not reach.
SHAPE_RATIO = (0.5, 2.0)


@dataclass(frozen=True)
class RpcRow:
    """Rp,c over the SOC axis (Ω) at one current (A); ``covered`` marks measured points."""

    current_a: float
    rpc_ohm: np.ndarray
    covered: np.ndarray


def eq3_values(time_s: np.ndarray, soc: np.ndarray, voltage: np.ndarray,
               current: np.ndarray, run: Run, ocv: Callable, rb: Callable, cp: Callable,
               settle_samples: int, slope_s: float = 60.0
               ) -> tuple[np.ndarray, np.ndarray]:
    """(SOC, Rp,c) at every settled sample of one run (see module docstring); ``dUp/dt``
    is the least-squares slope over ``slope_s`` (at least 3 samples) centred on each
    sample."""
    sl = slice(run.start, run.stop)
    t, s, v, i = time_s[sl], soc[sl], voltage[sl], current[sl]
    up = v - ocv(s) - rb(s) * i
    dt = float(np.median(np.diff(t)))
    half = max(1, round(0.5 * slope_s / dt))
    if len(up) <= 2 * half + 2:
        return s[:0], up[:0]
    offsets = (np.arange(2 * half + 1) - half) * dt
    kernel = offsets / np.sum(offsets**2)
    dup = np.convolve(up, kernel[::-1], mode="valid")  # the slope at each centre sample
    centre = slice(half, len(up) - half)
    rp = up[centre] / (i[centre] - cp(s[centre]) * dup)
    keep = slice(max(settle_samples - half, 0), None)
    return s[centre][keep], rp[keep]


def table_row(run_soc: np.ndarray, run_rpc: np.ndarray, soc_axis: np.ndarray,
              current_a: float, soc_halfwidth: float, source: str,
              shape: np.ndarray | None = None) -> RpcRow:
    """Bin one run's Eq. 3 values onto ``soc_axis``; ``shape`` (e.g. Rp,t on the axis)
    scales the values carried to uncovered points."""
    values = np.full(len(soc_axis), np.nan)
    for j, point in enumerate(soc_axis):
        near = np.abs(run_soc - point) <= soc_halfwidth
        if np.count_nonzero(near) >= 10:
            _, intercept = np.polyfit(run_soc[near] - point, run_rpc[near], 1)
            values[j] = intercept
    covered = np.isfinite(values) & (values > 0)
    if not covered.any():
        raise IdentificationError(
            f"{source}: the constant-current run at {current_a:.2f} A has no settled samples "
            "with a positive Rp,c near any SOC point (run too short for --settle-s?)")
    idx = np.flatnonzero(covered)
    nearest = idx[np.argmin(np.abs(soc_axis[:, None] - soc_axis[idx][None, :]), axis=1)]
    filled = values[nearest]
    if shape is not None:
        filled = filled * np.clip(shape / shape[nearest], *SHAPE_RATIO)
    return RpcRow(current_a, filled, covered)


def merge_rows(rows: list[RpcRow], capacity_ah: float, tolerance_c: float = 0.05
               ) -> list[RpcRow]:
    """Average rows whose currents agree within ``tolerance_c``; sort by current."""
    rows = sorted(rows, key=lambda r: r.current_a)
    merged: list[list[RpcRow]] = []
    for row in rows:
        if merged and abs(row.current_a - merged[-1][0].current_a) <= tolerance_c * capacity_ah:
            merged[-1].append(row)
        else:
            merged.append([row])
    out = []
    for group in merged:
        covered = np.array([r.covered for r in group])
        values = np.array([r.rpc_ohm for r in group])
        weights = np.where(covered.any(axis=0), covered, 1.0)
        out.append(RpcRow(float(np.mean([r.current_a for r in group])),
                          np.sum(values * weights, axis=0) / np.sum(weights, axis=0),
                          cast(np.ndarray, covered.any(axis=0))))  # 2-D: an array
    return out
