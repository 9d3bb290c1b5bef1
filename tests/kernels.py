"""The filter kernel for a named estimator configuration, as the node and the daemon take it."""

from __future__ import annotations

from pathlib import Path

from bms_node.estimation import EstimatorConfig, load_config
from bms_node.estimation.kernel import PackEstimator
from bms_node.model.params import CellParams


def kernel(config: str | Path | EstimatorConfig, cell: CellParams, cells: int = 1,
           **kwargs) -> PackEstimator:
    """The kernel of ``config`` (a name, a YAML path or a loaded configuration) for
    ``cells`` cells (one by default); ``kwargs`` as :class:`PackEstimator` takes them."""
    if not isinstance(config, EstimatorConfig):
        config = load_config(config)
    return PackEstimator(config, cell, cells, **kwargs)
