"""Daemon configuration: ``node.yaml`` → :class:`NodeConfig`, and which file to read.

Every error names the file and the key. Relative paths in the file are resolved against the
file's own directory, so the daemon can be started from anywhere; ``cell`` and ``dbc`` may
also name a shipped file (``lfp-8ah``, ``bms``), as ``estimator`` names a configuration.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bms_node import persistence, resources
from bms_node.calibration import GAIN_MAX, GAIN_MIN, CurrentSensor
from bms_node.yamlfile import YamlFileError, read_yaml, short


class ConfigError(ValueError):
    """The daemon configuration is wrong; the message names file and key."""


ENV_CONFIG = "BMS_NODE_CONFIG"
SYSTEM_CONFIG = Path("/etc/bms-node/node.yaml")


def find_config(flag: Path | None, environ: Mapping[str, str] = os.environ
                ) -> tuple[Path, str]:
    """The node YAML ``bms-node run`` reads and why: ``--config``, else
    ``$BMS_NODE_CONFIG``, else :data:`SYSTEM_CONFIG` if it exists, else the shipped
    default (:func:`bms_node.resources.node_yaml_path`)."""
    if flag is not None:
        return flag, "--config"
    if environ.get(ENV_CONFIG):
        return Path(environ[ENV_CONFIG]), f"${ENV_CONFIG}"
    if SYSTEM_CONFIG.exists():
        return SYSTEM_CONFIG, "system configuration"
    return resources.node_yaml_path(), "shipped default"


@dataclass(frozen=True)
class BusConfig:
    """python-can interface and channel (e.g. ``socketcan``/``vcan0``, ``virtual``/``bms``).

    ``receive_buffer_bytes`` is asked for with ``SO_RCVBUF`` on socketcan (the kernel caps
    it at ``net.core.rmem_max``); ``reopen_max_backoff_s`` bounds the wait between attempts
    to reopen the bus after an error (first 0.05 s, doubling).
    """

    interface: str = "socketcan"
    channel: str = "vcan0"
    receive_buffer_bytes: int = 1 << 20
    reopen_max_backoff_s: float = 0.5


@dataclass(frozen=True)
class TimingConfig:
    """Time base (s).

    ``sample_period_s`` is the measurement's nominal period: one alive-counter step is one
    estimator step of this length. ``stale_timeout_s`` (monotonic wall time without a valid
    sample) switches the status to input stale; ``watchdog_period_s`` is how often the
    watchdog checks and, while no samples arrive, publishes.

    ``max_pace``: measurement time may be corrected with the voltage at most this many
    times faster than wall time (time-scaled replays: ``bms-sim --time-scale``,
    ``canplayer``, the demo); over any stretch of wall time the estimator steps through at
    most ``max_pace`` × that time + ``pace_burst_s`` of measurement time. Samples beyond it
    are shed (counted as missed cycles, status input conflict, nothing published): their
    voltage is not used, but their time and charge are (a time update without a
    measurement, σ growing over it). 1.05 would suit a vehicle, where only real time is
    legitimate.

    ``power_max_age_s``: the state-of-power limits (recomputed once a second of wall time,
    :mod:`bms_node.service.sop`) are sent while they are at most this old (s since the
    state they were computed from); older ones are not sent at all.
    """

    sample_period_s: float = 0.1
    stale_timeout_s: float = 0.3
    watchdog_period_s: float = 0.1
    max_counter_jump: int = 3
    max_pace: float = 25.0
    pace_burst_s: float = 1.0
    power_max_age_s: float = 2.0


@dataclass(frozen=True)
class InputLimits:
    """Accepted range of a measurement sample; outside it the frame is rejected ("range").

    Plausibility (also "range"): from one accepted sample to the next, the voltage may move
    by at most ``voltage_step_v`` plus ``step_resistance_ohm`` × the current's change (an
    upper bound of the cell's ohmic resistance); more is a sensor or wiring fault, not a
    cell. A current step must move the voltage its way by at least ``current_step_min_ohm``
    (a lower bound of the ohmic resistance; 0 turns this check off) × |ΔI| −
    ``current_step_tolerance_v`` (voltage noise): otherwise the current reading jumped,
    not the current. Both allowances widen by ``voltage_drift_v_per_s`` per second of
    counter gap to the reference sample.
    """

    current_min_a: float = -100.0
    current_max_a: float = 100.0
    voltage_min_v: float = 2.0
    voltage_max_v: float = 4.0
    voltage_step_v: float = 0.1
    step_resistance_ohm: float = 0.02
    current_step_min_ohm: float = 0.005
    current_step_tolerance_v: float = 0.01
    voltage_drift_v_per_s: float = 0.05


@dataclass(frozen=True)
class StatusConfig:
    """SOC 1σ (fraction) below which the status is tracking (back to converging at 2×)."""

    tracking_soc_std: float = 0.02


@dataclass(frozen=True)
class PackConfig:
    """A pack of ``cells`` series cells (PACK_CellVoltage frames, one estimate per cell,
    :mod:`bms_node.service.samples`), all of the one cell file; per cell optionally a
    capacity and a resistance factor (× the file's capacity; × Rb and Rp)."""

    cells: int
    capacity_factors: tuple[float, ...] | None = None
    resistance_factors: tuple[float, ...] | None = None


MAX_PACK_CELLS = 200  # the DBC's cell signals (tools/pack-dbc)


@dataclass(frozen=True)
class SecurityConfig:
    """Input authentication (``security``; :mod:`bms_node.service.auth`). ``security: off``
    (default): the pack's plain frames, E2E only, as on a bench without keys.
    ``security: on`` (or a mapping with ``mode: on``): only SecOC-secured frames are stepped.

    ``key_file``: the pack node's 128-bit key(s), 32 hex digits a line, one or two (a
    rotation), mode 0600 or stricter; or ``key_credential``: the name of a systemd
    credential (``LoadCredential=NAME:PATH``, read from ``$CREDENTIALS_DIRECTORY``).
    ``freshness_file``: the latest accepted freshness per data ID (default: beside
    ``state_file`` as ``<state_file>.freshness``; one of the two is needed).
    ``freshness_window``: the largest forward jump of a sender's freshness counter
    accepted (frames, 1..2**31 - 1).
    """

    enabled: bool = False
    key_file: Path | None = None
    key_credential: str | None = None
    freshness_file: Path | None = None
    freshness_window: int = 1 << 24


SECURITY_KEYS = ("mode", "key_file", "key_credential", "freshness_file", "freshness_window")
MAX_FRESHNESS_WINDOW = (1 << 31) - 1


@dataclass(frozen=True)
class NodeConfig:
    """Everything ``bms-node run`` needs."""

    cell: Path
    estimator: str
    dbc: Path
    bus: BusConfig = field(default_factory=BusConfig)
    initial_soc: float | None = None
    seed: int = 0
    log_level: str = "info"
    timing: TimingConfig = field(default_factory=TimingConfig)
    input_limits: InputLimits = field(default_factory=InputLimits)
    current_sensor: CurrentSensor = field(default_factory=CurrentSensor)  # on the reading
    status: StatusConfig = field(default_factory=StatusConfig)
    state_file: Path | None = None
    state_save_interval_s: float = 0.5
    #: input from the vehicle's own DBC (bms_node.can.signal_map); None: PACK_Measurement
    signal_map: Path | None = None
    #: a pack of series cells; None: one cell (PACK_Measurement's voltage is the cell's)
    pack: PackConfig | None = None
    #: input authentication (SecOC-style); off: the plain frames, E2E only
    security: SecurityConfig = field(default_factory=SecurityConfig)
    source: str = field(default="<memory>", compare=False)


LOG_LEVELS = ("debug", "info", "warning", "error")
#: Accepted ranges of the timing keys (s). Below 1 ms a period would busy the CPU (1e-9 s:
#: 94 % CPU measured); above the upper bounds the daemon would never report stale input.
TIMING_BOUNDS_S = {"sample_period_s": (0.001, 60.0), "stale_timeout_s": (0.002, 600.0),
                   "watchdog_period_s": (0.01, 10.0),
                   # above the recomputation period (1 s) plus a computation and a sample
                   "power_max_age_s": (1.5, 60.0)}
MAX_RECEIVE_BUFFER_BYTES = 1 << 27  # 128 MiB; the kernel caps it at net.core.rmem_max
#: Keys that may name a shipped file: the suffixes that make a value a path instead, the
#: lookup by name, and the shipped names.
_SHIPPED = {"cell": ((".yaml", ".yml"), resources.cell_path, resources.cell_names),
            "dbc": ((".dbc",), resources.dbc_path, resources.dbc_names)}
_SECTIONS = {"bus": BusConfig, "timing": TimingConfig, "input_limits": InputLimits,
             "current_sensor": CurrentSensor, "status": StatusConfig}


def _absolute(p: Path) -> Path:
    """``p`` made absolute (lexically: ``..`` collapsed) without resolving symlinks."""
    return Path(os.path.abspath(p))


def _fail(source: str, key: str, message: str) -> ConfigError:
    return ConfigError(f"{source}: key {short(key)}: {message}")


def _shipped_or_path(source: str, key: str, value: str, base: Path) -> Path:
    """``cell``/``dbc``: a shipped file by name, or a path (relative to ``base``)."""
    suffixes, lookup, names = _SHIPPED[key]
    if not resources.is_name(value, suffixes):
        p = Path(value).expanduser()
        return p if p.is_absolute() else (base / p).resolve()
    p = lookup(value)
    if not p.is_file():
        raise _fail(source, key, f"{short(value)} is not a shipped {key} (shipped: "
                    f"{', '.join(names())}; or a path to a {suffixes[0]} file)")
    return p


def _typed(source: str, key: str, value: Any, kind: type) -> Any:
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(source, key, f"expected a number, got {short(value)}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(source, key, f"expected an integer, got {short(value)}")
        return value
    if not isinstance(value, str) or not value:
        raise _fail(source, key, f"expected a non-empty string, got {short(value)}")
    return value


def _section(source: str, name: str, data: Any, cls: type) -> Any:
    if not isinstance(data, Mapping):
        raise _fail(source, name, f"expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in data.items():
        if key not in fields:
            raise _fail(source, f"{name}.{key}", f"unknown key (allowed: {', '.join(fields)})")
        kind = {"float": float, "int": int, "str": str}[str(fields[key].type)]
        values[key] = _typed(source, f"{name}.{key}", value, kind)
    return cls(**values)


def from_dict(data: Any, source: str = "<memory>", base: Path | None = None) -> NodeConfig:
    """Build and validate a :class:`NodeConfig`; relative paths resolve against ``base``."""
    if not isinstance(data, Mapping):
        raise _fail(source, "<top level>", f"expected a mapping, got {type(data).__name__}")
    allowed = {f.name for f in dataclasses.fields(NodeConfig)} - {"source"}
    for key in data:
        if key == "rest_check":
            raise _fail(source, key, "moved to the estimator configuration (the rest check "
                        "runs in the estimator at every rest: config/estimators/*.yaml, "
                        "section rest_check, with duration_s now check_s)")
        if key not in allowed:
            raise _fail(source, str(key), f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for key in ("cell", "estimator", "dbc"):
        if key not in data:
            raise _fail(source, key, "missing")
    base = base or Path.cwd()

    def path(key: str, follow: bool = True) -> Path:
        p = Path(_typed(source, key, data[key], str)).expanduser()
        if not follow:  # the state file: made absolute, but a symlink is not resolved away
            return _absolute(base / p)
        return p if p.is_absolute() else (base / p).resolve()

    kwargs: dict[str, Any] = {"source": source}
    for key in _SHIPPED:
        kwargs[key] = _shipped_or_path(source, key, _typed(source, key, data[key], str), base)
    estimator = _typed(source, "estimator", data["estimator"], str)
    # a name (ekpf-dpr) stays a name; anything that looks like a file is resolved
    kwargs["estimator"] = (str(path("estimator"))
                           if estimator.endswith((".yaml", ".yml")) else estimator)
    for name, cls in _SECTIONS.items():
        if name in data:
            kwargs[name] = _section(source, name, data[name], cls)
    if data.get("initial_soc") is not None:
        kwargs["initial_soc"] = _typed(source, "initial_soc", data["initial_soc"], float)
    if "seed" in data:
        kwargs["seed"] = _typed(source, "seed", data["seed"], int)
    if "log_level" in data:
        kwargs["log_level"] = _typed(source, "log_level", data["log_level"], str)
    if data.get("state_file") is not None:
        kwargs["state_file"] = path("state_file", follow=False)
    if data.get("signal_map") is not None:
        kwargs["signal_map"] = path("signal_map")
    if "state_save_interval_s" in data:
        kwargs["state_save_interval_s"] = _typed(source, "state_save_interval_s",
                                                 data["state_save_interval_s"], float)
    if data.get("pack") is not None:
        kwargs["pack"] = _pack(source, data["pack"])
    if data.get("security") is not None:
        kwargs["security"] = _security(source, data["security"], base)
    return validate(NodeConfig(**kwargs))


def _security(source: str, data: Any, base: Path) -> SecurityConfig:
    """The ``security`` section: ``off``/``on``, or a mapping of :data:`SECURITY_KEYS`."""
    if isinstance(data, bool | str):
        data = {"mode": data}
    if not isinstance(data, Mapping):
        raise _fail(source, "security", f"expected off, on or a mapping, got {short(data)}")
    for key in data:
        if key not in SECURITY_KEYS:
            raise _fail(source, f"security.{key}", f"unknown key (allowed: "
                        f"{', '.join(SECURITY_KEYS)})")
    mode = data.get("mode", False)
    if isinstance(mode, str) and mode.lower() in ("on", "off"):  # quoted, or YAML 1.2
        mode = mode.lower() == "on"
    if not isinstance(mode, bool):
        raise _fail(source, "security.mode", f"expected on or off, got {short(mode)}")
    values: dict[str, Any] = {"enabled": mode}
    for key in ("key_file", "freshness_file"):
        if data.get(key) is not None:
            p = Path(_typed(source, f"security.{key}", data[key], str)).expanduser()
            values[key] = _absolute(base / p)
    if data.get("key_credential") is not None:
        name = _typed(source, "security.key_credential", data["key_credential"], str)
        if "/" in name or name in (".", ".."):
            raise _fail(source, "security.key_credential", f"a credential name, not a path: "
                        f"{short(name)}")
        values["key_credential"] = name
    if "freshness_window" in data:
        values["freshness_window"] = _typed(source, "security.freshness_window",
                                            data["freshness_window"], int)
    return SecurityConfig(**values)


def _pack(source: str, data: Any) -> PackConfig:
    """The ``pack`` section: ``cells`` (int), optional ``capacity_factors`` and
    ``resistance_factors`` (one number per cell)."""
    if not isinstance(data, Mapping):
        raise _fail(source, "pack", f"expected a mapping, got {type(data).__name__}")
    allowed = [f.name for f in dataclasses.fields(PackConfig)]
    for key in data:
        if key not in allowed:
            raise _fail(source, f"pack.{key}", f"unknown key (allowed: {', '.join(allowed)})")
    if "cells" not in data:
        raise _fail(source, "pack.cells", "missing")
    cells = _typed(source, "pack.cells", data["cells"], int)
    if not 1 <= cells <= MAX_PACK_CELLS:
        raise _fail(source, "pack.cells", f"must be in 1..{MAX_PACK_CELLS}, got {cells}")
    factors: dict[str, tuple[float, ...] | None] = {}
    for key in ("capacity_factors", "resistance_factors"):
        value = data.get(key)
        if value is None:
            factors[key] = None
            continue
        if not isinstance(value, list) or len(value) != cells:
            raise _fail(source, f"pack.{key}", f"expected a list of {cells} numbers (one per "
                        f"cell), got {short(value)}")
        numbers = tuple(_typed(source, f"pack.{key}[{i}]", v, float)
                        for i, v in enumerate(value))
        bad = [i for i, v in enumerate(numbers) if not 0.2 <= v <= 5.0]
        if bad:
            raise _fail(source, f"pack.{key}[{bad[0]}]", f"must be in [0.2, 5], got "
                        f"{numbers[bad[0]]}")
        factors[key] = numbers
    return PackConfig(cells, factors["capacity_factors"], factors["resistance_factors"])


def _file_problem(p: Path) -> str | None:
    """Why ``p`` cannot be read as an input file (None: a regular file)."""
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        return "no such file"
    except OSError as exc:
        return f"cannot read ({exc.strerror or exc})"
    return None if stat.S_ISREG(mode) else "not a regular file"


def validate(cfg: NodeConfig) -> NodeConfig:
    """Check value ranges and that the files exist; returns ``cfg``.

    :raises ConfigError: naming the file and key.
    """
    src = cfg.source
    for key, p in (("cell", cfg.cell), ("dbc", cfg.dbc), ("signal_map", cfg.signal_map)):
        problem = None if p is None else _file_problem(p)
        if problem is not None:
            raise _fail(src, key, f"{problem}: {p}")
    if cfg.pack is not None and cfg.signal_map is not None:  # named rather than ignored
        raise _fail(src, "signal_map", f"not supported with a pack (pack.cells "
                    f"{cfg.pack.cells}) yet; remove it or the pack section")
    if cfg.initial_soc is not None and not 0.0 <= cfg.initial_soc <= 1.0:
        raise _fail(src, "initial_soc", f"must be in [0, 1], got {cfg.initial_soc}")
    if cfg.log_level not in LOG_LEVELS:
        raise _fail(src, "log_level", f"must be one of {', '.join(LOG_LEVELS)}, "
                    f"got {short(cfg.log_level)}")
    t = cfg.timing
    for key, (lo, hi) in TIMING_BOUNDS_S.items():
        value = getattr(t, key)
        if not lo <= value <= hi:  # also refuses NaN and infinities
            raise _fail(src, f"timing.{key}", f"must be in [{lo:g}, {hi:g}] s, got {value}")
    if not t.stale_timeout_s >= 2 * t.sample_period_s:
        raise _fail(src, "timing.stale_timeout_s", f"must be >= 2 × timing.sample_period_s "
                    f"({2 * t.sample_period_s:g} s), got {t.stale_timeout_s}")
    if not 1 <= t.max_counter_jump <= 14:
        raise _fail(src, "timing.max_counter_jump",
                    f"must be 1..14 (4-bit E2E counter), got {t.max_counter_jump}")
    if not 0 < cfg.state_save_interval_s <= 1.0:
        raise _fail(src, "state_save_interval_s",
                    f"must be in (0, 1] s of measurement time, got {cfg.state_save_interval_s}")
    if cfg.state_file is not None:
        problem = persistence.check_path(cfg.state_file)
        if problem is not None:
            raise _fail(src, "state_file", f"{cfg.state_file} {problem}")
    if not 0 <= cfg.bus.receive_buffer_bytes <= MAX_RECEIVE_BUFFER_BYTES:
        raise _fail(src, "bus.receive_buffer_bytes",
                    f"must be in [0, {MAX_RECEIVE_BUFFER_BYTES}] (0: kernel default), "
                    f"got {cfg.bus.receive_buffer_bytes}")
    if not 0 <= cfg.seed < 2**32:
        raise _fail(src, "seed", f"must be in [0, 2**32 - 1], got {cfg.seed}")
    if not 0 < cfg.bus.reopen_max_backoff_s <= 10:
        raise _fail(src, "bus.reopen_max_backoff_s",
                    f"must be in (0, 10] s, got {cfg.bus.reopen_max_backoff_s}")
    lim = cfg.input_limits
    for key in ("current_min_a", "current_max_a", "voltage_min_v", "voltage_max_v",
                "voltage_step_v", "step_resistance_ohm"):
        if not math.isfinite(getattr(lim, key)):
            raise _fail(src, f"input_limits.{key}", f"must be finite, got {getattr(lim, key)}")
    if not lim.current_min_a < lim.current_max_a:
        raise _fail(src, "input_limits.current_max_a", "must be > current_min_a")
    if not 0 <= lim.voltage_min_v < lim.voltage_max_v:
        raise _fail(src, "input_limits.voltage_max_v", "must be > voltage_min_v >= 0")
    for key in ("voltage_step_v", "step_resistance_ohm"):
        if not getattr(lim, key) > 0:
            raise _fail(src, f"input_limits.{key}", f"must be > 0, got {getattr(lim, key)}")
    for key in ("current_step_min_ohm", "current_step_tolerance_v", "voltage_drift_v_per_s"):
        if not 0 <= getattr(lim, key) < 1:
            raise _fail(src, f"input_limits.{key}", f"must be in [0, 1), got {getattr(lim, key)}")
    if not 1 <= t.max_pace <= 1000:
        raise _fail(src, "timing.max_pace", f"must be in [1, 1000], got {t.max_pace}")
    if not t.sample_period_s <= t.pace_burst_s <= 60:
        raise _fail(src, "timing.pace_burst_s", f"must be in [sample_period_s, 60] s, got "
                    f"{t.pace_burst_s}")
    sensor = cfg.current_sensor
    if not abs(sensor.offset_a) < max(abs(lim.current_min_a), abs(lim.current_max_a)):
        raise _fail(src, "current_sensor.offset_a",
                    f"must be smaller than the input current limits, got {sensor.offset_a}")
    if not GAIN_MIN <= sensor.gain <= GAIN_MAX:
        raise _fail(src, "current_sensor.gain",
                    f"must be in [{GAIN_MIN}, {GAIN_MAX}], got {sensor.gain}")
    if not 0 < cfg.status.tracking_soc_std < 1:
        raise _fail(src, "status.tracking_soc_std",
                    f"must be in (0, 1), got {cfg.status.tracking_soc_std}")
    _validate_security(cfg)
    return cfg


def _validate_security(cfg: NodeConfig) -> None:
    sec, src = cfg.security, cfg.source
    if not 1 <= sec.freshness_window <= MAX_FRESHNESS_WINDOW:
        raise _fail(src, "security.freshness_window", f"must be in [1, "
                    f"{MAX_FRESHNESS_WINDOW}] frames, got {sec.freshness_window}")
    if sec.key_file is not None and sec.key_credential is not None:
        raise _fail(src, "security.key_credential", "give key_file or key_credential, not "
                    "both")
    if not sec.enabled:
        return
    if sec.key_file is None and sec.key_credential is None:
        raise _fail(src, "security.key_file", "missing: security on needs the pack node's "
                    "key (key_file, or key_credential for a systemd credential)")
    if sec.freshness_file is None and cfg.state_file is None:
        raise _fail(src, "security.freshness_file", "missing: security on keeps the latest "
                    "accepted freshness in freshness_file (or beside state_file)")


MAX_CONFIG_BYTES = 1 << 20


def load_config(path: str | Path) -> NodeConfig:
    """Read and validate a node YAML file. :raises ConfigError:"""
    path = Path(path)
    try:
        data = read_yaml(path, MAX_CONFIG_BYTES, "node file")
    except YamlFileError as exc:
        raise ConfigError(str(exc)) from None
    return from_dict(data, str(path), path.resolve().parent)


def with_overrides(cfg: NodeConfig, **overrides: Any) -> NodeConfig:
    """Return ``cfg`` with the non-None ``overrides`` applied (CLI flags).

    Keys: ``interface``, ``channel`` (bus), ``cell``, ``dbc`` (a shipped name or a path),
    ``signal_map``, ``state_file`` (paths relative to the working directory), ``estimator``,
    ``initial_soc``, ``seed``, ``log_level``.
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    bus = dataclasses.replace(cfg.bus, **{k: given.pop(k) for k in ("interface", "channel")
                                          if k in given})
    source = f"{cfg.source} + command line"
    for key in _SHIPPED:
        if key in given:
            given[key] = _shipped_or_path(source, key, str(given[key]), Path.cwd())
    if "signal_map" in given:
        given["signal_map"] = Path(given["signal_map"]).resolve()
    if "state_file" in given:
        given["state_file"] = _absolute(Path(given["state_file"]).expanduser())
    return validate(dataclasses.replace(cfg, bus=bus, source=source, **given))
