"""Batched EKF for the two-state battery model, with the 2×2 algebra written out.

The batch is one array ``state`` of shape (5, N): rows SOC, Up (V), and the covariance
entries P_SOC,SOC, P_SOC,Up, P_Up,Up (symmetric, stored once). Functions update it in place.
Time update: improved Euler (Eqs. 8–10) and Eq. 17, P⁻ = (A+F)·P·(A+F)ᵀ/4 + Q_w, where
(A+F)/2 = diag(1, 1 − a + a²/2). Measurement update: nonlinear output for the innovation,
C = [dUocv/dSOC + I·dRb/dSOC, 1], Joseph-form covariance (Eqs. 18–20).
"""

from __future__ import annotations

import numpy as np

from bms_node.model import dpr, lookup
from bms_node.model.params import CellParams

SOC, UP, P00, P01, P11 = range(5)
VAR_FLOOR = 1e-14  # smallest variance kept on the diagonal (keeps P positive definite)


class ModelTables:
    """Per-cell tables the filter steps interpolate, built once from :class:`CellParams`."""

    def __init__(self, cell: CellParams, model: str) -> None:
        self.cell = cell
        self.dpr = model == "dpr"
        self.soc_axis = np.asarray(cell.soc_axis)
        self.ocv = np.asarray(cell.ocv_v)
        self.rb = np.asarray(cell.rb_ohm)
        self.rpt = np.asarray(cell.rpt_ohm)
        self.cp = np.asarray(cell.cp_f)
        step = np.diff(self.soc_axis)
        self._ocv_slope = np.diff(self.ocv) / step
        self._rb_slope = np.diff(self.rb) / step
        self._last_segment = len(self.soc_axis) - 2

    def rp_row(self, current_a: float, wp: float) -> np.ndarray:
        """Rp (Eq. 4) over the SOC axis at this current and wp (Rp,t for Thevenin)."""
        if not self.dpr or wp == 0.0:
            return self.rpt
        return wp * lookup.rpc_row(self.cell, current_a) + (1.0 - wp) * self.rpt

    def output(self, soc: np.ndarray, current_a: float) -> tuple[np.ndarray, np.ndarray]:
        """(Uocv + I·Rb, dUocv/dSOC + I·dRb/dSOC) at each SOC, for one current (A)."""
        value = np.interp(soc, self.soc_axis, self.ocv + current_a * self.rb)
        segment = np.searchsorted(self.soc_axis, soc, side="right") - 1
        np.clip(segment, 0, self._last_segment, out=segment)
        slope = (self._ocv_slope + current_a * self._rb_slope)[segment]
        return value, slope


def time_update(state: np.ndarray, tables: ModelTables, current_a: float,
                next_current_a: float, dt_s: float, wp: float, q_soc: float,
                q_up_v2: float) -> np.ndarray:
    """Advance SOC, Up and P from k to k+1 in place; return Rp (Ω) used per row.

    ``current_a`` is I_k, ``next_current_a`` I_{k+1}; Rp(SOC_k, I_k, wp_k) and Cp(SOC_k);
    ``q_soc`` and ``q_up_v2`` are the process-noise variances of this step.
    """
    soc = state[SOC]
    rp = np.interp(soc, tables.soc_axis, tables.rp_row(current_a, wp))
    cp = np.interp(soc, tables.soc_axis, tables.cp)
    state[SOC], state[UP] = dpr.heun_step(tables.cell, soc, state[UP], current_a,
                                          next_current_a, dt_s, rp, cp)
    a = dt_s / (cp * rp)
    phi = 1.0 - a + 0.5 * a * a
    state[P00] += q_soc
    state[P01] *= phi
    state[P11] *= phi * phi
    state[P11] += q_up_v2
    return rp


def measurement_update(state: np.ndarray, tables: ModelTables, current_a: float,
                       voltage_v: float, r_v2: float,
                       gate_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Correct SOC, Up and P in place with one voltage measurement (V).

    Returns (predicted voltage ŷ⁻ per row, innovation variance S per row, measurement
    variance actually used per row). With ``gate_sigma`` > 0 the measurement variance is
    raised so that |y − ŷ| ≤ gate_sigma·√S (a robust update, not a rejection).
    """
    soc, up = state[SOC], state[UP]
    p00, p01, p11 = state[P00], state[P01], state[P11]
    value, c0 = tables.output(soc, current_a)
    predicted = value + up
    innovation = voltage_v - predicted
    pc0 = p00 * c0 + p01
    pc1 = p01 * c0 + p11
    s = c0 * pc0 + pc1 + r_v2
    r = np.full_like(s, r_v2)
    if gate_sigma > 0.0:
        s_gated = np.maximum(s, innovation * innovation / (gate_sigma * gate_sigma))
        r += s_gated - s
        s = s_gated
    k0 = pc0 / s
    k1 = pc1 / s
    soc += k0 * innovation
    up += k1 * innovation
    np.clip(soc, 0.0, 1.0, out=soc)
    # Joseph form: P⁺ = (I − K·C)·P·(I − K·C)ᵀ + K·R·Kᵀ
    m00 = 1.0 - k0 * c0
    m10 = -k1 * c0
    m11 = 1.0 - k1
    r00 = m00 * p00 - k0 * p01
    r01 = m00 * p01 - k0 * p11
    r10 = m10 * p00 + m11 * p01
    r11 = m10 * p01 + m11 * p11
    n00 = r00 * m00 - r01 * k0 + r * k0 * k0
    n01 = r00 * m10 + r01 * m11 + r * k0 * k1
    n11 = r10 * m10 + r11 * m11 + r * k1 * k1
    np.maximum(n00, VAR_FLOOR, out=p00)
    np.maximum(n11, VAR_FLOOR, out=p11)
    bound = 0.999999 * np.sqrt(p00 * p11)
    np.clip(n01, -bound, bound, out=p01)
    return predicted, s, r
