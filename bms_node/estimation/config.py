"""Estimator configurations (``config/estimators/<name>.yaml``): schema and validation.

Every error names the file and the key. A configuration is referred to by name (a file in
``config/estimators/``) or by path.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bms_node import resources
from bms_node.estimation.capacity import CapacitySettings
from bms_node.estimation.ohmic import OhmicSettings
from bms_node.estimation.power import (
    CONFIDENCE_BOUNDS,
    HORIZON_BOUNDS_S,
    MAX_HORIZONS,
    PowerSettings,
)
from bms_node.estimation.rest import RestSettings
from bms_node.yamlfile import KeyChecker, YamlFileError, read_yaml, short

FORMAT_VERSION = 1
FILTERS = ("ekf", "ekpf")
MODELS = ("dpr", "thevenin")
NOISE_SOURCES = ("cell", "config")
#: Research switches no shipped configuration used (the paper's Eq. 21 weighting, tempering,
#: proposal sampling): a file that still sets one is refused naming it
REMOVED_PARTICLE_KEYS = ("weighting", "likelihood_std_v", "proposal_scale", "likelihood_tau_s")
SPLIT_PASSES = 8
#: Largest estimator configuration read (bytes); the shipped ones are 3-4 kB.
MAX_CONFIG_BYTES = 1 << 20


class EstimatorConfigError(ValueError):
    """An estimator configuration is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class ParticleConfig:
    """EKPF settings.

    Each particle is an EKF kept at its own posterior mean; its weight is the previous one
    times its predictive likelihood N(y; ŷ⁻, S) (the full EKPF weight with the EKF mean as
    the proposal).

    :param count: number of particles M.
    :param resample_threshold: resample (systematic) when N_eff < threshold·M.
    :param initial_spread: share of the initial variance (SOC and Up) held by the spread of
        the cloud; the rest is each particle's own covariance (mixture variance = initial).
    :param shared_impedance: Rb, Rp and Cp of every particle at the cloud's mean SOC (as a
        single EKF has them at its estimate), so particles differ only in OCV(SOC): a cell
        file's SOC-dependent impedance (fitted to 30 s pulses) then cannot pick particles
        on a flat OCV by how well it happens to fit a drive's dynamics (with one particle
        nothing changes: the EKF).
    :param initial_uniform: share of the particles placed evenly over SOC [0, 1] at a
        start instead of around the start SOC: a configured or resumed start can be wrong
        by anything, and a cloud that does not reach the true SOC cannot find it.
    """

    count: int
    resample_threshold: float
    initial_spread: float
    shared_impedance: bool = False
    initial_uniform: float = 0.0


