"""Batched EKF for the battery model, with the small matrix algebra written out.

State per row of the batch: SOC (fraction), Up (V) and a voltage bias b (V). b is a
first-order Gauss–Markov process (time constant τ_b, stationary σ_b) that stands for slowly
varying model error the one-RC model cannot express (slow diffusion, hysteresis, table
error); it is added to the output. With σ_b = 0 it stays exactly 0 and the filter is the
paper's two-state EKF.

The batch is one array ``state`` of shape (9, N): rows SOC, Up, b and the covariance
entries P00, P01, P02, P11, P12, P22 (symmetric, stored once). Functions update it in place.

Time update: improved Euler (Eqs. 8–10) for SOC and Up and Eq. 17 for P, extended by the
bias: P⁻ = Φ·P·Φᵀ + Q_w with Φ = diag((A+F)/2, β) = diag(1, 1 − a + a²/2, e^(−Δt/τ_b)).
Measurement update: nonlinear output ŷ = Uocv(SOC) + I·Rb(SOC) + Up + b for the
innovation, C = [dUocv/dSOC + I·dRb/dSOC, 1, 1] (Eq. 15), gain of Eq. 18, and the Joseph
form P⁺ = (I − K·C)·P·(I − K·C)ᵀ + K·R·Kᵀ. For a scalar measurement K·C has rank one, so
with h = P·Cᵀ and S = C·P·Cᵀ + R the Joseph form is P − K·hᵀ − h·Kᵀ + S·K·Kᵀ exactly (for
any gain), which is what is computed entry by entry.
"""

from __future__ import annotations

import bisect

import numpy as np

from bms_node.model.params import CellParams

SOC, UP, BIAS, P00, P01, P02, P11, P12, P22 = range(9)
ROWS = 9
VAR_FLOOR = 1e-14  # smallest SOC and Up variance kept (keeps P positive definite)
CORR_MAX = 0.999999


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
        self._full_axis = self.soc_axis[0] <= 0.0 and self.soc_axis[-1] >= 1.0
        axis = [float(v) for v in cell.rpc_current_axis_a]
        n_dis = sum(1 for v in axis if v < 0)
        self._rpc_rows = np.asarray(cell.rpc_ohm)
        self._rpc_sides = (axis[:n_dis], 0), (axis[n_dis:], n_dis)  # (sub-axis, first row)
        self._rpc_zero = 0.5 * (self._rpc_rows[n_dis - 1] + self._rpc_rows[n_dis])

    def rp_row(self, current_a: float, wp: float) -> np.ndarray:
        """Rp (Eq. 4) over the SOC axis at this current and wp (Rp,t for Thevenin); the
        Rp,c row is :func:`bms_node.model.lookup.rpc_row`, in scalar arithmetic."""
        if not self.dpr or wp == 0.0:
            return self.rpt
        if current_a == 0.0:
            row = self._rpc_zero
        else:
            sub, first = self._rpc_sides[1] if current_a > 0 else self._rpc_sides[0]
            if current_a <= sub[0] or len(sub) == 1:
                row = self._rpc_rows[first]
            elif current_a >= sub[-1]:
                row = self._rpc_rows[first + len(sub) - 1]
            else:
                j = bisect.bisect_right(sub, current_a) - 1
                frac = (current_a - sub[j]) / (sub[j + 1] - sub[j])
                row = (1.0 - frac) * self._rpc_rows[first + j] \
                    + frac * self._rpc_rows[first + j + 1]
        return wp * row + (1.0 - wp) * self.rpt

    def output(self, soc: np.ndarray, current_a: float) -> tuple[np.ndarray, np.ndarray]:
        """(Uocv + I·Rb, dUocv/dSOC + I·dRb/dSOC) at each SOC in [0, 1], for one current."""
        value = np.interp(soc, self.soc_axis, self.ocv + current_a * self.rb)
        segment = np.searchsorted(self.soc_axis, soc, side="right")
        segment -= 1
        np.minimum(segment, self._last_segment, out=segment)
        slope = (self._ocv_slope + current_a * self._rb_slope)[segment]
        if not self._full_axis:  # SOC beyond the table: the clamped table has no slope
            slope[(soc < self.soc_axis[0]) | (soc > self.soc_axis[-1])] = 0.0
        return value, slope


def time_update(state: np.ndarray, tables: ModelTables, current_a: float,
                next_current_a: float, dt_s: float, wp: float, q_soc: float,
                q_up_v2: float, bias_decay: float, q_bias_v2: float,
                bias_var_max_v2: float = np.inf) -> np.ndarray:
    """Advance the batch from k to k+1 in place; return Rp (Ω) used per row.

    ``current_a`` is I_k, ``next_current_a`` I_{k+1}; Rp(SOC_k, I_k, wp_k) and Cp(SOC_k);
    ``q_*`` are this step's process-noise variances, ``bias_decay`` = e^(−Δt/τ_b); the
    bias variance is capped at ``bias_var_max_v2`` (correlations clipped to match).
    """
    soc = state[SOC]
    rp = np.interp(soc, tables.soc_axis, tables.rp_row(current_a, wp))
    cp = np.interp(soc, tables.soc_axis, tables.cp)
    a = dt_s / (cp * rp)
    phi = 1.0 - a + 0.5 * a * a  # Heun's Up transition, = ((A + F)/2)[1, 1]
    # improved Euler, Eqs. 8–10 averaged out: SOC by the trapezoid, Up_{k+1} =
    # phi·Up_k + (Δt/Cp)·((I_k + I_{k+1})/2 − a·I_k/2)  (same as dpr.heun_step)
    soc += tables.cell.coulombic_efficiency * dt_s * 0.5 * (current_a + next_current_a) \
        / tables.cell.capacity_c
    up = state[UP]
    up *= phi
    up += (dt_s * 0.5) * ((current_a + next_current_a) - a * current_a) / cp
    beta = bias_decay
    state[BIAS] *= beta
    state[P00] += q_soc
    state[P01] *= phi
    state[P02] *= beta
    state[P11] *= phi * phi
    state[P11] += q_up_v2
    state[P12] *= phi * beta
    state[P22] *= beta * beta
    state[P22] += q_bias_v2
    if state[P22].max() > bias_var_max_v2:
        np.minimum(state[P22], bias_var_max_v2, out=state[P22])
        _guard(state[P00:])
    return rp


