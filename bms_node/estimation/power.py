"""State of power: the largest charge and discharge currents a cell, or a series pack, can
carry for a horizon without crossing its voltage limits, at a stated confidence.

For each cell, horizon T and direction, a constant current I applied from now is predicted
with the DPR model (EQUATIONS.md Eq. 1, 4) from the filter's state (:class:`FilterView`):
on the grid t = 0, T/N, …, T (N = :data:`SUBSTEPS`; Rp and Cp at the horizon's mid SOC,
OCV and Rb at each t)::

    V(t) = Uocv(SOC + η·I·t/Q) + I·Rb·f_b + Up(t) + Us(t)
    Up(t) = Up·e^(−t/τ) + I·Rp·(1 − e^(−t/τ)),   τ = Rp·Cp

Rp is the larger of the DPR law's two ends over the horizon (wp falls to 0 at a step and
rises at most by Eq. 6's rise rate; a larger Rp moves Up further). Its σ at each t is

    σ² = g·Σ·gᵀ + σ_model² + σ_fast²,   g = [ΔV_SOC / (z·σ_SOC), e^(−t/τ)]

with Σ the filter's mixture covariance of (SOC, Up) (SOC variance at least the estimate's
``soc_std``², which includes any model-mismatch widening), ΔV_SOC the change of
Uocv + I·Rb·f_b over z·σ_SOC toward the limit (a secant: a knee of the OCV a few σ away
counts), σ_model the cell file's identified slow model error (``model_error``) at the
predicted SOC and the larger of the effective current and the pulse's own C-rate (the
filter's constant ``bias_std_v`` for a file without one), σ_fast its fast part (the
filter's measurement σ without one). The voltage-bias state is not added: the identified
error is the residual of the model without it. The current is accepted where
V − z·σ ≥ ``voltage_min_v`` (discharge) or V + z·σ ≤ ``voltage_max_v`` (charge) at every
grid point, z the one-sided normal quantile of ``confidence``; the limit is the largest such
|I| up to the current limit (regula falsi, from the side that holds). A series pack
carries one current: its limit is that of its limiting cell. Sign: current positive =
charge; discharge limits and powers are negative. Pure numpy: no CAN, files or clocks.
"""

from __future__ import annotations

from dataclasses import dataclass
from statistics import NormalDist
from typing import Any, Protocol

import numpy as np

from bms_node.estimation.gaussian import P00, P01, P11, SOC, UP
from bms_node.model import lookup
from bms_node.model.error import bias_std_at
from bms_node.model.params import CellParams

#: Intervals of every horizon's grid (the times the limits are checked at).
SUBSTEPS = 10
#: Steps of the root search on the current (Illinois regula falsi; the voltage is nearly
#: linear in it, so this many leave it within milliamperes of the limit, on the safe side).
SOLVER_STEPS = 10
DEFAULT_HORIZONS_S = (2.0, 10.0, 30.0)
DEFAULT_CONFIDENCE = 0.975
#: Accepted ranges: horizons (s; the BMS_PowerLimits frame carries 1..63 s), how many
#: horizons (the frame is sent once per horizon per cycle), confidence (one-sided).
HORIZON_BOUNDS_S = (1.0, 63.0)
MAX_HORIZONS = 3
CONFIDENCE_BOUNDS = (0.5, 0.9999)


@dataclass(frozen=True)
class PowerSettings:
    """What the state of power is computed for (section ``state_of_power`` of an estimator
    configuration).

    :param horizons_s: horizons (s), each in :data:`HORIZON_BOUNDS_S`, at most
        :data:`MAX_HORIZONS`.
    :param confidence: probability (one-sided) that a published limit holds under the
        filter's σ, in :data:`CONFIDENCE_BOUNDS`.
    """

    horizons_s: tuple[float, ...] = DEFAULT_HORIZONS_S
    confidence: float = DEFAULT_CONFIDENCE

    @property
    def z(self) -> float:
        """The one-sided normal quantile of :attr:`confidence` (1.96 at 97.5 %)."""
        return NormalDist().inv_cdf(self.confidence)


