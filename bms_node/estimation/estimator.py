"""Single-cell SOC estimator: the filter kernel (:mod:`.kernel`) for one cell.

:class:`Estimator` is fed one measurement at a time (current in A, charge > 0; voltage in V;
``dt_s`` from the measurement's own time base) and returns an :class:`Estimate`, the
kernel's per-cell output of its one cell as numbers. Everything the filter does (EKF or
EKPF, DPR or Thevenin, rest checks, ohmic tracking, snapshots) is the kernel's, a pack of
C = 1 with the cell file's own capacity and resistance. No clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bms_node.estimation.config import EstimatorConfig
from bms_node.estimation.kernel import PackEstimate, PackEstimator, check_inputs
from bms_node.estimation.power import FilterView
from bms_node.estimation.rest import RestVerdict
from bms_node.model.params import CellParams


@dataclass(frozen=True)
class Estimate:
    """Filter output after one sample.

    :param soc: state of charge, fraction in [0, 1] (weighted mean over particles).
    :param soc_std: 1σ SOC uncertainty (mixture: particle covariances plus spread).
    :param up_v: polarization voltage Up in V.
    :param wp: DPR polarization weight in [0, 1] (0 for Thevenin).
    :param rp_ohm: polarization resistance used in the step, Ω.
    :param voltage_pred_v: predicted terminal voltage before the correction, V.
    :param innovation_v: measured minus predicted voltage, V (NaN after ``predict_only``).
    :param model_mismatch_v: how far the voltage bias estimate lies beyond what the model
        allows for, V (see :class:`.PackEstimate`); when > 0, ``soc_std`` includes the
        SOC shift it could hide.
    :param rb_scale: factor on the cell file's Rb from online ohmic tracking (1 without).
    :param rest: the rest check made before this sample's update (None: none was due);
        its outcome ``restart`` has restarted the SOC on its ``soc_band``, ``narrow`` has
        conditioned it on that band (:func:`.kernel.act_on_rest`).
    :param capacity_ah: the cell's capacity the step used, A·h (learned with
        ``capacity_learning``, else the cell file's).
    :param capacity_std_ah: its 1σ, A·h (None: not learned).
    """

    soc: float
    soc_std: float
    up_v: float
    wp: float
    rp_ohm: float
    voltage_pred_v: float
    innovation_v: float
    model_mismatch_v: float = 0.0
    rb_scale: float = 1.0
    rest: RestVerdict | None = None
    capacity_ah: float | None = None
    capacity_std_ah: float | None = None


def cell_estimate(e: PackEstimate) -> Estimate:
    """The :class:`Estimate` of a one-cell :class:`.PackEstimate`."""
    return Estimate(
        soc=e.soc.item(), soc_std=e.soc_std.item(), up_v=e.up_v.item(), wp=e.wp,
        rp_ohm=e.rp_ohm.item(), voltage_pred_v=e.voltage_pred_v.item(),
        innovation_v=e.innovation_v.item(), model_mismatch_v=e.model_mismatch_v.item(),
        rb_scale=e.rb_scale.item(), rest=None if e.rest is None else e.rest.cell(0),
        capacity_ah=None if e.capacity_ah is None else e.capacity_ah.item(),
        capacity_std_ah=None if e.capacity_std_ah is None else e.capacity_std_ah.item())


class Estimator:
    """EKF/EKPF over the DPR or Thevenin model of one cell (see module docstring).

    :param soc0: initial SOC (fraction); default: the configuration's ``initial.soc``.
    :param seed: RNG seed of the particle filter; default: the configuration's ``seed``.
    """

    def __init__(self, config: EstimatorConfig, cell: CellParams, soc0: float | None = None,
                 seed: int | None = None) -> None:
        start = config.soc0 if soc0 is None else soc0
        if not 0.0 <= start <= 1.0:
            raise ValueError(f"initial SOC {start!r} outside [0, 1]")
        self._kernel = PackEstimator(config, cell, 1, soc0=start, seed=seed)
        self.config, self.cell = self._kernel.config, cell  # the configuration it runs
        self.last: Estimate | None = None

    @property
    def particle_count(self) -> int:
        """Number of particles (1 for the EKF)."""
        return self._kernel.particle_count

    @property
    def resample_count(self) -> int:
        """How many times the particle cloud was resampled."""
        return self._kernel.resample_count

    def step(self, current_a: float, voltage_v: float, dt_s: float,
             temperature_c: float | None = None) -> Estimate:
        """Time update over ``dt_s`` to this sample, then correct with its voltage (after
        the rest check, if one is due); ``temperature_c``: the cell's (°C; None: as at the
        last step), used where the cell file has a temperature axis."""
        current_a, dt_s = check_inputs(current_a, dt_s)
        voltage_v = float(voltage_v)
        if not math.isfinite(voltage_v):
            raise ValueError(f"voltage_v must be finite, got {voltage_v!r}")
        self.last = cell_estimate(self._kernel.correct(current_a, np.array([voltage_v]), dt_s,
                                                       temperatures_c=temperature_c))
        return self.last

    def predict_only(self, current_a: float, dt_s: float,
                     temperature_c: float | None = None) -> Estimate:
        """Time update without a measurement (stale or invalid voltage): σ grows."""
        self.last = cell_estimate(self._kernel.predict_only(current_a, dt_s, temperature_c))
        return self.last

    def init_from_voltage(self, voltage_v: float) -> Estimate:
        """Restart knowing only that the next :meth:`step` brings this voltage (V); see
        :meth:`.PackEstimator.init_from_voltage`."""
        voltage_v = float(voltage_v)
        if not math.isfinite(voltage_v):
            raise ValueError(f"voltage_v must be finite, got {voltage_v!r}")
        self.last = cell_estimate(self._kernel.init_from_voltage([voltage_v]))
        return self.last

    def widen_soc(self, extra_std: float) -> None:
        """Widen the SOC by ``extra_std`` (1σ, SOC fraction; see
        :meth:`.PackEstimator.widen_soc`)."""
        self._kernel.widen_soc(extra_std)

    def restrict_soc(self, soc_low: float, soc_high: float) -> None:
        """Restart the SOC uniform on [``soc_low``, ``soc_high``] (fractions; see
        :meth:`.PackEstimator.restrict_soc`)."""
        self._kernel.restrict_soc(float(soc_low), float(soc_high))

    def power_view(self) -> FilterView:
        """The state the state of power predicts from (:meth:`.PackEstimator.power_view`)."""
        return self._kernel.power_view()

    def snapshot(self) -> dict[str, Any]:
        """JSON-serializable state that :meth:`restore` resumes exactly."""
        return self._kernel.snapshot()

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Resume from :meth:`snapshot` output; raises ValueError (state unchanged) if the
        snapshot does not fit this estimator or is malformed."""
        self._kernel.restore(snapshot)
