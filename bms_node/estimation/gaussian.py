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
Where the tangent cannot be trusted over the prior (a wide SOC σ, a far-off start),
:func:`quadrature_update` replaces it with the exact posterior moments over SOC (or, for
configurations without it, :func:`measurement_update` splits the update into relinearized
passes).

Speed: a step is a few dozen numpy calls on arrays of N, so the cost is numpy's per-call
overhead. Rows that get the same factor are updated by one call on a strided view (rows
1::3 are Up, P01, P12; rows 2::3 are b, P02, P22), products of entries are gathered with
one ``take``, and the tables are stored per segment as (intercept, slope) lines so that one
segment search and one ``take`` interpolate several tables at once.
"""

from __future__ import annotations

import bisect
import copy
from typing import cast

import numpy as np

from bms_node.model.params import CellParams

SOC, UP, BIAS, P00, P01, P02, P11, P12, P22 = range(9)
ROWS = 9
VAR_FLOOR = 1e-14  # smallest SOC and Up variance kept (keeps P positive definite)
CORR_MAX = 0.999999
Factor = float | np.ndarray  # one number for every row, or one per row


def _lines(axis: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(2, n + 1) intercepts and slopes of the linear interpolant of ``values`` on ``axis``,
    clamped at the ends: on segment j = searchsorted(axis, x, "right"), value(x) =
    line[0, j] + line[1, j]·x; segments 0 and n (beyond the axis) are flat."""
    slope = np.diff(values) / np.diff(axis)
    return np.stack((np.concatenate(([values[0]], values[:-1] - slope * axis[:-1],
                                     [values[-1]])),
                     np.concatenate(([0.0], slope, [0.0]))))


