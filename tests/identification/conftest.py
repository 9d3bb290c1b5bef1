"""Shared fixtures: a ground-truth DPR cell and data made by the estimator's own model."""

import numpy as np
import pytest

from bms_node.identification.openloop import dpr_voltage
from bms_node.model import coulomb_count, simulate_voltage_given_soc
from bms_node.model.params import CellParams, Limits, WpLaw
from bms_node.recording import Recording
from sim import profiles

AXIS = np.linspace(0.0, 1.0, 11)


@pytest.fixture(scope="session")
def true_cell() -> CellParams:
    """A DPR cell unlike the simulated one (other OCV, resistances, capacitances).

    Resistances rise 40 % towards SOC 0 and 20 % towards SOC 1; steeper than that, a 3C
    pulse's 2.5 % SOC swing spans enough change that one value per SOC point is biased by
    more than 2 % at the lowest point (the identification fits one value per point).
    """
    shape = 1 + 0.4 * np.exp(-AXIS / 0.15) + 0.2 * np.exp(-(1 - AXIS) / 0.1)
    rb = 8e-3 * shape
    rpt = 5e-3 * shape
    cp = 3000.0 + 2000.0 * np.sin(np.pi * AXIS)
    currents = np.array([-16.0, -8.0, -4.0, 4.0, 8.0, 16.0])
    rpc = np.array([12e-3 * shape * f for f in (0.8, 0.9, 1.0, 0.95, 0.85, 0.75)])
    ocv = np.array([3.00, 3.18, 3.24, 3.27, 3.29, 3.31, 3.32, 3.33, 3.35, 3.38, 3.45])
    return CellParams("truth", "test", 8.0, 1.0, Limits(2.5, 3.65, -32.0, 16.0), AXIS, ocv,
                      rb, rpt, cp, currents, rpc, WpLaw(rise_poly=(1e-4, 2e-4, 2.5e-3)))


def rise_rate(cell: CellParams, current_a: float) -> float:
    a, b, c = cell.wp_law.rise_poly
    i = current_a / cell.capacity_ah
    return (a * i + b) * i + c


def model_recording(cell: CellParams, name: str | profiles.Profile, soc0: float = 1.0
                    ) -> Recording:
    """A test profile through the DPR model: pulse tests in the transient regime (wp = 0),
    each constant-current run (segments ``cc_*``) with wp rising from 0 at the law's rate
    once the e30 window holds only the run's current, the low-rate run (``ocv_*``) at
    wp = 1."""
    p = profiles.build(name) if isinstance(name, str) else name
    soc = coulomb_count(cell, p.time_s, p.current_a, soc0)
    labels = p.segment.astype(str)
    ramps = np.char.startswith(labels, "cc_") | np.char.startswith(labels, "ocv_")
    if name == "ident-pulse" or not ramps.any():
        v = simulate_voltage_given_soc(cell, p.time_s, p.current_a, soc, "thevenin").voltage_v
    else:
        wp = np.zeros(len(p))
        for kind in ("cc_", "ocv_"):
            inside = np.concatenate(([0], np.char.startswith(labels, kind).astype(int), [0]))
            edges = np.flatnonzero(np.diff(inside))
            for start, stop in zip(edges[::2], edges[1::2], strict=True):
                t = p.time_s[start:stop] - p.time_s[start] - cell.wp_law.window_s
                rate = 1.0 if kind == "ocv_" else rise_rate(cell, p.current_a[start])
                wp[start:stop] = np.clip(rate * t, 0.0, 1.0)
        v, _ = dpr_voltage(cell, p.time_s, p.current_a, soc, wp)
    return Recording(p.time_s, p.current_a, v, soc, None, p.segment,
                     source=f"model:{name if isinstance(name, str) else 'profile'}")


@pytest.fixture(scope="session")
def model_data(true_cell):
    return {n: model_recording(true_cell, n) for n in ("ident-pulse", "ident-cc", "ident-ocv")}


@pytest.fixture(scope="session")
def make_model_recording():
    """:func:`model_recording` as a fixture."""
    return model_recording


@pytest.fixture(scope="session")
def rate_of():
    """The true rise rate (1/s) at a current (A) of a cell's wp law."""
    return rise_rate
