"""Open-loop simulation on irregular and sparse sampling: sub-steps of at most
MAX_SUBSTEP_S (the estimator's), so the result does not depend on how densely the same
current was logged."""

from pathlib import Path

import numpy as np
import pytest

from bms_node.estimation import kernel
from bms_node.model import load_cell, simulate_voltage_given_soc
from bms_node.model.simulate import MAX_SUBSTEP_S, substeps

CELL = load_cell(Path(__file__).parents[2] / "config" / "cells" / "lfp-8ah.yaml")


def schedule(t: np.ndarray) -> np.ndarray:
    """Piecewise-linear current (A): 600 s at -16 A, a 300 s rest, 300 s at +8 A (5 s
    ramps, so that every grid below has the corners as samples)."""
    return np.interp(t, [0, 5, 600, 605, 900, 905, 1200], [0, -16, -16, 0, 0, 8, 8])


def voltages(time_s: np.ndarray, model: str = "thevenin") -> np.ndarray:
    current = schedule(time_s)
    soc = 0.6 + np.concatenate(([0.0], np.cumsum(0.5 * (current[1:] + current[:-1])
                                                 * np.diff(time_s)))) / CELL.capacity_c
    return simulate_voltage_given_soc(CELL, time_s, current, soc, model).voltage_v


DENSE = np.round(np.arange(0.0, 1200.05, 0.1), 6)


@pytest.fixture(scope="module")
def dense():
    return {model: voltages(DENSE, model) for model in ("thevenin", "dpr")}


def test_the_substep_is_the_estimators():
    assert MAX_SUBSTEP_S == kernel.MAX_SUBSTEP_S


@pytest.mark.parametrize("model", ["thevenin", "dpr"])
@pytest.mark.parametrize("name", ["5 s", "1 s ± 1 %", "300 s rest as two samples"])
def test_sparse_sampling_matches_dense(dense, name, model):
    """Thevenin within 1 mV of the 0.1 s run; DPR within 15 mV, because its wp law is fed
    once per sample as in the estimator (e30 window and dI/dt see a 5 s ramp or a 300 s
    interval differently: 5-14 mV). One Heun step over the 300 s rest was off by volts."""
    if name == "5 s":
        t = np.arange(0.0, 1201.0, 5.0)
    elif name == "1 s ± 1 %":
        t = np.concatenate(([0.0], np.cumsum(np.random.default_rng(2).uniform(0.99, 1.01,
                                                                               1180))))
    else:  # 1 s samples, but the rest is logged only at its start and its end
        t = np.concatenate((np.arange(0.0, 606.0), np.arange(900.0, 1201.0)))
    error = np.abs(voltages(t, model) - np.interp(t, DENSE, dense[model]))
    assert np.max(error) < (15e-3 if model == "dpr" else 1e-3), (name, np.max(error))


def test_substeps_split_long_intervals_and_interpolate_the_current():
    steps = substeps(np.array([0.0, 0.5, 3.5]), np.array([0.0, 1.0, 4.0]))
    np.testing.assert_allclose(steps.h_s, [0.5, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(steps.i0_a, [0.0, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(steps.i1_a, [1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(steps.ends, [0, 3])