@dataclass(frozen=True)
class EstimatorConfig:
    """One estimator: filter kind, model, noise and initial state (SI units).

    Process noise per second: SOC variance ``soc_var_per_s`` plus ``soc_var_per_as`` per
    ampere of |I| (current-sensor offset and gain, capacity error), Up variance
    ``up_var_v2_per_s``; the output bias b (slow model error, see
    :mod:`bms_node.estimation.gaussian`) is Gauss–Markov with stationary σ ``bias_std_v``,
    decorrelating with time (``bias_tau_s``) and with charge throughput (over
    ``bias_soc_length`` of SOC: table errors differ from one SOC to another); σ 0 turns it
    off (the paper's two-state filter). With ``bias_adapt_tau_s`` > 0 the bias also gets
    the innovation power the filter did not expect (smoothed e² − S over that time,
    covariance matching), so a persistent model error moves the bias, not SOC. Each
    current change ΔI adds (``bias_step_ohm``·ΔI)² to the bias variance: the slow
    polarization a one-RC model cannot follow after a step (capped at (2·``bias_std_v``)²).
    The bias σ never drops below ``bias_floor_std_v`` (e.g. LFP hysteresis): the voltage
    can never pin SOC tighter than that error allows. A bias estimate beyond
    ``mismatch_bias_sigma`` stationary σ (``bias_std_v``) is more model error than the
    model allows for (an aged cell, a wrong cell file): the estimate reports it
    (``model_mismatch_v``) and widens its SOC σ by the farthest SOC shift whose OCV change
    stays within the excess (the SOC range that voltage error leaves open); 0 turns this
    off.
    Measurement noise σ (V) per step, added in quadrature: ``voltage_std_v``
    (sensor + steady model error), ``current_ohm``·|I| (resistance error),
    ``transient_ohm``·z where z is |ΔI| summed with exponential decay ``transient_tau_s``
    (unmodelled fast dynamics after current steps), per ``correlation_time_s`` of data
    (samples closer together count as a fraction of one; 0: every sample independent, the
    paper). ``gate_sigma`` > 0 inflates R so that no innovation exceeds that many σ
    (robust update); 0 turns gating off. An update that would move SOC by more than
    ``split_soc_step`` is redone: with ``quadrature_soc_std`` set, as the exact posterior
    moments over SOC (:func:`bms_node.estimation.gaussian.quadrature_update`), which is
    also used while some SOC σ exceeds ``quadrature_soc_std``; without it (None), in
    ``SPLIT_PASSES`` relinearized passes (progressive correction).
    ``ohmic`` (section ``ohmic_tracking``, optional) scales Rb online by the measured
    voltage steps at current steps (:mod:`bms_node.estimation.ohmic`); None: the cell
    file's Rb as it is (the paper).
    ``noise_source`` ``cell``: the cell file's identified ``model_error`` replaces
    ``bias_std_v`` (by operating point), ``bias_tau_s`` and ``voltage_std_v`` where the
    file has one (:mod:`bms_node.estimation.noise`); ``config``: these constants always.
    ``rest`` (section ``rest_check``, optional) checks the estimate against the rested
    voltage at every rest (:mod:`bms_node.estimation.rest`) and restarts or narrows the
    SOC where that voltage says so; None: no rest checks (the paper).
    ``capacity`` (section ``capacity_learning``, optional, needs ``rest_check``) learns
    each cell's capacity from its rested SOC against the charge counted between rests and
    steps the SOC with it (:mod:`bms_node.estimation.capacity`); None: the cell file's.
    ``power`` (section ``state_of_power``, optional; absent: 2, 10 and 30 s at 97.5 %): the
    horizons and confidence of the current limits (:mod:`bms_node.estimation.power`).
    """

    name: str
    source: str
    filter: str
    model: str
    soc0: float
    soc0_std: float
    up0_v: float
    up0_std_v: float
    bias0_std_v: float
    rest_voltage_std_v: float
    soc_var_per_s: float
    soc_var_per_as: float
    up_var_v2_per_s: float
    bias_std_v: float
    bias_tau_s: float
    bias_soc_length: float
    bias_adapt_tau_s: float
    bias_step_ohm: float
    bias_floor_std_v: float
    mismatch_bias_sigma: float
    voltage_std_v: float
    current_ohm: float
    transient_ohm: float
    transient_tau_s: float
    gate_sigma: float
    split_soc_step: float
    seed: int
    quadrature_soc_std: float | None = None
    correlation_time_s: float = 0.0
    particles: ParticleConfig | None = None
    ohmic: OhmicSettings | None = None
    rest: RestSettings | None = None
    noise_source: str = "config"
    capacity: CapacitySettings | None = None
    power: PowerSettings = field(default_factory=PowerSettings)


