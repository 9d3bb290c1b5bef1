"""Rb, Rp,t and Cp from 30 s current pulses (paper Section 3.1), per SOC point.

Each pulse window runs from ``pre_s`` before the pulse to ``relax_s`` after it. The model
fitted is the estimator's own one-RC output with the improved-Euler step::

    V[k] = V0 + (Uocv(SOC[k]) − Uocv(SOC[0])) + Rb·I[k] + Rp,t·x_τ[k] + U0·d_τ[k]

where ``x_τ`` is the unit-resistance RC response (τ = Rp,t·Cp) and ``d_τ`` the free decay of
an initial polarization ``U0`` left by earlier current. For a given τ the model is linear
in (Rb, Rp,t) and the per-pulse (V0, U0), so τ is found by a 1-D search (variable projection)
and the rest by least squares. All pulses at one SOC point are fitted jointly (one Rb,
Rp,t, Cp per SOC, as the cell file holds); each pulse is also fitted alone to show how the
parameters change with current and direction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bms_node.identification.recursion import heun_rc
from bms_node.identification.search import minimize_log
from bms_node.identification.segments import IdentificationError, Run

TAU_RANGE_S = (0.3, 3000.0)


@dataclass(frozen=True)
class PulseWindow:
    """One pulse and its surroundings: time (s from window start), current (A), voltage
    (V), SOC, and the pulse's current (A) and start SOC."""

    time_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    soc: np.ndarray
    pulse_current_a: float
    soc_start: float


@dataclass(frozen=True)
class PulseFit:
    """Fitted Rb, Rp,t (Ω), Cp (F), τ (s) and voltage residuals (V) of one or more pulses."""

    soc: float
    rb_ohm: float
    rpt_ohm: float
    cp_f: float
    tau_s: float
    rmse_v: float
    max_error_v: float
    currents_a: tuple[float, ...]
    residuals_v: tuple[np.ndarray, ...] = field(repr=False)
    fitted_v: tuple[np.ndarray, ...] = field(repr=False)
    windows: tuple[PulseWindow, ...] = field(repr=False)


def windows(time_s: np.ndarray, current_a: np.ndarray, voltage_v: np.ndarray,
            soc: np.ndarray, pairs: list[tuple[Run, Run]], pre_s: float,
            relax_s: float) -> list[PulseWindow]:
    """Cut a window around each (pulse, following rest) pair."""
    out = []
    dt = float(np.median(np.diff(time_s)))
    for pulse, after in pairs:
        start = max(0, pulse.start - round(pre_s / dt))
        stop = min(after.stop, pulse.stop + round(relax_s / dt))
        sl = slice(start, stop)
        out.append(PulseWindow(time_s[sl] - time_s[start], current_a[sl], voltage_v[sl],
                               soc[sl], pulse.current_a, float(soc[pulse.start])))
    return out


def _design(w: PulseWindow, tau_s: float, ocv: Callable) -> tuple[np.ndarray, ...]:
    x = heun_rc(w.time_s, w.current_a, 1.0, tau_s)  # Rp = 1 Ω, Cp = τ
    decay = heun_rc(w.time_s, np.zeros(len(w.time_s)), 1.0, tau_s, up0_v=1.0)
    y = w.voltage_v - (ocv(w.soc) - ocv(w.soc[0]))
    return y, w.current_a, x, decay


def _solve(group: list[PulseWindow], tau_s: float, ocv: Callable
           ) -> tuple[float, np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Least squares for one τ: shared (Rb, Rp,t), per-pulse (V0, U0). The normal
    equations are assembled block by block (each pulse's own columns are zero elsewhere)."""
    n = 2 + 2 * len(group)
    normal = np.zeros((n, n))
    rhs = np.zeros(n)
    blocks = []
    for j, w in enumerate(group):
        y, i, x, decay = _design(w, tau_s, ocv)
        columns = np.column_stack((i, x, np.ones_like(y), decay))
        index = [0, 1, 2 + 2 * j, 3 + 2 * j]
        normal[np.ix_(index, index)] += columns.T @ columns
        rhs[index] += columns.T @ y
        blocks.append((columns, index, y, w.voltage_v - y))
    scale = np.sqrt(np.maximum(np.diag(normal), 1e-300))
    coef = np.linalg.solve(normal / np.outer(scale, scale), rhs / scale) / scale
    residuals, fitted = [], []
    for columns, index, y, offset in blocks:
        model = columns @ coef[index]
        residuals.append(y - model)
        fitted.append(model + offset)
    total = float(sum(np.sum(r**2) for r in residuals))
    return total, coef, residuals, fitted


def fit_group(group: list[PulseWindow], ocv: Callable) -> PulseFit:
    """Fit one (Rb, Rp,t, τ) to all pulses in ``group`` (their own V0, U0 each)."""
    tau = minimize_log(lambda t: _solve(group, t, ocv)[0], *TAU_RANGE_S)
    _, coef, residuals, fitted = _solve(group, tau, ocv)
    rb, rpt = float(coef[0]), float(coef[1])
    if rb <= 0 or rpt <= 0:
        raise IdentificationError(
            f"pulse fit at SOC {np.mean([w.soc_start for w in group]):.3f} gave a "
            f"non-positive resistance (Rb {rb:.3e} Ω, Rp,t {rpt:.3e} Ω)")
    all_res = np.concatenate(residuals)
    return PulseFit(float(np.mean([w.soc_start for w in group])), rb, rpt, tau / rpt, tau,
                    float(np.sqrt(np.mean(all_res**2))), float(np.max(np.abs(all_res))),
                    tuple(w.pulse_current_a for w in group), tuple(residuals), tuple(fitted),
                    tuple(group))


def group_by_soc(pulse_windows: list[PulseWindow], gap: float = 0.03
                 ) -> list[list[PulseWindow]]:
    """Group pulses into SOC points: sorted by start SOC, a new group starts where the
    next start SOC is more than ``gap`` above the previous one."""
    ordered = sorted(pulse_windows, key=lambda w: w.soc_start)
    groups: list[list[PulseWindow]] = []
    for w in ordered:
        if groups and w.soc_start - groups[-1][-1].soc_start <= gap:
            groups[-1].append(w)
        else:
            groups.append([w])
    return groups