class ModelTables:
    """Per-cell tables the filter steps interpolate, built once from :class:`CellParams`.

    All lookups are linear in SOC, clamped to the SOC axis (as ``np.interp``); slopes are
    those of the segment the SOC lies in (the right-hand one on a knot, the end segment's
    just beyond an axis spanning [0, 1], which a SOC leaves only between time update and
    correction).
    """

    def __init__(self, cell: CellParams, model: str) -> None:
        self.cell = cell
        self.dpr = model == "dpr"
        self.soc_axis = axis = np.asarray(cell.soc_axis, dtype=float)
        self.ocv = np.asarray(cell.ocv_v)
        self.rb = np.asarray(cell.rb_ohm)
        self.rpt = np.asarray(cell.rpt_ohm)
        self.cp = np.asarray(cell.cp_f)
        # Rb multiplier, set by the estimator's online ohmic tracker: a float for one cell
        # (scalar resistance_factor), else one per row
        self.rb_scale: float | np.ndarray = 1.0
        # None: Rb, Rp, Cp at each row's SOC; a number: at that one SOC for every row (the
        # filter's estimate, as in a single EKF), so rows differ only in OCV(SOC); an array:
        # one SOC per row (a pack: each cell's estimate for that cell's rows)
        self.impedance_soc: float | np.ndarray | None = None
        # per row (a pack's cells; 1.0 for one cell): capacity × capacity_factor; Rb and Rp
        # × resistance_factor, Cp ÷ it (the time constant is kept)
        self.capacity_factor: float | np.ndarray = 1.0
        self.resistance_factor: float | np.ndarray = 1.0
        # at each cell's temperature, set every step by the estimator from the cell file's
        # temperature axis: (× Rb, × each Rp row of Eq. 4 [Rp,c rows..., Rp,t], × Cp);
        # floats and a vector for one cell, else one per row (the Rp rows (rows, N));
        # None: the tables' own (reference) temperature
        self.thermal: tuple[Factor, np.ndarray, Factor] | None = None
        self._soc_max = float(axis[-1])
        self._full_axis = float(axis[0]) <= 0.0 and self._soc_max >= 1.0
        # output tables, rows: intercept, slope of the (clamped) value, slope for C
        self._ocv_lines, self._rb_lines = (self._output_lines(v) for v in (self.ocv, self.rb))
        currents = [float(v) for v in cell.rpc_current_axis_a]
        n_dis = sum(1 for v in currents if v < 0)
        self._rpc_sides = (currents[:n_dis], 0), (currents[n_dis:], n_dis)  # (sub-axis, row)
        self._rpc_zero_rows = n_dis - 1, n_dis
        # rows the Rp of Eq. 4 blends: every Rp,c row (one per current), then Rp,t
        self._rp_rows = np.vstack((np.asarray(cell.rpc_ohm), self.rpt))
        self._rp_row_lines = np.stack([_lines(axis, row).ravel() for row in self._rp_rows])
        self._rp_weights_buf = np.zeros(len(self._rp_rows))
        # time-update table per segment: rows Rp intercept, Rp slope, Cp intercept, Cp slope
        self._dynamics = np.empty((4, len(axis) + 1))
        self._dynamics[2:] = _lines(axis, self.cp)
        self._dynamics_rp_flat = self._dynamics[:2].reshape(-1)  # a view: np.dot writes Rp here
        assert np.shares_memory(self._dynamics_rp_flat, self._dynamics)
        self._dynamics_rpt = self._dynamics.copy()  # Rp = Rp,t (Thevenin, or wp = 0)
        self._dynamics_rpt[:2] = _lines(axis, self.rpt)
        # scalar lookups at one SOC (impedance_soc, or a batch of one row): Python floats,
        # the same arithmetic as the batched path and as np.interp, without numpy calls
        self._axis_list = axis.tolist()
        self._rb_list = self.rb.tolist()
        self._rb_slopes = (np.diff(self.rb) / np.diff(axis)).tolist()
        # the (factor, term) columns of :func:`time_update` for one impedance: SOC and P00
        # factors stay 1, the off-diagonal terms 0
        self.scalar_step = np.ones((ROWS, 1)), np.zeros((ROWS, 1))

    def for_rows(self, rows: slice) -> ModelTables:
        """These tables for the batch rows ``rows`` (per-row settings sliced, tables shared)."""
        part = copy.copy(self)
        for name in ("impedance_soc", "capacity_factor", "resistance_factor", "rb_scale"):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                setattr(part, name, value[rows])
        if self.thermal is not None:
            rb, rp, cp = self.thermal
            part.thermal = (rb[rows] if isinstance(rb, np.ndarray) else rb,
                            rp[:, rows] if rp.ndim == 2 else rp,
                            cp[rows] if isinstance(cp, np.ndarray) else cp)
        return part

    def _output_lines(self, values: np.ndarray) -> np.ndarray:
        """:func:`_lines` of ``values`` plus a third row, the slope the C row uses."""
        lines = _lines(self.soc_axis, values)
        slope = lines[1].copy()
        if self._full_axis:  # beyond [0, 1] (before the correction clips): the end tangent
            slope[0], slope[-1] = slope[1], slope[-2]
        return np.vstack((lines, slope))

    def _rp_weights(self, current_a: float, wp: float) -> np.ndarray:
        """Weights of the rows [Rp,c rows..., Rp,t] whose sum is Rp at this current (A) and
        wp (Eq. 4): Rp,c interpolated linearly in current, clamped to the axis entries of
        the current's sign, the mean of the two innermost rows at exactly zero current
        (as :func:`bms_node.model.lookup.rpc_row`). Returns a shared buffer."""
        weights = self._rp_weights_buf
        weights[:] = 0.0
        if current_a == 0.0:
            weights[list(self._rpc_zero_rows)] = 0.5 * wp
        else:
            sub, first = self._rpc_sides[1] if current_a > 0 else self._rpc_sides[0]
            if current_a <= sub[0] or len(sub) == 1:
                weights[first] = wp
            elif current_a >= sub[-1]:
                weights[first + len(sub) - 1] = wp
            else:
                j = bisect.bisect_right(sub, current_a) - 1
                frac = (current_a - sub[j]) / (sub[j + 1] - sub[j])
                weights[first + j] = (1.0 - frac) * wp
                weights[first + j + 1] = frac * wp
        weights[-1] = 1.0 - wp
        return weights

    def rp_row(self, current_a: float, wp: float) -> np.ndarray:
        """Rp (Eq. 4, Ω) over the SOC axis at this current (A) and wp (Rp,t for Thevenin)."""
        if not self.dpr or wp == 0.0:
            return self.rpt
        return self._rp_weights(current_a, wp) @ self._rp_rows

    def _dynamics_table(self, current_a: float, wp: float) -> np.ndarray:
        """(4, n + 1) Rp and Cp lines (intercept, slope) per segment at this current and wp
        (and one cell's temperature)."""
        if self.thermal is not None:  # each Rp row times its factor at the temperature
            weights = self._rp_weights(current_a, wp if self.dpr else 0.0)
            weights *= self.thermal[1]
            np.dot(weights, self._rp_row_lines, out=self._dynamics_rp_flat)
            return self._dynamics
        if not (self.dpr and wp != 0.0):
            return self._dynamics_rpt
        np.dot(self._rp_weights(current_a, wp), self._rp_row_lines, out=self._dynamics_rp_flat)
        return self._dynamics

    def dynamics(self, soc: np.ndarray, current_a: float, wp: float) -> np.ndarray:
        """(2, N) array: Rp (Ω, Eq. 4 at this current in A and wp) and Cp (F) at each SOC."""
        if self.thermal is not None and np.ndim(self.thermal[1]) == 2:  # a pack's cells
            segment = self.soc_axis.searchsorted(soc, "right")
            k = len(self._rp_rows)
            rows = self._rp_row_lines.reshape(k, 2, -1).take(segment, axis=2)  # (K, 2, N)
            weights = self._rp_weights(current_a, wp if self.dpr else 0.0)[:, None] * cast(
                np.ndarray, self.thermal[1])
            values = rows[:, 1] * soc
            values += rows[:, 0]
            cp = self._dynamics[2:].take(segment, axis=1)
            return np.stack((np.einsum("kn,kn->n", weights, values), cp[1] * soc + cp[0]))
        lines = self._dynamics_table(current_a, wp).take(
            self.soc_axis.searchsorted(soc, "right"), axis=1)
        values = lines[1::2] * soc
        values += lines[0::2]
        return values

    def dynamics_at(self, soc: float, current_a: float, wp: float) -> tuple[float, float]:
        """Rp (Ω) and Cp (F) at one SOC: :meth:`dynamics` for a row at ``soc``."""
        rp0, rp1, cp0, cp1 = self._dynamics_table(current_a, wp)[
            :, bisect.bisect_right(self._axis_list, soc)].tolist()
        return rp1 * soc + rp0, cp1 * soc + cp0

    def rb_at(self, soc: float) -> float:
        """Rb (Ω, the cell file's, unscaled) at one SOC, as ``np.interp`` computes it."""
        axis, rb = self._axis_list, self._rb_list
        if soc <= axis[0]:
            return rb[0]
        if soc >= axis[-1]:
            return rb[-1]
        j = bisect.bisect_right(axis, soc) - 1
        return self._rb_slopes[j] * (soc - axis[j]) + rb[j]

    def output(self, soc: np.ndarray, current_a: float) -> tuple[np.ndarray, np.ndarray]:
        """(Uocv + I·Rb in V, dUocv/dSOC + I·dRb/dSOC in V per unit SOC) at each SOC, for
        one current in A; Rb is the cell file's times :attr:`rb_scale`. Beyond an axis
        that does not span [0, 1] the slope is 0. With :attr:`impedance_soc` set, Rb is
        taken there for every row (and contributes no slope)."""
        at = self.impedance_soc
        rb_scale: Factor = (self.rb_scale if self.thermal is None
                            else self.rb_scale * self.thermal[0])
        rb_v: float | np.ndarray | None = None
        if isinstance(at, float):
            rb_v = current_a * rb_scale * self.rb_at(at)
        elif at is not None:  # one SOC per row; a (rows, points) grid takes its row's Rb
            rb = np.interp(at, self.soc_axis, self.rb) * self.resistance_factor * rb_scale
            rb_v = current_a * (rb[:, None] if np.ndim(soc) == 2 else rb)
        segment = self.soc_axis.searchsorted(soc, "right")
        if rb_v is not None:
            lines = self._ocv_lines
            intercept, value_slope, slope = lines.take(segment, axis=1)
        elif isinstance(self.resistance_factor, float) and isinstance(rb_scale, float):
            lines = self._rb_lines * (current_a * rb_scale)
            lines += self._ocv_lines
            intercept, value_slope, slope = lines.take(segment, axis=1)
        else:  # Rb at each row's SOC, scaled per row: OCV and Rb lines taken apart
            lines = self._ocv_lines
            rows = self._rb_lines.take(segment, axis=1)
            scale = cast(np.ndarray, current_a * rb_scale * self.resistance_factor)
            rows *= scale[:, None] if np.ndim(soc) == 2 else scale
            rows += lines.take(segment, axis=1)
            intercept, value_slope, slope = rows
        value = value_slope * soc
        value += intercept
        if rb_v is not None:
            value += rb_v
        if not self._full_axis:  # a SOC on the last knot takes the last segment's slope
            slope[soc == self._soc_max] = lines[2, -2]
        return value, slope


