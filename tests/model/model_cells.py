"""Small synthetic cells for the model tests (independent of config/cells)."""

from __future__ import annotations

import numpy as np

from bms_node.model.params import CellParams, Limits


def make_cell(**overrides) -> CellParams:
    """A small 8 Ah cell with hand-picked tables; keyword arguments replace fields."""
    soc = np.array([0.0, 0.1, 0.5, 0.9, 1.0])
    fields = dict(
        name="test", source="tests", capacity_ah=8.0, coulombic_efficiency=1.0,
        limits=Limits(2.5, 3.65, -32.0, 16.0), soc_axis=soc,
        ocv_v=np.array([2.9, 3.2, 3.3, 3.34, 3.5]),
        rb_ohm=np.array([0.012, 0.010, 0.0095, 0.010, 0.011]),
        rpt_ohm=np.array([0.006, 0.005, 0.004, 0.005, 0.006]),
        cp_f=np.array([2500.0, 3000.0, 4000.0, 3000.0, 2500.0]),
        rpc_current_axis_a=np.array([-16.0, -4.0, 4.0, 16.0]),
        rpc_ohm=np.array([[0.007] * 5, [0.009] * 5, [0.010] * 5, [0.008] * 5]),
    )
    fields.update(overrides)
    return CellParams(**fields)
