"""bms-node: battery state-of-charge estimation (DPR model + EKPF) as a SocketCAN service.

The Python API (imported on first use, so ``import bms_node`` stays light)::

    from bms_node import Recording, load_cell, make_estimator, resources, run

    cell = load_cell(resources.cell_path("lfp-8ah"))
    trace = run(make_estimator("ekpf-dpr", cell, soc0=0.5),
                Recording(time_s=t, current_a=i, voltage_v=v))  # s, A (+ charge), V
    trace.soc, trace.soc_std                                   # fractions, per sample
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_API = {
    "load_cell": "bms_node.model.cell",
    "make_estimator": "bms_node.estimation",
    "available_configs": "bms_node.estimation",
    "Estimate": "bms_node.estimation",
    "Recording": "bms_node.recording",
    "read_csv": "bms_node.recording",
    "run": "bms_node.evaluation.run",
    "Trace": "bms_node.evaluation.run",
}
__all__ = ["__version__", "resources", *_API]


def __getattr__(name: str) -> Any:
    """The API names of ``_API``, imported from their modules when first asked for."""
    if name in _API:
        return getattr(importlib.import_module(_API[name]), name)
    if name == "resources":
        return importlib.import_module("bms_node.resources")
    raise AttributeError(f"module 'bms_node' has no attribute {name!r}")