def time_update(state: np.ndarray, tables: ModelTables, current_a: float,
                next_current_a: float, dt_s: float, wp: float, q_soc: float,
                q_up_v2: float, bias_decay: float | np.ndarray, q_bias_v2: float | np.ndarray,
                bias_var_max_v2: float = np.inf) -> float | np.ndarray:
    """Advance the batch from k to k+1 in place; return Rp (Ω) used: one float where
    every row takes the same impedance (:attr:`ModelTables.impedance_soc` set, or a batch
    of one row), else an array per row.

    ``current_a`` is I_k, ``next_current_a`` I_{k+1}; Rp(SOC_k, I_k, wp_k) and Cp(SOC_k);
    ``q_*`` are this step's process-noise variances, ``bias_decay`` = e^(−Δt/τ_b) (the
    bias decay and its noise may be per row, a pack's cells, where the impedance is); the
    bias variance is capped at ``bias_var_max_v2`` (correlations clipped to match).
    """
    beta = bias_decay
    d_soc = (tables.cell.coulombic_efficiency * dt_s * 0.5 * (current_a + next_current_a)
             / tables.cell.capacity_c)  # SOC by the trapezoid
    at = tables.impedance_soc
    one_cell = isinstance(tables.resistance_factor, float) and isinstance(
        tables.capacity_factor, float)
    if at is None and state.shape[1] == 1 and one_cell:
        at = float(state[SOC, 0])
    if isinstance(at, float):  # one impedance for all rows: scalar factors, two numpy calls
        rp, cp = tables.dynamics_at(at, current_a, wp)
        if tables.thermal is not None:  # Rp at the temperature already
            cp = cp * float(tables.thermal[2])
        a = dt_s / (cp * rp)
        phi = 1.0 - a + 0.5 * a * a  # Heun's Up transition, = ((A + F)/2)[1, 1]
        drive = (dt_s * 0.5) * ((current_a + next_current_a) - a * current_a) / cp
        # rows SOC, Up, b, P00, P01, P02, P11, P12, P22: Φ·P·Φᵀ is P01·phi, P02·beta,
        # P11·phi², P12·phi·beta, P22·beta² (the last two in a second call, bit for bit
        # the products of the batched path below)
        factors, terms = tables.scalar_step  # columns of ROWS, filled in place
        factors[1::3] = phi
        factors[2::3] = beta
        factors[P11] = phi * phi
        terms[SOC], terms[UP], terms[P00], terms[P11], terms[P22] = (d_soc, drive, q_soc,
                                                                     q_up_v2, q_bias_v2)
        state *= factors
        state[P12:] *= beta
        state += terms
    else:
        rp, cp = tables.dynamics(state[SOC] if at is None else at, current_a, wp)
        factor = tables.resistance_factor
        if not isinstance(factor, float):
            rp, cp = rp * factor, cp / factor
        if tables.thermal is not None:  # Rp at the temperature already
            cp = cp * tables.thermal[2]
        if not isinstance(tables.capacity_factor, float):
            state[SOC] += d_soc / tables.capacity_factor
            d_soc = 0.0
        a = dt_s / (cp * rp)
        phi = 1.0 - a + 0.5 * a * a
        # improved Euler, Eqs. 8–10 averaged out: SOC by the trapezoid, Up_{k+1} =
        # phi·Up_k + (Δt/Cp)·((I_k + I_{k+1})/2 − a·I_k/2)  (same as dpr.heun_step)
        drive = (dt_s * 0.5) * ((current_a + next_current_a) - a * current_a) / cp
        state[1::3] *= phi  # Up, P01, P12
        state[2::3] *= beta  # b, P02, P22
        state[P12:] *= beta  # P12 by phi·beta, P22 by beta²
        state[P11] *= phi * phi
        state[UP] += drive
        state[SOC] += d_soc  # and the process noise Q_w
        state[P00] += q_soc
        state[P11] += q_up_v2
        state[P22] += q_bias_v2
    if np.maximum.reduce(state[P22]) > bias_var_max_v2:
        np.minimum(state[P22], bias_var_max_v2, out=state[P22])
        _guard(state[P00:])
    return rp


