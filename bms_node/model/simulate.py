"""Open-loop simulation of the DPR and Thevenin models over a current series."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bms_node.model import dpr, lookup
from bms_node.model.params import CellParams
from bms_node.model.wp import WpTracker

MODELS = ("dpr", "thevenin")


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

    Up follows the improved-Euler step with Rp(SOC_k, I_k, wp_k), Cp(SOC_k); the voltage at
    sample k is ``Uocv(SOC_k) + I_k·Rb(SOC_k) + Up_k``. ``model="thevenin"`` sets wp ≡ 0.
    """
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r} (use one of {', '.join(MODELS)})")
    time_s, current_a = np.asarray(time_s, float), np.asarray(current_a, float)
    soc = np.asarray(soc, float)
    wp = (wp_series(cell, time_s, current_a) if model == "dpr"
          else np.zeros(len(time_s)))
    rp_ohm = dpr.polarization_resistance(cell, soc, current_a, wp)
    cp_f = lookup.cp(cell, soc)
    dt = np.diff(time_s)
    # Heun for Up is linear in Up: Up_{k+1} = alpha_k·Up_k + beta_k (Eqs. 8–10).
    a = dt / (cp_f[:-1] * rp_ohm[:-1])
    b = dt / cp_f[:-1]
    alpha = 1.0 - a + 0.5 * a * a
    beta = 0.5 * b * (current_a[:-1] + current_a[1:]) - 0.5 * a * b * current_a[:-1]
    up = np.empty(len(time_s))
    value = float(up0_v)
    up[0] = value
    for k, (al, be) in enumerate(zip(alpha.tolist(), beta.tolist(), strict=True), start=1):
        value = al * value + be
        up[k] = value
    voltage = dpr.output_voltage(cell, soc, up, current_a)
    return Simulation(voltage, up, wp, soc)


def simulate_voltage(cell: CellParams, time_s: np.ndarray, current_a: np.ndarray,
                     soc0: float, model: str = "dpr", up0_v: float = 0.0) -> Simulation:
    """Open-loop model run from ``soc0``: SOC by coulomb counting, then as
    :func:`simulate_voltage_given_soc`."""
    soc = coulomb_count(cell, time_s, current_a, soc0)
    return simulate_voltage_given_soc(cell, time_s, current_a, soc, model, up0_v)
