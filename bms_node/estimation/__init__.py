"""SOC estimation: EKF and EKPF over the DPR/Thevenin model, configured by name.

The daemon's entry point::

    estimator = make_estimator("ekpf-dpr", cell)
    estimate = estimator.step(current_a, voltage_v, dt_s)
"""

from __future__ import annotations

from pathlib import Path

from bms_node.estimation.config import (
    EstimatorConfig,
    EstimatorConfigError,
    ParticleConfig,
    available_configs,
    config_from_dict,
    load_config,
)
from bms_node.estimation.estimator import Estimate, Estimator
from bms_node.model.params import CellParams

__all__ = [
    "Estimate", "Estimator", "EstimatorConfig", "EstimatorConfigError", "ParticleConfig",
    "available_configs", "config_from_dict", "load_config", "make_estimator",
]


def make_estimator(config: str | Path | EstimatorConfig, cell: CellParams,
                   soc0: float | None = None, seed: int | None = None) -> Estimator:
    """Build an estimator from a configuration name (``ekf-thevenin``, ``ekf-dpr``,
    ``ekpf-dpr``), a YAML path, or a loaded :class:`EstimatorConfig`.

    :param soc0: initial SOC (fraction); default: the configuration's ``initial.soc``.
    :param seed: RNG seed for the particle filter; default: the configuration's ``seed``.
    """
    if not isinstance(config, EstimatorConfig):
        config = load_config(config)
    return Estimator(config, cell, soc0=soc0, seed=seed)
