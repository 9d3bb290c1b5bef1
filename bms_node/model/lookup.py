"""Table lookups of :class:`~bms_node.model.params.CellParams`, vectorized over SOC.

All tables are linear in SOC and clamped at the axis ends; the derivatives are the exact
derivatives of those interpolants (zero outside the axis, the right-hand segment's slope on
a knot). ``rpc`` is bilinear in (SOC, current), clamped to the current axis and using only
the axis entries of the current's sign; at exactly zero current it takes the mean of the two
innermost rows (the smallest charge and the smallest discharge current).
"""

from __future__ import annotations

import numpy as np

from bms_node.model.params import CellParams

ArrayLike = np.ndarray | float


def _slope(axis: np.ndarray, values: np.ndarray, x: ArrayLike) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    segment = np.clip(np.searchsorted(axis, x, side="right") - 1, 0, len(axis) - 2)
    slope = np.diff(values) / np.diff(axis)
    return np.where((x < axis[0]) | (x > axis[-1]), 0.0, slope[segment])


def ocv(cell: CellParams, soc: ArrayLike) -> np.ndarray:
    """Open-circuit voltage Uocv(SOC) in V."""
    return np.interp(soc, cell.soc_axis, cell.ocv_v)


def docv_dsoc(cell: CellParams, soc: ArrayLike) -> np.ndarray:
    """dUocv/dSOC in V per unit SOC."""
    return _slope(cell.soc_axis, cell.ocv_v, soc)


def rb(cell: CellParams, soc: ArrayLike) -> np.ndarray:
    """Ohmic resistance Rb(SOC) in Ω."""
    return np.interp(soc, cell.soc_axis, cell.rb_ohm)


def drb_dsoc(cell: CellParams, soc: ArrayLike) -> np.ndarray:
    """dRb/dSOC in Ω per unit SOC."""
    return _slope(cell.soc_axis, cell.rb_ohm, soc)


def rpt(cell: CellParams, soc: ArrayLike) -> np.ndarray:
    """Transient polarization resistance Rp,t(SOC) in Ω."""
    return np.interp(soc, cell.soc_axis, cell.rpt_ohm)


def cp(cell: CellParams, soc: ArrayLike) -> np.ndarray:
    """Polarization capacitance Cp(SOC) in F."""
    return np.interp(soc, cell.soc_axis, cell.cp_f)


def rpc_row(cell: CellParams, current_a: float) -> np.ndarray:
    """Rp,c over ``soc_axis`` at one current (A): the current axis part of :func:`rpc`."""
    axis = cell.rpc_current_axis_a
    n_dis = int(np.count_nonzero(axis < 0))
    if current_a == 0.0:
        return 0.5 * (cell.rpc_ohm[n_dis - 1] + cell.rpc_ohm[n_dis])
    rows = slice(n_dis, None) if current_a > 0 else slice(0, n_dis)
    sub_axis, sub_rows = axis[rows], cell.rpc_ohm[rows]
    if len(sub_axis) == 1:
        return sub_rows[0].copy()
    position = float(np.interp(current_a, sub_axis, np.arange(len(sub_axis))))
    lo = min(int(position), len(sub_axis) - 2)
    frac = position - lo
    return (1.0 - frac) * sub_rows[lo] + frac * sub_rows[lo + 1]


def _current_position(cell: CellParams, current_a: np.ndarray) -> np.ndarray:
    """Fractional row index into ``rpc_ohm`` for each current (sign-respecting, clamped)."""
    axis = cell.rpc_current_axis_a
    n_dis = int(np.count_nonzero(axis < 0))
    charge = np.interp(current_a, axis[n_dis:], np.arange(n_dis, len(axis), dtype=float))
    discharge = np.interp(current_a, axis[:n_dis], np.arange(n_dis, dtype=float))
    return np.where(current_a > 0, charge, np.where(current_a < 0, discharge, n_dis - 0.5))


def rpc(cell: CellParams, soc: ArrayLike, current_a: ArrayLike) -> np.ndarray:
    """Constant-current polarization resistance Rp,c(SOC, I) in Ω (I in A, charge > 0).

    ``soc`` and ``current_a`` broadcast against each other.
    """
    if np.ndim(current_a) == 0:
        return np.interp(soc, cell.soc_axis, rpc_row(cell, float(current_a)))
    soc, current = np.broadcast_arrays(np.asarray(soc, float), np.asarray(current_a, float))
    table, axis = cell.rpc_ohm, cell.soc_axis
    position = _current_position(cell, current)
    lo = np.clip(np.floor(position).astype(int), 0, len(table) - 2)
    frac = position - lo
    s = np.clip(soc, axis[0], axis[-1])
    j = np.clip(np.searchsorted(axis, s, side="right") - 1, 0, len(axis) - 2)
    g = (s - axis[j]) / (axis[j + 1] - axis[j])
    low = (1.0 - g) * table[lo, j] + g * table[lo, j + 1]
    high = (1.0 - g) * table[lo + 1, j] + g * table[lo + 1, j + 1]
    return (1.0 - frac) * low + frac * high