SCHEMA: dict[str, tuple[str, ...]] = {
    "": ("format_version", "name", "filter", "model", "initial", "process_noise",
         "measurement_noise", "seed"),
    "initial": ("soc", "soc_std", "up_v", "up_std_v", "bias_std_v", "rest_voltage_std_v"),
    "process_noise": ("soc_var_per_s", "soc_var_per_as", "up_var_v2_per_s", "bias_std_v",
                      "bias_tau_s", "bias_soc_length", "bias_adapt_tau_s", "bias_step_ohm",
                      "bias_floor_std_v", "mismatch_bias_sigma"),
    "measurement_noise": ("voltage_std_v", "current_ohm", "transient_ohm", "transient_tau_s",
                          "gate_sigma", "split_soc_step"),
    "particles": ("count", "resample_threshold", "initial_spread"),
    "ohmic_tracking": ("min_step_v", "window_steps", "prior_steps", "scale_min", "scale_max",
                       "deadband", "max_gap_s"),
    "rest_check": ("current_c", "check_s", "voltage_tolerance_v", "relaxation_tau_s",
                   "sigmas"),
    "capacity_learning": ("prior_std", "gate_sigma", "memory_fec", "min_soc_change"),
    "state_of_power": ("horizons_s", "confidence"),
}
#: Accepted ranges of the rest_check keys (C-rate, s, V, s, σ, SOC fraction; hysteresis_soc is
#: optional, 0 = off); a rest shorter than 10 s cannot tell a rate of relaxation from the
#: sensor's noise.
REST_CHECK_BOUNDS = {"current_c": (0.001, 1.0), "check_s": (10.0, 3600.0),
                     "voltage_tolerance_v": (0.0, 0.5), "relaxation_tau_s": (1.0, 86400.0),
                     "sigmas": (1.0, 10.0), "hysteresis_soc": (0.0, 0.5)}
#: Accepted ranges of the capacity_learning keys (relative σ, σ, full equivalent cycles,
#: SOC fraction).
CAPACITY_BOUNDS = {"prior_std": (0.001, 0.5), "gate_sigma": (1.0, 100.0),
                   "memory_fec": (0.1, 1e6), "min_soc_change": (0.0, 1.0)}


class _Checker(KeyChecker):
    def __init__(self, source: str) -> None:
        super().__init__(source, EstimatorConfigError)

    def section(self, data: Any, key: str, optional: tuple[str, ...] = ()) -> Mapping:
        """The section ``key`` with the keys :data:`SCHEMA` lists for it."""
        return self.mapping(data, key, SCHEMA[key], optional)

    def number(self, data: Mapping, section: str, name: str, low: float = 0.0,
               high: float = float("inf"), low_open: bool = False) -> float:
        key = f"{section}.{name}" if section else name
        value = data[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"expected a number, got {type(value).__name__} "
                                 f"{short(value)}")
        value = float(value)
        finite = math.isfinite(value)  # 1e400 reads as inf
        if not finite or not (low < value if low_open else low <= value) or value > high:
            bound = f"{'(' if low_open else '['}{low}, {high}]"
            raise self.fail(key, f"{value!r} outside {bound}"
                                 + ("" if finite else " (must be finite)"))
        return value

    def choice(self, data: Mapping, name: str, allowed: tuple[str, ...], key: str) -> str:
        value = data[name]
        if value not in allowed:
            raise self.fail(key, f"expected one of {', '.join(allowed)}, got {short(value)}")
        return value

    def integer(self, data: Mapping, name: str, key: str, low: int) -> int:
        value = data[name]
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise self.fail(key, f"expected an integer >= {low}, got {short(value)}")
        return value


