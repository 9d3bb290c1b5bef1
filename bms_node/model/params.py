"""Cell parameters of the DPR model (pure data, SI units; current positive = charge)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from bms_node.model.temperature import TemperatureAxis


@dataclass(frozen=True)
class WpLaw:
    """The Eq. 6 rate law of the polarization weight ``wp`` (I, e30 in C-rate, dI/dt in C/s).

    ``rise_poly`` holds ``(a, b, c)`` of ``dwp/dt = a·I² + b·I + c`` [1/s]; the two fall rates
    are negative [1/s]; ``window_s`` is the length of the e30 window (Eq. 5).
    """

    window_s: float = 30.0
    e30_threshold_c: float = 0.5
    didt_hold_c_per_s: float = 0.3
    didt_fall_c_per_s: float = 0.4
    rise_poly: tuple[float, float, float] = (2.06e-4, 2.46e-5, 5.99e-4)
    fall_step_per_s: float = -0.1
    fall_fluct_per_s: float = -0.2


@dataclass(frozen=True)
class Limits:
    """Operating limits: voltages (V) and currents (A, discharge negative)."""

    voltage_min_v: float
    voltage_max_v: float
    current_min_a: float
    current_max_a: float


@dataclass(frozen=True)
class SlowBranch:
    """A slow RC branch: resistance ``r_ohm`` (Ω, > 0) and time constant ``tau_s`` (s, > 0);
    under a steady current I its voltage settles at r·I (charge > 0 raises it)."""

    r_ohm: float
    tau_s: float


@dataclass(frozen=True)
class ModelError:
    """The model's voltage error on the cell, as identified (``model_error`` of a cell file).

    The residual measured − modelled voltage (the DPR model on the midline OCV with the true
    SOC, as the estimators run it) split into a slow part (its moving average over
    ``window_s``: what a voltage-bias state carries) and a fast part (the rest).

    :param bias_std_v: RMS of the slow part (V) per band: rows the SOC bands between
        ``soc_edges`` (fractions), columns the bands of the effective current between
        ``current_edges_c`` (C-rate of |I| low-passed over ``current_tau_s``; the last band
        open-ended): :func:`bms_node.model.error.effective_current_c`.
    :param bias_tau_s: how long the slow part persists (s) and
    :param bias_soc_length: over how much charge throughput (a fraction of capacity): its
        correlation between two samples is exp(−Δt/``bias_tau_s`` − ΔQ/``bias_soc_length``).
    :param current_tau_s: the same about its mean (s): how long its excursions last.
    :param voltage_std_v: RMS of the fast part (V).
    :param window_s: the moving-average window that splits slow from fast (s).
    :param scored: where it was measured: one ``"kind source (out of sample|in sample)"``
        line per recording.
    """

    bias_std_v: np.ndarray
    soc_edges: np.ndarray
    current_edges_c: np.ndarray
    bias_tau_s: float
    bias_soc_length: float
    current_tau_s: float
    voltage_std_v: float
    window_s: float
    scored: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("bias_std_v", "soc_edges", "current_edges_c"):
            array = np.array(getattr(self, name), dtype=float)
            array.flags.writeable = False
            object.__setattr__(self, name, array)


@dataclass(frozen=True)
class CellParams:
    """Parameter tables of one cell type; arrays are read-only.

    Every table is indexed by ``soc_axis`` (fractions, strictly increasing); ``rpc_ohm`` has
    one row per entry of ``rpc_current_axis_a`` (A, strictly increasing, no zero, both signs).
    ``rb_step_ratio``: on the cell the file was identified on, the voltage step over one
    sample at a current step divided by Rb·ΔI (:mod:`bms_node.estimation.ohmic`).
    ``ocv_hysteresis_v``: half the gap between the charge and the discharge OCV branch (V,
    >= 0; a number or one value per ``soc_axis`` point); ``ocv_v`` is the midline. The
    estimators do not model hysteresis: it says how far the cell's rested voltage can sit
    from ``ocv_v``. ``slow_branch``: an optional slow RC branch (diffusion) in series, driven
    by the measured current alone (:mod:`bms_node.model.slow`); None: the paper's model.
    ``model_error``: the identified voltage error (:class:`ModelError`); None: not measured
    (the estimator configuration's own noise figures apply). ``temperature``: the
    parameters over temperature (:class:`~bms_node.model.temperature.TemperatureAxis`,
    factors on these tables, which are at its ``reference_c``); None: one temperature.
    """

    name: str
    source: str
    capacity_ah: float
    coulombic_efficiency: float
    limits: Limits
    soc_axis: np.ndarray
    ocv_v: np.ndarray
    rb_ohm: np.ndarray
    rpt_ohm: np.ndarray
    cp_f: np.ndarray
    rpc_current_axis_a: np.ndarray
    rpc_ohm: np.ndarray
    wp_law: WpLaw = WpLaw()
    rb_step_ratio: float = 1.0
    ocv_hysteresis_v: float | np.ndarray = 0.0
    slow_branch: SlowBranch | None = None
    model_error: ModelError | None = None
    temperature: TemperatureAxis | None = None

    def __post_init__(self) -> None:
        if np.ndim(self.ocv_hysteresis_v):
            hysteresis = np.array(self.ocv_hysteresis_v, dtype=float)
            hysteresis.flags.writeable = False
            object.__setattr__(self, "ocv_hysteresis_v", hysteresis)
        for name in ("soc_axis", "ocv_v", "rb_ohm", "rpt_ohm", "cp_f",
                     "rpc_current_axis_a", "rpc_ohm"):
            array = np.array(getattr(self, name), dtype=float)
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @property
    def capacity_c(self) -> float:
        """Capacity in coulombs (A·s)."""
        return self.capacity_ah * 3600.0
