"""Thevenin and DPR model equations (Eqs. 1, 4, 7–10), vectorized over a batch of states.

State ``x = [SOC, Up]`` (SOC fraction, Up in V), input current I in A (charge > 0).
Thevenin is the DPR model with ``wp ≡ 0`` (Rp = Rp,t).
"""

from __future__ import annotations

import numpy as np

from bms_node.model import lookup
from bms_node.model.params import CellParams

ArrayLike = np.ndarray | float


def polarization_resistance(cell: CellParams, soc: ArrayLike, current_a: ArrayLike,
                            wp: ArrayLike) -> np.ndarray:
    """Rp = wp·Rp,c(SOC, I) + (1 − wp)·Rp,t(SOC) in Ω (Eq. 4)."""
    wp = np.asarray(wp, dtype=float)
    transient = lookup.rpt(cell, soc)
    if not np.any(wp):
        return np.broadcast_to(transient, np.broadcast(transient, wp).shape).copy()
    return wp * lookup.rpc(cell, soc, current_a) + (1.0 - wp) * transient


def output_voltage(cell: CellParams, soc: ArrayLike, up_v: ArrayLike,
                   current_a: ArrayLike) -> np.ndarray:
    """Terminal voltage Ut = Uocv(SOC) + I·Rb(SOC) + Up in V (Eq. 1)."""
    return lookup.ocv(cell, soc) + current_a * lookup.rb(cell, soc) + up_v


def state_derivative(cell: CellParams, up_v: ArrayLike, current_a: ArrayLike,
                     rp_ohm: ArrayLike, cp_f: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(dSOC/dt in 1/s, dUp/dt in V/s) = (η·I/Q, −Up/(Cp·Rp) + I/Cp)."""
    dsoc = cell.coulombic_efficiency * np.asarray(current_a, float) / cell.capacity_c
    dup = -np.asarray(up_v) / (cp_f * rp_ohm) + current_a / cp_f
    return dsoc, dup


def euler_step(cell: CellParams, soc: ArrayLike, up_v: ArrayLike, current_a: ArrayLike,
               dt_s: float, rp_ohm: ArrayLike, cp_f: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
    """Explicit Euler (Eq. 7): ``x_{k+1} = A·x_k + B·I_k`` with A, B from Rp, Cp at step k."""
    a = dt_s / (cp_f * rp_ohm)
    soc_next = soc + cell.coulombic_efficiency * dt_s / cell.capacity_c * current_a
    up_next = (1.0 - a) * up_v + dt_s / cp_f * current_a
    return soc_next, up_next


def heun_step(cell: CellParams, soc: ArrayLike, up_v: ArrayLike, current_a: ArrayLike,
              next_current_a: ArrayLike, dt_s: float, rp_ohm: ArrayLike,
              cp_f: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
    """Improved Euler (Eqs. 8–10): mean of predictor ``A·x_k + B·I_k`` and corrector
    ``F·x_k + B·I_{k+1} − G·I_k``; ``a = Δt/(Cp·Rp)`` from Rp, Cp at step k."""
    a = dt_s / (cp_f * rp_ohm)
    b_soc = cell.coulombic_efficiency * dt_s / cell.capacity_c
    b_up = dt_s / cp_f
    soc_next = soc + 0.5 * b_soc * (current_a + next_current_a)
    predictor = (1.0 - a) * up_v + b_up * current_a
    corrector = (1.0 - a * (1.0 - a)) * up_v + b_up * next_current_a - a * b_up * current_a
    return soc_next, 0.5 * (predictor + corrector)


def step(cell: CellParams, soc: ArrayLike, up_v: ArrayLike, current_a: ArrayLike,
         next_current_a: ArrayLike, dt_s: float, wp: ArrayLike,
         method: str = "heun") -> tuple[ArrayLike, ArrayLike]:
    """One step from k to k+1 with Rp(SOC_k, I_k, wp_k) and Cp(SOC_k); ``method`` is
    ``"heun"`` (improved Euler) or ``"euler"`` (explicit Euler, uses I_k only)."""
    rp_ohm = polarization_resistance(cell, soc, current_a, wp)
    cp_f = lookup.cp(cell, soc)
    if method == "heun":
        return heun_step(cell, soc, up_v, current_a, next_current_a, dt_s, rp_ohm, cp_f)
    if method == "euler":
        return euler_step(cell, soc, up_v, current_a, dt_s, rp_ohm, cp_f)
    raise ValueError(f"unknown integration method {method!r} (use 'heun' or 'euler')")