@dataclass(frozen=True)
class FilterView:
    """The filter's state as the state of power reads it; arrays of C (cell order).

    :param soc: SOC estimate (fraction); :param soc_std: its 1σ (the estimate's, widened).
    :param up_v: polarization voltage Up (V); :param up_std_v: its 1σ (V).
    :param soc_up_cov: covariance of SOC and Up (fraction·V).
    :param capacity_ah: capacity (Ah).
    :param rb_factor: × the cell file's Rb (resistance factor × ohmic tracking scale).
    :param rp_factor: × the cell file's Rp and slow-branch r, ÷ Cp.
    :param slow_v: the slow branch voltage Us (V; 0 without a slow branch).
    :param effective_current_c: the low-passed |I| the model error is banded by (C-rate).
    :param wp: the pack's DPR weight wp now (0 for Thevenin).
    :param fast_std_v: σ of the fast model error and sensor (V).
    :param model_std_v: the slow model error σ (V) for a cell file without ``model_error``.
    """

    soc: np.ndarray
    soc_std: np.ndarray
    up_v: np.ndarray
    up_std_v: np.ndarray
    soc_up_cov: np.ndarray
    capacity_ah: np.ndarray
    rb_factor: np.ndarray
    rp_factor: np.ndarray
    slow_v: np.ndarray
    effective_current_c: np.ndarray
    wp: float
    fast_std_v: float
    model_std_v: float


@dataclass(frozen=True)
class PowerLimits:
    """Limits per horizon (rows, :attr:`horizons_s` order) for each cell and for the pack.

    Per cell (H, C): ``charge_current_a`` (A, >= 0), ``discharge_current_a`` (A, <= 0);
    ``*_by_current``: True where the cell file's current limit, not a voltage limit, set it.
    Pack (H): ``pack_*_current_a`` the smallest of the cells' currents (one series
    current), ``*_cell`` the index (0-based) of the cell closest to its voltage limit while
    carrying it (the cell that sets it, or, where the current limit does, the next to),
    ``*_power_w`` (W; charge >= 0, discharge <= 0) the current times the pack's predicted
    mean voltage at the end of the horizon (Σ of the cells') while carrying it.
    """

    horizons_s: tuple[float, ...]
    confidence: float
    charge_current_a: np.ndarray
    discharge_current_a: np.ndarray
    charge_by_current: np.ndarray
    discharge_by_current: np.ndarray
    pack_charge_current_a: np.ndarray
    pack_discharge_current_a: np.ndarray
    charge_cell: np.ndarray
    discharge_cell: np.ndarray
    charge_power_w: np.ndarray
    discharge_power_w: np.ndarray


class PowerSource(Protocol):
    """An estimator the state of power reads (:class:`.Estimator`, :class:`.PackEstimator`):
    its cell file, its configuration (``config.power``: :class:`PowerSettings`) and state."""

    cell: CellParams
    config: Any

    def power_view(self) -> FilterView:
        """Its :class:`FilterView` as of the last step."""
        ...


def of(estimator: PowerSource) -> PowerLimits:
    """The limits of ``estimator`` now: its configuration's horizons and confidence, the cell
    file's current limits."""
    return limits(estimator.cell, estimator.power_view(), estimator.config.power)


def view_of(state: np.ndarray, weights: np.ndarray, soc_std: np.ndarray,
            capacity_ah: np.ndarray, rb_factor: np.ndarray, rp_factor: np.ndarray,
            slow_v: np.ndarray, effective_current_c: np.ndarray, wp: float,
            fast_std_v: float, model_std_v: float) -> FilterView:
    """:class:`FilterView` from the kernel's particles: ``state`` (ROWS, C, M) in the
    layout of :mod:`.gaussian`, ``weights`` (C, M) normalized; the mixture moments of SOC
    and Up (particle covariances plus spread) per cell, the SOC variance at least
    ``soc_std``² (C)."""
    soc_p, up_p = state[SOC], state[UP]
    soc = np.einsum("cm,cm->c", weights, soc_p)
    up = np.einsum("cm,cm->c", weights, up_p)
    ds, du = soc_p - soc[:, None], up_p - up[:, None]
    var_soc = np.einsum("cm,cm->c", weights, state[P00] + ds * ds)
    var_up = np.einsum("cm,cm->c", weights, state[P11] + du * du)
    cov = np.einsum("cm,cm->c", weights, state[P01] + ds * du)
    soc_var = np.maximum(var_soc, np.asarray(soc_std, float) ** 2)
    return FilterView(
        soc=np.clip(soc, 0.0, 1.0), soc_std=np.sqrt(soc_var), up_v=up,
        up_std_v=np.sqrt(np.maximum(var_up, 0.0)), soc_up_cov=cov,
        capacity_ah=np.asarray(capacity_ah, float), rb_factor=np.asarray(rb_factor, float),
        rp_factor=np.asarray(rp_factor, float), slow_v=np.asarray(slow_v, float),
        effective_current_c=np.asarray(effective_current_c, float), wp=float(wp),
        fast_std_v=float(fast_std_v), model_std_v=float(model_std_v))