def measurement_update(state: np.ndarray, tables: ModelTables, current_a: float,
                       voltage_v: float, r_v2: float, gate_sigma: float = 0.0,
                       split_soc_step: float = np.inf, passes: int = 8,
                       bias_var_min_v2: float = 0.0
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Correct the batch in place with one voltage measurement (V).

    Returns (predicted voltage ŷ⁻ per row, innovation variance S per row, measurement
    variance used per row). With ``gate_sigma`` > 0 the measurement variance is raised so
    that |y − ŷ| ≤ gate_sigma·√S (a robust update, not a rejection). If the update would
    move any row's SOC by more than ``split_soc_step``, it is redone as ``passes`` updates
    with ``passes``·R, relinearizing the output between them (progressive correction:
    identical for a linear output, but a far-off SOC no longer jumps along one tangent of
    the curved OCV). Afterwards the bias variance is raised to at least
    ``bias_var_min_v2`` (raising a variance keeps P positive definite).
    """
    first = _correct(state, tables, current_a, voltage_v, r_v2, gate_sigma, split_soc_step)
    if first is None:  # one tangent step would move SOC too far: progressive passes
        first = _correct(state, tables, current_a, voltage_v, r_v2 * passes, gate_sigma)
        for _ in range(passes - 1):
            _correct(state, tables, current_a, voltage_v, r_v2 * passes, gate_sigma)
        predicted, s_pass, r_pass = first
        r_used = r_pass / passes
        first = (predicted, s_pass - r_pass + r_used, r_used)
    if bias_var_min_v2 > 0.0:
        np.maximum(state[P22], bias_var_min_v2, out=state[P22])
    return first


def _correct(state: np.ndarray, tables: ModelTables, current_a: float, voltage_v: float,
             r_v2: float, gate_sigma: float, max_soc_step: float = np.inf
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """One EKF correction (see :func:`measurement_update`); returns None, leaving the
    state untouched, if it would move some SOC by more than ``max_soc_step``."""
    soc = state[SOC]
    p00, p01, p02, p11, p12, p22 = state[P00:]
    value, c0 = tables.output(soc, current_a)
    predicted = value + state[UP] + state[BIAS]
    innovation = voltage_v - predicted
    h = np.empty((3, len(soc)))  # h = P·Cᵀ
    np.multiply(p00, c0, out=h[0])
    h[0] += p01
    h[0] += p02
    np.multiply(p01, c0, out=h[1])
    h[1] += p11
    h[1] += p12
    np.multiply(p02, c0, out=h[2])
    h[2] += p12
    h[2] += p22
    cpc = c0 * h[0]
    cpc += h[1]
    cpc += h[2]
    s = cpc + r_v2
    if gate_sigma > 0.0:
        s = np.maximum(s, innovation * innovation / (gate_sigma * gate_sigma))
    r_used = s - cpc
    k = h / s
    step = k * innovation
    if np.abs(step[0]).max() > max_soc_step:
        return None
    state[:3] += step
    np.maximum(soc, 0.0, out=soc)
    np.minimum(soc, 1.0, out=soc)
    # Joseph form, rank-one expansion: P − k·hᵀ − h·kᵀ + S·k·kᵀ, all six entries at once
    ki, kj, hi, hj = k[_I], k[_J], h[_I], h[_J]
    cov = state[P00:]
    cov -= ki * hj
    cov -= hi * kj
    ki *= kj
    ki *= s
    cov += ki
    _guard(cov)
    return predicted, s, r_used


_I = np.array([0, 0, 0, 1, 1, 2])  # row and column of P00, P01, P02, P11, P12, P22
_J = np.array([0, 1, 2, 1, 2, 2])
_PAIRS_A = np.array([0, 0, 3])  # diagonal entries paired with the off-diagonals P01, P02, P12
_PAIRS_B = np.array([3, 5, 5])
_OFF = np.array([1, 2, 4])
CORR_MAX2 = CORR_MAX * CORR_MAX


def _guard(cov: np.ndarray) -> None:
    """Keep each covariance (rows P00..P22 of ``cov``) positive definite in place: SOC and
    Up variances at least VAR_FLOOR, bias variance >= 0, |correlations| < 1."""
    np.maximum(cov[0], VAR_FLOOR, out=cov[0])
    np.maximum(cov[3], VAR_FLOOR, out=cov[3])
    np.maximum(cov[5], 0.0, out=cov[5])
    limit = cov[_PAIRS_A] * cov[_PAIRS_B]
    limit *= CORR_MAX2
    off = cov[_OFF]
    if (off * off > limit).any():  # rare: clip the correlations into (−1, 1)
        bound = np.sqrt(limit)
        off = np.minimum(off, bound)
        np.negative(bound, out=bound)
        np.maximum(off, bound, out=off)
        cov[_OFF] = off
