"""Open-loop simulation of the DPR and Thevenin models over a current series."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bms_node.model import dpr, lookup, slow
from bms_node.model.params import CellParams
from bms_node.model.wp import WpTracker

MODELS = ("dpr", "thevenin")

#: Longest integration step (s): a longer sample interval is split into equal sub-steps,
#: the current linear between the samples. The same as the estimator's
#: ``bms_node.estimation.kernel.MAX_SUBSTEP_S``, so open loop and filter step alike.
MAX_SUBSTEP_S = 1.0


class Substeps(NamedTuple):
    """Sub-steps of a sample series: length ``h_s`` (s), current at their start and end
    (A), the sample interval each belongs to, and the index of the last sub-step of each
    interval (the one that ends on sample k + 1)."""

    h_s: np.ndarray
    i0_a: np.ndarray
    i1_a: np.ndarray
    interval: np.ndarray
    ends: np.ndarray


def substeps(time_s: np.ndarray, current_a: np.ndarray,
             max_step_s: float = MAX_SUBSTEP_S) -> Substeps:
    """Split every interval ``t_k → t_{k+1}`` into ``ceil(Δt/max_step_s)`` equal sub-steps
    with the current interpolated linearly from ``I_k`` to ``I_{k+1}`` (one sub-step, the
    samples themselves, where Δt <= ``max_step_s``)."""
    time_s, current_a = np.asarray(time_s, float), np.asarray(current_a, float)
    dt = np.diff(time_s)
    count = np.maximum(1, np.ceil(dt / max_step_s - 1e-9).astype(int))
    interval = np.repeat(np.arange(len(dt)), count)
    ends = np.cumsum(count) - 1
    position = np.arange(len(interval)) - np.repeat(ends + 1 - count, count)
    n = count[interval]
    start, stop = current_a[:-1][interval], current_a[1:][interval]
    i0 = start + (stop - start) * position / n
    i1 = np.where(position + 1 == n, stop, start + (stop - start) * (position + 1) / n)
    return Substeps((dt / count)[interval], i0, i1, interval, ends)


def heun_coefficients(steps: Substeps, rp_ohm: np.ndarray, cp_f: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(alpha, beta) of the improved-Euler step ``Up ← alpha·Up + beta`` per sub-step
    (Eqs. 8–10), Rp and Cp (per sample) held at their value at the interval's start."""
    rp, cp = np.asarray(rp_ohm, float)[steps.interval], np.asarray(cp_f, float)[steps.interval]
    a = steps.h_s / (cp * rp)
    b = steps.h_s / cp
    alpha = 1.0 - a + 0.5 * a * a
    beta = 0.5 * b * (steps.i0_a + steps.i1_a) - 0.5 * a * b * steps.i0_a
    return alpha, beta


class Simulation(NamedTuple):
    """Per-sample model outputs: terminal voltage (V), Up (V), wp, SOC (fraction)."""

    voltage_v: np.ndarray
    up_v: np.ndarray
    wp: np.ndarray
    soc: np.ndarray


def wp_series(cell: CellParams, time_s: np.ndarray, current_a: np.ndarray,
              wp0: float = 0.0) -> np.ndarray:
    """wp at every sample from the Eq. 6 tracker (sample k fed with dt = t_k − t_{k−1};
    sample 0 with the first interval)."""
    time_s, current_a = np.asarray(time_s, float), np.asarray(current_a, float)
    dt = np.diff(time_s, prepend=time_s[0] - (time_s[1] - time_s[0] if len(time_s) > 1 else 0.1))
    tracker = WpTracker(cell.wp_law, cell.capacity_ah, wp0)
    update = tracker.update
    return np.array([update(i, d) for i, d in zip(current_a.tolist(), dt.tolist(), strict=True)])


def coulomb_count(cell: CellParams, time_s: np.ndarray, current_a: np.ndarray,
                  soc0: float) -> np.ndarray:
    """SOC by trapezoidal ampere-hour counting (the Heun SOC update), unclamped."""
    time_s, current_a = np.asarray(time_s, float), np.asarray(current_a, float)
    charge = 0.5 * (current_a[1:] + current_a[:-1]) * np.diff(time_s)
    steps = cell.coulombic_efficiency * charge / cell.capacity_c
    return soc0 + np.concatenate(([0.0], np.cumsum(steps)))


def simulate_voltage_given_soc(cell: CellParams, time_s: np.ndarray, current_a: np.ndarray,
                               soc: np.ndarray, model: str = "dpr",
                               up0_v: float = 0.0) -> Simulation:
    """Terminal voltage driven open-loop with a given SOC series (e.g. the true SOC).

    Up follows the improved-Euler step with Rp(SOC_k, I_k, wp_k), Cp(SOC_k), in sub-steps of
    at most :data:`MAX_SUBSTEP_S` (:func:`substeps`: irregular or sparse sampling such as a
    long rest logged as two samples integrates as the estimator does); the voltage at
    sample k is ``Uocv(SOC_k) + I_k·Rb(SOC_k) + Up_k`` (+ the cell's slow branch, if it has
    one, from 0). ``model="thevenin"`` sets wp ≡ 0.
    """
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r} (use one of {', '.join(MODELS)})")
    time_s, current_a = np.asarray(time_s, float), np.asarray(current_a, float)
    soc = np.asarray(soc, float)
    wp = (wp_series(cell, time_s, current_a) if model == "dpr"
          else np.zeros(len(time_s)))
    rp_ohm = dpr.polarization_resistance(cell, soc, current_a, wp)
    cp_f = lookup.cp(cell, soc)
    steps = substeps(time_s, current_a)
    # Heun for Up is linear in Up: Up ← alpha·Up + beta per sub-step (Eqs. 8–10).
    alpha, beta = heun_coefficients(steps, rp_ohm, cp_f)
    path = np.empty(len(alpha))
    value = float(up0_v)
    for k, (al, be) in enumerate(zip(alpha.tolist(), beta.tolist(), strict=True)):
        value = al * value + be
        path[k] = value
    up = np.concatenate(([float(up0_v)], path[steps.ends]))
    voltage = dpr.output_voltage(cell, soc, up, current_a)
    if cell.slow_branch is not None:
        voltage = voltage + slow.voltage(cell.slow_branch, time_s, current_a)
    return Simulation(voltage, up, wp, soc)


def simulate_voltage(cell: CellParams, time_s: np.ndarray, current_a: np.ndarray,
                     soc0: float, model: str = "dpr", up0_v: float = 0.0) -> Simulation:
    """Open-loop model run from ``soc0``: SOC by coulomb counting, then as
    :func:`simulate_voltage_given_soc`."""
    soc = coulomb_count(cell, time_s, current_a, soc0)
    return simulate_voltage_given_soc(cell, time_s, current_a, soc, model, up0_v)