def measurement_update(state: np.ndarray, tables: ModelTables, current_a: float,
                       voltage_v: float | np.ndarray, r_v2: float, gate_sigma: float = 0.0,
                       split_soc_step: float = np.inf, passes: int = 8,
                       bias_var_min_v2: float = 0.0, quadrature_soc_std: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Correct the batch in place with one voltage measurement (V; or one per row: a
    pack's cell voltages).

    Returns (predicted voltage ŷ⁻ per row, innovation y − ŷ⁻ per row, innovation variance
    S per row, measurement variance used per row). With ``gate_sigma`` > 0 the measurement
    variance is raised so that |y − ŷ| ≤ gate_sigma·√S (a robust update, not a rejection).
    If the tangent (EKF) update would move any row's SOC by more than ``split_soc_step``,
    it is redone: with ``quadrature_soc_std`` set, as :func:`quadrature_update` (exact
    posterior moments over SOC), which every row also takes while some row's SOC σ exceeds
    ``quadrature_soc_std``; without it, as ``passes`` updates with ``passes``·R,
    relinearizing the output between them (progressive correction: identical for a linear
    output, but a far-off SOC no longer jumps along one tangent of the curved OCV).
    Afterwards the bias variance is raised to at least ``bias_var_min_v2`` (raising a
    variance keeps P positive definite).
    """
    quadrature = quadrature_soc_std is not None
    first = None
    if quadrature_soc_std is None or np.maximum.reduce(state[P00]) <= quadrature_soc_std**2:
        first = _correct(state, tables, current_a, voltage_v, r_v2, gate_sigma,
                         split_soc_step)
    if first is None and quadrature:
        first = quadrature_update(state, tables, current_a, voltage_v, r_v2, gate_sigma)
    elif first is None:  # one tangent step would move SOC too far: progressive passes
        first = _correct(state, tables, current_a, voltage_v, r_v2 * passes, gate_sigma)
        assert first is not None  # no max_soc_step: _correct always updates
        for _ in range(passes - 1):
            _correct(state, tables, current_a, voltage_v, r_v2 * passes, gate_sigma)
        predicted, innovation, s_pass, r_pass = first
        r_used = r_pass / passes
        first = (predicted, innovation, s_pass - r_pass + r_used, r_used)
    if bias_var_min_v2 > 0.0:
        np.maximum(state[P22], bias_var_min_v2, out=state[P22])
    return first


_H_TERMS = np.array([P01, P11, P12, P02, P12, P22])  # columns 1 and 2 of P, row by row
_I = np.array([0, 0, 0, 1, 1, 2])  # row and column of P00, P01, P02, P11, P12, P22
_J = np.array([0, 1, 2, 1, 2, 2])
# Joseph terms from the rows [k0, k1, k2, h0, h1, h2]: left·right gives k_i·h_j, h_i·k_j
# and k_i·k_j for the six stored entries, in one product
_JOSEPH_LEFT = np.concatenate((_I, _I + 3, _I))
_JOSEPH_RIGHT = np.concatenate((_J + 3, _J, _J))


def _correct(state: np.ndarray, tables: ModelTables, current_a: float,
             voltage_v: float | np.ndarray, r_v2: float, gate_sigma: float,
             max_soc_step: float = np.inf
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """One EKF correction (see :func:`measurement_update`); returns None, leaving the
    state untouched, if it would move some SOC by more than ``max_soc_step``."""
    soc = state[SOC]
    value, c0 = tables.output(soc, current_a)
    predicted = value + state[UP]
    predicted += state[BIAS]
    innovation = voltage_v - predicted
    kh = np.empty((6, len(soc)))  # rows: gain k (0–2), h = P·Cᵀ (3–5)
    k, h = kh[:3], kh[3:]
    np.multiply(state[P00:P11], c0, out=h)  # column 0 of P times C0, then columns 1 and 2
    terms = state.take(_H_TERMS, axis=0)
    h += terms[:3]
    h += terms[3:]
    cpc = c0 * h[0]
    cpc += h[1]
    cpc += h[2]
    s = cpc + r_v2
    if gate_sigma > 0.0:
        np.maximum(s, innovation * innovation / (gate_sigma * gate_sigma), out=s)
    r_used = s - cpc
    np.divide(h, s, out=k)
    step = k * innovation
    if max_soc_step < np.inf and np.maximum.reduce(np.abs(step[0])) > max_soc_step:
        return None
    state[:3] += step
    np.maximum(soc, 0.0, out=soc)
    np.minimum(soc, 1.0, out=soc)
    # Joseph form, rank-one expansion: P − k·hᵀ − h·kᵀ + S·k·kᵀ, all six entries at once
    terms = kh.take(_JOSEPH_LEFT, axis=0)
    terms *= kh.take(_JOSEPH_RIGHT, axis=0)
    cov = state[P00:]
    cov -= terms[:6]
    cov -= terms[6:12]
    kk = terms[12:]
    kk *= s
    cov += kk
    _guard(cov)
    return predicted, innovation, s, r_used


# for the correlation check: the first and the second variance of each off-diagonal
# entry, then the entries themselves (indices into rows P00..P22)
_GUARD_TERMS = np.array([0, 0, 3, 3, 5, 5, 1, 2, 4])
_OFF = np.array([1, 2, 4])  # P01, P02, P12
CORR_MAX2 = CORR_MAX * CORR_MAX


def _guard(cov: np.ndarray) -> None:
    """Keep each covariance (rows P00..P22 of ``cov``) positive definite in place: SOC and
    Up variances at least VAR_FLOOR, bias variance >= 0, |correlations| < 1."""
    np.maximum(cov[0::3], VAR_FLOOR, out=cov[0::3])  # P00, P11
    np.maximum(cov[5], 0.0, out=cov[5])
    terms = cov.take(_GUARD_TERMS, axis=0)
    limit = terms[:3] * terms[3:6]
    limit *= CORR_MAX2
    off = terms[6:]
    if np.logical_or.reduce(off * off > limit, axis=None):  # rare: clip into (−1, 1)
        bound = np.sqrt(limit)
        off = np.minimum(off, bound)
        np.negative(bound, out=bound)
        np.maximum(off, bound, out=off)
        cov[_OFF] = off


QUADRATURE_ROWS = 2048  # rows per block of the quadrature grid (bounds its memory)


def quadrature_update(state: np.ndarray, tables: ModelTables, current_a: float,
                      voltage_v: float | np.ndarray, r_v2: float, gate_sigma: float = 0.0,
                      points: int = 128
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`quadrature_block` over the batch, ``QUADRATURE_ROWS`` rows at a time: the
    grid is rows × ``points`` arrays, ~20 MB each for a pack of 96 cells × 200 particles
    in one block (the daemon peaked at 366 MB). Rows are independent, so this is exact."""
    n = state.shape[1]
    if n <= QUADRATURE_ROWS:
        return quadrature_block(state, tables, current_a, voltage_v, r_v2, gate_sigma, points)
    parts = []
    for start in range(0, n, QUADRATURE_ROWS):
        rows = slice(start, min(n, start + QUADRATURE_ROWS))
        volts = voltage_v if np.ndim(voltage_v) == 0 else cast(np.ndarray, voltage_v)[rows]
        parts.append(quadrature_block(state[:, rows], tables.for_rows(rows), current_a, volts,
                                      r_v2, gate_sigma, points))
    predicted, innovation, s_var, r_used = (np.concatenate(columns)
                                            for columns in zip(*parts, strict=True))
    return predicted, innovation, s_var, r_used


def quadrature_block(state: np.ndarray, tables: ModelTables, current_a: float,
                      voltage_v: float | np.ndarray, r_v2: float, gate_sigma: float = 0.0,
                      points: int = 128
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Correct the batch in place with the exact posterior moments of one voltage (V).

    The output is nonlinear in SOC alone and linear in Up and b, so given SOC the update
    is a linear Kalman update of (Up, b), and the posterior over SOC is one-dimensional:
    prior N(SOC; m, P00) times the likelihood N(y; g(SOC) + E[Up + b | SOC], S_z) with
    g = Uocv + I·Rb, evaluated on ``points`` midpoints of [m ± 6σ] ∩ [0, 1] (the SOC range
    is a hard bound, not a clip). The Gaussian that replaces each row has the posterior's
    mean and covariance (law of total covariance). Where the OCV is linear over the prior
    this is the EKF update; where it is not (a wide σ on a curved or flat OCV) it neither
    jumps along one tangent nor claims the precision of a steep slope it is not on.
    With ``gate_sigma`` > 0 the measurement variance is raised so that the best-fitting
    SOC lies within gate_sigma·√S_z. Returns the same tuple as :func:`measurement_update`
    (predicted voltage, innovation, innovation variance: moments of the prior predictive).
    """
    m, p00 = state[SOC], state[P00]
    sd = np.sqrt(p00)
    lo = np.maximum(m - 6.0 * sd, 0.0)
    hi = np.minimum(m + 6.0 * sd, 1.0)
    u = (np.arange(points) + 0.5) / points
    grid = lo[:, None] + (hi - lo)[:, None] * u  # (N, G)
    g, _ = tables.output(grid, current_a)
    b_up, b_b = state[P01] / p00, state[P02] / p00  # regression of Up, b on SOC
    pu = state[P11] - state[P01] * b_up  # Up, b covariance given SOC
    pb = state[P22] - state[P02] * b_b
    pub = state[P12] - state[P01] * b_b
    var_u = np.maximum(pu + pb + 2.0 * pub, 0.0)
    b_u = b_up + b_b
    mean_u = state[UP] + state[BIAS]
    offset = grid - m[:, None]
    mu = g + mean_u[:, None] + b_u[:, None] * offset  # E[y − v | SOC] on the grid
    nu = (voltage_v if np.ndim(voltage_v) == 0 else cast(np.ndarray, voltage_v)[:, None]) - mu
    r_used = np.full_like(m, r_v2)
    if gate_sigma > 0.0:
        best = np.min(nu * nu, axis=1)
        np.maximum(r_used, best / (gate_sigma * gate_sigma) - var_u, out=r_used)
    s_z = var_u + r_used
    log_prior = -0.5 * offset * offset / p00[:, None]
    prior_w = np.exp(log_prior - log_prior.max(axis=1, keepdims=True))
    prior_w /= prior_w.sum(axis=1, keepdims=True)
    log_w = log_prior - 0.5 * nu * nu / s_z[:, None]
    w = np.exp(log_w - log_w.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    # predictive moments (prior over the grid) for the innovation and the particle weights
    predicted = (prior_w * mu).sum(axis=1)
    s_var = (prior_w * (mu - predicted[:, None]) ** 2).sum(axis=1) + s_z
    innovation = voltage_v - predicted
    # posterior moments of SOC and g(SOC)
    mean_s = (w * grid).sum(axis=1)
    mean_g = (w * g).sum(axis=1)
    ds, dg = grid - mean_s[:, None], g - mean_g[:, None]
    spacing = (hi - lo) / points
    var_s = np.maximum((w * ds * ds).sum(axis=1), spacing * spacing / 12.0)
    var_g = (w * dg * dg).sum(axis=1)
    cov_sg = (w * ds * dg).sum(axis=1)
    # E[(Up, b) | SOC, y] = const + c1·SOC + c2·g(SOC), with Kalman gains k given SOC
    k_up, k_b = (pu + pub) / s_z, (pb + pub) / s_z
    c1_up, c1_b = b_up - k_up * b_u, b_b - k_b * b_u
    c2_up, c2_b = -k_up, -k_b
    shift_s = mean_s - m
    resid = voltage_v - mean_g - mean_u - b_u * shift_s
    state[UP] += b_up * shift_s + k_up * resid
    state[BIAS] += b_b * shift_s + k_b * resid
    state[SOC] = mean_s
    state[P00] = var_s
    state[P01] = c1_up * var_s + c2_up * cov_sg
    state[P02] = c1_b * var_s + c2_b * cov_sg
    state[P11] = (pu - k_up * k_up * s_z + c1_up * c1_up * var_s
                  + 2.0 * c1_up * c2_up * cov_sg + c2_up * c2_up * var_g)
    state[P22] = (pb - k_b * k_b * s_z + c1_b * c1_b * var_s
                  + 2.0 * c1_b * c2_b * cov_sg + c2_b * c2_b * var_g)
    state[P12] = (pub - k_up * k_b * s_z + c1_up * c1_b * var_s
                  + (c1_up * c2_b + c2_up * c1_b) * cov_sg + c2_up * c2_b * var_g)
    _guard(state[P00:])
    return predicted, innovation, s_var, r_used


def _normal_cdf(x: np.ndarray) -> np.ndarray:
    """Φ(x), standard normal CDF, vectorized (Abramowitz & Stegun 7.1.26 for erfc, absolute
    error < 1e-7; good enough for weights and moments that ignore masses below 1e-6)."""
    z = np.abs(x) / np.sqrt(2.0)
    t = 1.0 / (1.0 + 0.3275911 * z)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741
                                                       + t * (-1.453152027 + t * 1.061405429))))
    tail = 0.5 * poly * np.exp(-z * z)  # 1 − Φ(|x|)
    return np.where(x >= 0.0, 1.0 - tail, tail)


#: a row whose Gaussian holds less than this of its mass in the band counts as outside it
MIN_BAND_MASS = 1e-6


def truncate_soc(state: np.ndarray, low: np.ndarray | float, high: np.ndarray | float
                 ) -> np.ndarray:
    """Condition every row on SOC ∈ [``low``, ``high``] (fractions, per row or one), in
    place: each row's Gaussian is replaced by the moments of its truncation to the band
    (SOC mean and variance of the truncated normal; Up and b move and shrink through their
    covariance with SOC, as a linear regression on SOC gives). Returns each row's
    probability mass inside the band (the factor on its weight); a row with less than
    :data:`MIN_BAND_MASS` is only clipped into the band (its weight is ~0 anyway)."""
    std = np.sqrt(np.maximum(state[P00], VAR_FLOOR))
    alpha, beta = (low - state[SOC]) / std, (high - state[SOC]) / std
    mass = _normal_cdf(beta) - _normal_cdf(alpha)
    inside = mass >= MIN_BAND_MASS
    z = np.where(inside, mass, 1.0)
    pdf_a, pdf_b = (np.exp(-0.5 * v * v) / np.sqrt(2.0 * np.pi) for v in (alpha, beta))
    shift = np.where(inside, std * (pdf_a - pdf_b) / z, 0.0)
    factor = 1.0 + (alpha * pdf_a - beta * pdf_b) / z - ((pdf_a - pdf_b) / z) ** 2
    factor = np.where(inside, np.clip(factor, 1e-9, 1.0), 1.0)
    p00 = np.maximum(state[P00], VAR_FLOOR)
    gain_up, gain_b = state[P01] / p00, state[P02] / p00
    shrink = 1.0 - factor
    state[SOC] += shift
    state[UP] += gain_up * shift
    state[BIAS] += gain_b * shift
    state[P11] -= gain_up * state[P01] * shrink
    state[P12] -= gain_up * state[P02] * shrink
    state[P22] -= gain_b * state[P02] * shrink
    state[P01] *= factor
    state[P02] *= factor
    state[P00] *= factor
    np.clip(state[SOC], low, high, out=state[SOC])
    np.maximum(state[P11], VAR_FLOOR, out=state[P11])
    return np.where(inside, mass, 0.0)