def config_from_dict(data: Any, source: str = "<memory>") -> EstimatorConfig:
    """Validate a parsed configuration; ``source`` names the file in errors."""
    c = _Checker(source)
    top = c.section(data, "", optional=("particles", "description", "ohmic_tracking",
                                        "rest_check", "noise_source",
                                        "capacity_learning", "state_of_power"))
    if top["format_version"] != FORMAT_VERSION or isinstance(top["format_version"], bool):
        raise c.fail("format_version",
                     f"expected {FORMAT_VERSION}, got {short(top['format_version'])}")
    if not isinstance(top["name"], str):
        raise c.fail("name", "expected a string")
    kind = c.choice(top, "filter", FILTERS, "filter")
    model = c.choice(top, "model", MODELS, "model")
    init = c.section(top["initial"], "initial")
    proc = c.section(top["process_noise"], "process_noise")
    meas = c.section(top["measurement_noise"], "measurement_noise",
                     optional=("quadrature_soc_std", "correlation_time_s"))
    particles = None
    if kind == "ekpf":
        if "particles" not in top:
            raise c.fail("particles", "missing (required for filter: ekpf)")
        removed = [k for k in REMOVED_PARTICLE_KEYS
                   if isinstance(top["particles"], Mapping) and k in top["particles"]]
        if removed:
            raise c.fail(f"particles.{removed[0]}", "removed: every particle keeps its EKF "
                         "mean and is weighted by its full predictive likelihood; delete the key")
        part = c.section(top["particles"], "particles",
                         optional=("shared_impedance", "initial_uniform"))
        shared = part.get("shared_impedance", False)
        if not isinstance(shared, bool):
            raise c.fail("particles.shared_impedance",
                         f"expected true or false, got {short(shared)}")
        particles = ParticleConfig(
            count=c.integer(part, "count", "particles.count", 1),
            resample_threshold=c.number(part, "particles", "resample_threshold", high=1.0),
            initial_spread=c.number(part, "particles", "initial_spread", high=0.99),
            shared_impedance=shared,
            initial_uniform=(c.number(part, "particles", "initial_uniform", high=1.0)
                             if "initial_uniform" in part else 0.0),
        )
    elif "particles" in top:
        raise c.fail("particles", "only allowed with filter: ekpf")
    ohmic = None
    if top.get("ohmic_tracking") is not None:
        sec = c.section(top["ohmic_tracking"], "ohmic_tracking")
        key = "ohmic_tracking"
        ohmic = OhmicSettings(
            min_step_v=c.number(sec, key, "min_step_v", low_open=True, high=1.0),
            window_steps=c.number(sec, key, "window_steps", low=1.0, low_open=True),
            prior_steps=c.number(sec, key, "prior_steps", low_open=True),
            scale_min=c.number(sec, key, "scale_min", low_open=True, high=1.0),
            scale_max=c.number(sec, key, "scale_max", low=1.0, high=10.0),
            deadband=c.number(sec, key, "deadband", high=0.5),
            max_gap_s=c.number(sec, key, "max_gap_s", low_open=True),
        )
    rest = None
    if top.get("rest_check") is not None:
        sec = c.section(top["rest_check"], "rest_check", optional=("hysteresis_soc",))
        rest = RestSettings(**{key: c.number(sec, "rest_check", key, low=lo, high=hi)
                               for key, (lo, hi) in REST_CHECK_BOUNDS.items() if key in sec})
    capacity = None
    if top.get("capacity_learning") is not None:
        if rest is None:
            raise c.fail("capacity_learning", "needs rest_check (its anchors are the rests)")
        sec = c.section(top["capacity_learning"], "capacity_learning")
        capacity = CapacitySettings(**{key: c.number(sec, "capacity_learning", key, low=lo,
                                                     high=hi)
                                       for key, (lo, hi) in CAPACITY_BOUNDS.items()})
    return EstimatorConfig(
        power=_power(c, top["state_of_power"]) if "state_of_power" in top else PowerSettings(),
        name=top["name"], source=source, filter=kind, model=model,
        soc0=c.number(init, "initial", "soc", high=1.0),
        soc0_std=c.number(init, "initial", "soc_std", low_open=True, high=1.0),
        up0_v=c.number(init, "initial", "up_v", low=-1.0, high=1.0),
        up0_std_v=c.number(init, "initial", "up_std_v", low_open=True, high=1.0),
        bias0_std_v=c.number(init, "initial", "bias_std_v", high=1.0),
        rest_voltage_std_v=c.number(init, "initial", "rest_voltage_std_v", low_open=True),
        soc_var_per_s=c.number(proc, "process_noise", "soc_var_per_s"),
        soc_var_per_as=c.number(proc, "process_noise", "soc_var_per_as"),
        up_var_v2_per_s=c.number(proc, "process_noise", "up_var_v2_per_s"),
        bias_std_v=c.number(proc, "process_noise", "bias_std_v", high=1.0),
        bias_tau_s=c.number(proc, "process_noise", "bias_tau_s", low_open=True),
        bias_soc_length=c.number(proc, "process_noise", "bias_soc_length", low_open=True),
        bias_adapt_tau_s=c.number(proc, "process_noise", "bias_adapt_tau_s"),
        bias_step_ohm=c.number(proc, "process_noise", "bias_step_ohm"),
        bias_floor_std_v=c.number(proc, "process_noise", "bias_floor_std_v", high=1.0),
        mismatch_bias_sigma=c.number(proc, "process_noise", "mismatch_bias_sigma"),
        voltage_std_v=c.number(meas, "measurement_noise", "voltage_std_v", low_open=True),
        current_ohm=c.number(meas, "measurement_noise", "current_ohm"),
        transient_ohm=c.number(meas, "measurement_noise", "transient_ohm"),
        transient_tau_s=c.number(meas, "measurement_noise", "transient_tau_s", low_open=True),
        gate_sigma=c.number(meas, "measurement_noise", "gate_sigma"),
        split_soc_step=c.number(meas, "measurement_noise", "split_soc_step", low_open=True,
                                high=1.0),
        seed=c.integer(top, "seed", "seed", 0),
        quadrature_soc_std=(c.number(meas, "measurement_noise", "quadrature_soc_std",
                                     low_open=True, high=1.0)
                            if "quadrature_soc_std" in meas else None),
        correlation_time_s=(c.number(meas, "measurement_noise", "correlation_time_s",
                                     high=3600.0)
                            if "correlation_time_s" in meas else 0.0),
        particles=particles,
        ohmic=ohmic,
        rest=rest,
        noise_source=(c.choice(top, "noise_source", NOISE_SOURCES, "noise_source")
                      if "noise_source" in top else "config"),
        capacity=capacity,
    )


