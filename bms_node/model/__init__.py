"""The battery model: cell parameters, table lookups, DPR/Thevenin equations, wp law.

Pure numpy; file I/O only in :mod:`bms_node.model.cell` (YAML cell files).
"""

from bms_node.model.cell import CellFileError, dump_cell, load_cell, to_dict
from bms_node.model.params import CellParams, Limits, SlowBranch, WpLaw
from bms_node.model.simulate import (
    Simulation,
    coulomb_count,
    simulate_voltage,
    simulate_voltage_given_soc,
    wp_series,
)
from bms_node.model.wp import WpTracker, wp_rate_per_s

__all__ = [
    "CellFileError", "CellParams", "Limits", "Simulation", "SlowBranch", "WpLaw", "WpTracker",
    "coulomb_count", "dump_cell", "load_cell", "simulate_voltage",
    "simulate_voltage_given_soc", "to_dict", "wp_rate_per_s", "wp_series",
]