def predict(cell: CellParams, view: FilterView, current_a: np.ndarray, horizon_s: np.ndarray,
            z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The voltage of each cell under a constant ``current_a`` (A, charge > 0) for
    ``horizon_s`` (s); both broadcast against (C,) (e.g. (2, H, C) and (1, H, 1)).

    :returns: (lowest V − z·σ, highest V + z·σ over the grid t = 0 … T, mean V at T), V,
        each of the broadcast shape.
    """
    current = np.asarray(current_a, dtype=float)
    horizon = np.asarray(horizon_s, dtype=float)
    shape = np.broadcast_shapes(current.shape, horizon.shape, view.soc.shape)
    current, horizon = np.broadcast_to(current, shape), np.broadcast_to(horizon, shape)
    soc_rate = cell.coulombic_efficiency * current / (view.capacity_ah * 3600.0)
    # impedance at the horizon's mid SOC (the SOC moves a few % at most over it)
    mid = np.minimum(np.maximum(view.soc + 0.5 * soc_rate * horizon, 0.0), 1.0)
    rise = np.polyval(cell.wp_law.rise_poly, current / cell.capacity_ah)
    wp_high = np.minimum(view.wp + np.maximum(rise, 0.0) * horizon, 1.0)
    transient = lookup.rpt(cell, mid)
    steady = wp_high * lookup.rpc(cell, mid, current) + (1.0 - wp_high) * transient
    rp = np.maximum(transient, steady) * view.rp_factor
    tau = rp * lookup.cp(cell, mid) / view.rp_factor
    t = horizon * (np.arange(SUBSTEPS + 1) / SUBSTEPS).reshape((-1,) + (1,) * len(shape))
    gain = np.exp(-t / tau)
    up = gain * view.up_v + (1.0 - gain) * current * rp
    soc_t = np.minimum(np.maximum(view.soc + soc_rate * t, 0.0), 1.0)
    rb_gain = current * view.rb_factor

    def soc_part(soc: np.ndarray) -> np.ndarray:
        """The SOC-dependent part of V (V): Uocv + I·Rb."""
        return lookup.ocv(cell, soc) + rb_gain * lookup.rb(cell, soc)

    at = soc_part(soc_t)
    mean = at + up + slow_at(cell, view, current, t)
    # the SOC's effect through secants over z·σ toward each limit (the OCV's knees are not
    # linear on that scale: a tangent on the plateau would miss the knee a σ away)
    step = np.maximum(z * view.soc_std, 1e-6)
    g_up = (soc_part(np.minimum(soc_t + step, 1.0)) - at) / step
    g_down = (at - soc_part(np.maximum(soc_t - step, 0.0))) / step
    c_rate = np.maximum(view.effective_current_c, np.abs(current) / cell.capacity_ah)
    rest = gain * gain * view.up_std_v**2 + model_var(cell, view, soc_t, c_rate)
    var_soc = view.soc_std**2

    def spread(g: np.ndarray) -> np.ndarray:
        var = g * g * var_soc + 2.0 * g * gain * view.soc_up_cov + rest
        return z * np.sqrt(np.maximum(var, 0.0))

    return ((mean - spread(g_down)).min(axis=0), (mean + spread(g_up)).max(axis=0),
            mean[-1])


def slow_at(cell: CellParams, view: FilterView, current_a: np.ndarray,
            t_s: np.ndarray) -> np.ndarray | float:
    """The slow branch voltage (V) ``t_s`` (s) into a constant ``current_a`` (A)."""
    branch = cell.slow_branch
    if branch is None:
        return 0.0
    a = np.exp(-t_s / branch.tau_s)
    return a * view.slow_v + (1.0 - a) * branch.r_ohm * view.rp_factor * current_a


def model_var(cell: CellParams, view: FilterView, soc: np.ndarray,
              current_c: np.ndarray) -> np.ndarray | float:
    """The model error's variance (V², slow plus fast) at ``soc`` (fraction) and
    ``current_c`` (C-rate): the cell file's ``model_error``, else the filter's figures."""
    error = cell.model_error
    if error is None:
        return view.model_std_v**2 + view.fast_std_v**2
    return bias_std_at(error, soc, current_c) ** 2 + error.voltage_std_v**2


def limits(cell: CellParams, view: FilterView, settings: PowerSettings,
           current_min_a: float | None = None,
           current_max_a: float | None = None) -> PowerLimits:
    """The charge and discharge current limits of every cell and of the pack (module
    docstring) for ``settings``' horizons; the currents are capped at ``current_min_a``
    (< 0) and ``current_max_a`` (> 0) A, by default the cell file's limits."""
    low_cap = cell.limits.current_min_a if current_min_a is None else current_min_a
    high_cap = cell.limits.current_max_a if current_max_a is None else current_max_a
    if not (low_cap < 0.0 < high_cap):
        raise ValueError(f"current limits must bracket 0, got [{low_cap!r}, {high_cap!r}] A")
    z, cells = settings.z, view.soc.size
    horizon = np.asarray(settings.horizons_s, dtype=float)[None, :, None]
    sign = np.array([1.0, -1.0])[:, None, None]  # row 0 charge, row 1 discharge
    cap = np.broadcast_to(np.array([high_cap, -low_cap])[:, None, None],
                          (2, horizon.shape[1], cells))

    def margin(magnitude: np.ndarray) -> np.ndarray:
        """V how far inside its limit the voltage stays at z·σ (< 0: crossed)."""
        low, high, _ = predict(cell, view, sign * magnitude, horizon, z)
        return np.where(sign > 0, cell.limits.voltage_max_v - high,
                        low - cell.limits.voltage_min_v)

    # Illinois regula falsi on the bracket [0, cap]: lo always holds, hi never does
    lo, hi = np.zeros(cap.shape), cap.copy()
    f_lo, f_hi = margin(lo), margin(hi)
    by_current = f_hi >= 0.0
    active = (f_lo >= 0.0) & ~by_current
    side = np.zeros(cap.shape)
    for _ in range(SOLVER_STEPS):
        safe_hi = np.where(active, f_hi, -1.0)
        x = np.where(active, hi - safe_hi * (hi - lo) / np.minimum(safe_hi - f_lo, -1e-12), lo)
        x = np.minimum(np.maximum(x, lo), hi)
        fx = margin(x)
        ok = fx >= 0.0
        f_hi = np.where(ok & (side > 0), 0.5 * f_hi, f_hi)
        f_lo = np.where(~ok & (side < 0), 0.5 * f_lo, f_lo)
        lo, f_lo = np.where(ok, x, lo), np.where(ok, fx, f_lo)
        hi, f_hi = np.where(ok, hi, x), np.where(ok, f_hi, fx)
        side = np.where(ok, 1.0, -1.0)
    magnitude = np.where(by_current, cap, np.where(active, lo, 0.0))
    charge, discharge = magnitude[0], -magnitude[1]
    pack = (sign * magnitude.min(axis=2, keepdims=True))  # (2, H, 1): one series current
    _, _, end_v = predict(cell, view, pack, horizon, z)
    power = pack[:, :, 0] * end_v.sum(axis=2)
    # the limiting cell: the one closest to its voltage limit at the pack's current (the
    # one whose voltage sets it; where the current limit does, the next to)
    limiting = np.argmin(margin(np.broadcast_to(np.abs(pack), cap.shape)), axis=2)
    return PowerLimits(
        horizons_s=tuple(settings.horizons_s), confidence=settings.confidence,
        charge_current_a=charge, discharge_current_a=discharge,
        charge_by_current=by_current[0], discharge_by_current=by_current[1],
        pack_charge_current_a=pack[0, :, 0], pack_discharge_current_a=pack[1, :, 0],
        charge_cell=limiting[0], discharge_cell=limiting[1],
        charge_power_w=power[0], discharge_power_w=power[1])
