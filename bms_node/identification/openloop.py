"""The DPR model driven open-loop with a given SOC and wp series, without a Python loop.

Same equations and step as :func:`bms_node.model.simulate_voltage_given_soc` (which runs
the Eq. 6 wp law itself); here wp is an input, which the wp-law fit needs.
"""

from __future__ import annotations

import numpy as np

from bms_node.identification.recursion import heun_rc
from bms_node.model import dpr, lookup, slow
from bms_node.model.params import CellParams


def dpr_voltage(cell: CellParams, time_s: np.ndarray, current_a: np.ndarray,
                soc: np.ndarray, wp: np.ndarray | float, up0_v: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """(terminal voltage V, Up V) per sample; Rp from Eq. 4 with the given ``wp`` (the
    voltage includes the cell's slow branch, if it has one, from 0)."""
    current_a = np.asarray(current_a, float)
    wp = np.broadcast_to(np.asarray(wp, float), current_a.shape)
    rp = dpr.polarization_resistance(cell, soc, current_a, wp)
    up = heun_rc(time_s, current_a, rp, lookup.cp(cell, soc), up0_v)
    voltage = dpr.output_voltage(cell, soc, up, current_a)
    if cell.slow_branch is not None:
        voltage = voltage + slow.voltage(cell.slow_branch, time_s, current_a)
    return voltage, up