def _power(c: _Checker, data: Any) -> PowerSettings:
    """The ``state_of_power`` section: 1 to :data:`MAX_HORIZONS` distinct horizons (s, in
    :data:`HORIZON_BOUNDS_S`, whole seconds: the frame carries them so) and a confidence
    in :data:`CONFIDENCE_BOUNDS`."""
    sec = c.section(data, "state_of_power")
    horizons = sec["horizons_s"]
    if not isinstance(horizons, list) or not 1 <= len(horizons) <= MAX_HORIZONS:
        raise c.fail("state_of_power.horizons_s",
                     f"expected a list of 1 to {MAX_HORIZONS} horizons (s), got {short(horizons)}")
    low, high = HORIZON_BOUNDS_S
    values = tuple(c.number({f"horizons_s[{i}]": h}, "state_of_power", f"horizons_s[{i}]",
                            low, high) for i, h in enumerate(horizons))
    if any(v != round(v) for v in values) or len(set(values)) != len(values):
        raise c.fail("state_of_power.horizons_s",
                     f"expected distinct whole seconds, got {short(horizons)}")
    return PowerSettings(horizons_s=values,
                         confidence=c.number(sec, "state_of_power", "confidence",
                                             *CONFIDENCE_BOUNDS))


def resolve_config_path(config: str | Path) -> Path:
    """A name (``ekpf-dpr``) → the shipped ``config/estimators/ekpf-dpr.yaml``; a path stays
    a path."""
    if resources.is_name(str(config), (".yaml", ".yml")):
        return resources.estimator_path(str(config))
    return Path(config)


def available_configs() -> list[str]:
    """Names of the configurations shipped in ``config/estimators/``."""
    return resources.estimator_names()


def load_config(config: str | Path) -> EstimatorConfig:
    """Load a configuration by name or path; raises :class:`EstimatorConfigError`."""
    path = resolve_config_path(config)
    try:
        data = read_yaml(path, MAX_CONFIG_BYTES, "estimator configuration")
    except YamlFileError as exc:
        known = f"; known names: {', '.join(available_configs())}" if exc.missing else ""
        raise EstimatorConfigError(f"{exc}{known}") from None
    return config_from_dict(data, str(path))
