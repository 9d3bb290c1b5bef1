"""A small synthetic cell and a DPR-model-made run for the estimation tests (no sim)."""

from __future__ import annotations

import numpy as np

from bms_node.model import simulate_voltage
from bms_node.model.params import CellParams, Limits
from bms_node.recording import Recording


def make_cell(**overrides) -> CellParams:
    soc = np.array([0.0, 0.1, 0.3, 0.7, 0.9, 1.0])
    fields = dict(
        name="test", source="tests", capacity_ah=8.0, coulombic_efficiency=1.0,
        limits=Limits(2.5, 3.65, -32.0, 16.0), soc_axis=soc,
        ocv_v=np.array([2.9, 3.2, 3.27, 3.32, 3.36, 3.5]),
        rb_ohm=np.array([0.012, 0.010, 0.0095, 0.0095, 0.010, 0.011]),
        rpt_ohm=np.array([0.006, 0.005, 0.004, 0.004, 0.005, 0.006]),
        cp_f=np.array([2500.0, 3000.0, 4000.0, 4000.0, 3000.0, 2500.0]),
        rpc_current_axis_a=np.array([-16.0, -4.0, 4.0, 16.0]),
        rpc_ohm=np.array([[0.007] * 6, [0.009] * 6, [0.010] * 6, [0.008] * 6]),
    )
    fields.update(overrides)
    return CellParams(**fields)


def model_recording(cell: CellParams, duration_s: float = 1200.0, soc0: float = 0.2,
                    seed: int = 0) -> Recording:
    """Pulsed discharge/charge made by the estimator's own DPR model, 1 mV / 10 mA noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 0.1)
    current = np.where((t // 60) % 3 == 0, -16.0, np.where((t // 60) % 3 == 1, 8.0, 0.0))
    truth = simulate_voltage(cell, t, current, soc0, model="dpr")
    return Recording(t, current + rng.normal(0, 0.01, len(t)),
                     truth.voltage_v + rng.normal(0, 0.001, len(t)), truth.soc, truth.up_v)
