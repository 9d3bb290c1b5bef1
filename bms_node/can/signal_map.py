"""Signal map: read pack current and voltage from the user's own DBC (a vehicle's bus).

A small YAML file says which message and signals carry the measurement, how they relate to
one cell and whether the frame is E2E protected::

    dbc: vehicle.dbc                  # optional; relative to this file (evaluate --dbc wins)
    message: BMS_PackStatus           # current and voltage in one message: one frame, one sample
    current: PackCurrent              # pack current signal
    current_sign: discharge-positive  # or charge-positive
    pack_voltage: PackVoltage         # or cell_voltage: CellVoltage (then no series)
    series: 96                        # cells in series: pack voltage / series = cell voltage
    parallel: 2                       # cells in parallel: pack current / parallel = cell current
    e2e: false                        # true: AUTOSAR E2E Profile 1 (bms_node.can.e2e)
    e2e_data_id: 0x1A4                # with e2e: the Data ID (default: DBC attribute E2EDataID)
    sample_period_s: 0.1              # default: the message's GenMsgCycleTime
    current_unit: A                   # default: the DBC signal's unit (A or mA)
    voltage_unit: V                   # default: the DBC signal's unit (V or mV)
    secured_message: BMS_PackStatusSec  # security on: the SecOC-secured frame carrying it

:class:`MappedInput` decodes such frames into one cell's :class:`Measurement` (A, positive =
charge; V), so input limits, the current-sensor calibration and the estimator all work per
cell. Without E2E there is no alive counter: each frame is one sample, numbered by the
decoder (no repeated or lost-sample detection on the bus; logs are sequenced by timestamp,
see :mod:`bms_node.io.canlog`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import can
import cantools

from bms_node.can import e2e
from bms_node.can.codec import DbcError, FrameError, Measurement, load_dbc
from bms_node.yamlfile import YamlFileError, read_yaml, short

SIGNS = {"charge-positive": 1.0, "discharge-positive": -1.0}
CURRENT_UNITS = {"A": 1.0, "mA": 1e-3}
VOLTAGE_UNITS = {"V": 1.0, "mV": 1e-3}
KEYS = ("dbc", "message", "current", "current_sign", "pack_voltage", "cell_voltage", "series",
        "parallel", "e2e", "e2e_data_id", "sample_period_s", "current_unit", "voltage_unit",
        "secured_message")
MAX_CELLS = 1000  # series or parallel
PERIOD_BOUNDS_S = (0.001, 60.0)  # as node.yaml's timing.sample_period_s
MAX_MAP_BYTES = 1 << 16


class SignalMapError(ValueError):
    """The signal map (or the DBC it points at) is wrong; the message names file and key."""


@dataclass(frozen=True)
class SignalMap:
    """A validated signal map (see the module docstring); ``dbc`` may be None (give one)."""

    message: str
    current: str
    current_sign: str
    voltage: str
    voltage_is_pack: bool
    series: int = 1
    parallel: int = 1
    e2e: bool = False
    e2e_data_id: int | None = None
    sample_period_s: float | None = None
    current_unit: str | None = None
    voltage_unit: str | None = None
    dbc: Path | None = None
    source: str = "<memory>"
    #: the secured frame (layout of bms_node.can.secoc) carrying ``message``; None: none
    secured_message: str | None = None


def _fail(source: str, key: str, message: str) -> SignalMapError:
    return SignalMapError(f"{source}: key {short(key)}: {message}")


def from_dict(data: Any, source: str = "<memory>", base: Path | None = None) -> SignalMap:
    """Validate a parsed signal map; a relative ``dbc`` resolves against ``base``."""
    if not isinstance(data, Mapping):
        raise _fail(source, "<top level>", f"expected a mapping, got {type(data).__name__}")
    for key in data:
        if key not in KEYS:
            raise _fail(source, str(key), f"unknown key (allowed: {', '.join(KEYS)})")

    def text(key: str) -> str:
        if key not in data:
            raise _fail(source, key, "missing")
        value = data[key]
        if not isinstance(value, str) or not value.strip():
            raise _fail(source, key, f"expected a name, got {short(value)}")
        return value.strip()

    def count(key: str) -> int:
        value = data.get(key, 1)
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_CELLS:
            raise _fail(source, key, f"expected a whole number of cells 1..{MAX_CELLS}, "
                        f"got {short(value)}")
        return value

    message, current = text("message"), text("current")
    voltages = [k for k in ("pack_voltage", "cell_voltage") if k in data]
    if len(voltages) != 1:
        raise _fail(source, "pack_voltage", "give exactly one of pack_voltage (divided by "
                    "series) and cell_voltage")
    if voltages[0] == "cell_voltage" and "series" in data:
        raise _fail(source, "series", "applies to pack_voltage only (cell_voltage is one "
                    "cell's already)")
    sign = text("current_sign")
    if sign not in SIGNS:
        raise _fail(source, "current_sign", f"must be one of {', '.join(SIGNS)}, got {short(sign)}")
    enabled = data.get("e2e", False)
    if not isinstance(enabled, bool):
        raise _fail(source, "e2e", f"expected true or false, got {short(enabled)}")
    data_id = data.get("e2e_data_id")
    if data_id is not None:
        if not enabled:
            raise _fail(source, "e2e_data_id", "needs e2e: true")
        if isinstance(data_id, bool) or not isinstance(data_id, int) or not 0 <= data_id <= 0xFFFF:
            raise _fail(source, "e2e_data_id", f"must be 0..65535, got {short(data_id)}")
    period = data.get("sample_period_s")
    if period is not None:
        lo, hi = PERIOD_BOUNDS_S
        if isinstance(period, bool) or not isinstance(period, int | float) or not (
                lo <= period <= hi):
            raise _fail(source, "sample_period_s", f"must be in [{lo:g}, {hi:g}] s, got "
                        f"{short(period)}")
        period = float(period)
    for key, units in (("current_unit", CURRENT_UNITS), ("voltage_unit", VOLTAGE_UNITS)):
        if key in data and data[key] not in units:
            raise _fail(source, key, f"must be one of {', '.join(units)}, got {short(data[key])}")
    dbc_path = None
    if "dbc" in data:
        dbc_path = Path(text("dbc")).expanduser()
        if not dbc_path.is_absolute():
            dbc_path = (base or Path.cwd()) / dbc_path
    return SignalMap(
        message=message, current=current, current_sign=sign,
        voltage=text(voltages[0]), voltage_is_pack=voltages[0] == "pack_voltage",
        series=count("series"), parallel=count("parallel"), e2e=enabled, e2e_data_id=data_id,
        sample_period_s=period, current_unit=data.get("current_unit"),
        voltage_unit=data.get("voltage_unit"), dbc=dbc_path, source=source,
        secured_message=text("secured_message") if "secured_message" in data else None)


def load_signal_map(path: str | Path) -> SignalMap:
    """Read and validate a signal map YAML file. :raises SignalMapError:"""
    path = Path(path)
    try:
        data = read_yaml(path, MAX_MAP_BYTES, "signal map")
    except YamlFileError as exc:
        raise SignalMapError(str(exc)) from None
    return from_dict(data, str(path), path.resolve().parent)


class MappedInput:
    """Decodes the mapped message of a foreign DBC into one cell's :class:`Measurement`.

    :param dbc: the DBC (default: the map's ``dbc`` key).
    :raises SignalMapError: the DBC cannot be read, or lacks the message, a signal, a unit,
        the cycle time or the E2E Data ID the map needs (naming the map file and key).
    """

    def __init__(self, smap: SignalMap, dbc: str | Path | None = None) -> None:
        src = smap.source
        path = Path(dbc) if dbc is not None else smap.dbc
        if path is None:
            raise _fail(src, "dbc", "missing: name the vehicle's DBC (the map's dbc key; "
                        "bms-node evaluate also takes --dbc)")
        try:
            db = load_dbc(path, strict=False, database_format=None)
            msg = db.get_message_by_name(smap.message)
        except DbcError as exc:
            raise _fail(src, "dbc", str(exc)) from None
        except KeyError:
            raise _fail(src, "message", f"{smap.message} is not in {path} (has "
                        f"{', '.join(m.name for m in db.messages[:20]) or 'none'})") from None
        self.map = smap
        self.message = msg
        self.input_name = msg.name
        self.input_frame_id = msg.frame_id
        self.is_extended_id = msg.is_extended_frame
        signals = {s.name: s for s in msg.signals}
        scales = []
        for key, name, unit_key, units, override in (
                ("current", smap.current, "current_unit", CURRENT_UNITS, smap.current_unit),
                ("pack_voltage" if smap.voltage_is_pack else "cell_voltage", smap.voltage,
                 "voltage_unit", VOLTAGE_UNITS, smap.voltage_unit)):
            if name not in signals:
                raise _fail(src, key, f"signal {name} is not in message {msg.name} of {path} "
                            f"(has {', '.join(signals) or 'none'})")
            unit = override if override is not None else (signals[name].unit or "").strip()
            if unit not in units:
                raise _fail(src, unit_key, f"signal {msg.name}.{name} has unit "
                            f"{unit or 'none'!r}; say which of {', '.join(units)} it is")
            scales.append(units[unit])
        self._current_scale = scales[0] * SIGNS[smap.current_sign] / smap.parallel
        self._voltage_scale = scales[1] / (smap.series if smap.voltage_is_pack else 1)
        period = smap.sample_period_s
        if period is None:
            if not msg.cycle_time:
                raise _fail(src, "sample_period_s", f"missing, and message {msg.name} has no "
                            f"GenMsgCycleTime in {path}")
            period = msg.cycle_time / 1000.0
            lo, hi = PERIOD_BOUNDS_S
            if not lo <= period <= hi:
                raise _fail(src, "sample_period_s", f"missing, and {msg.name}'s GenMsgCycleTime "
                            f"{msg.cycle_time} ms is outside [{lo:g}, {hi:g}] s")
        #: the measurement's sample period (s)
        self.sample_period_s = period
        #: True if frames carry an E2E alive counter (samples are counted by it)
        self.has_counter = smap.e2e
        self._data_id = -1
        if smap.e2e:
            self._data_id = self._e2e_data_id(path)
        self._numbering = e2e.CounterSequence()

    def _e2e_data_id(self, path: Path) -> int:
        smap, msg = self.map, self.message
        if msg.length < 2:
            raise _fail(smap.source, "e2e", f"message {msg.name} has {msg.length} bytes; E2E "
                        "Profile 1 needs the CRC in byte 0 and the counter in byte 1")
        if smap.e2e_data_id is not None:
            return smap.e2e_data_id
        attributes = msg.dbc.attributes if msg.dbc is not None else {}
        try:
            value = int(attributes["E2EDataID"].value)
        except (KeyError, TypeError, ValueError):
            raise _fail(smap.source, "e2e_data_id", f"missing, and message {msg.name} has no "
                        f"integer E2EDataID attribute in {path}") from None
        if not 0 <= value <= 0xFFFF:
            raise _fail(smap.source, "e2e_data_id", f"{msg.name}'s E2EDataID {value} is "
                        "outside 0..65535")
        return value

    def decode_measurement(self, frame: can.Message) -> Measurement:
        """One cell's sample from ``frame`` (A, positive = charge; V). :raises FrameError:
        wrong ID, length or RTR ("dlc"), E2E CRC ("crc"), counter 15 ("counter")."""
        msg = self.message
        if (frame.arbitration_id != msg.frame_id or frame.is_extended_id != self.is_extended_id
                or frame.is_remote_frame or frame.is_error_frame
                or len(frame.data) != msg.length):
            raise FrameError("dlc", f"{msg.name} (0x{msg.frame_id:X}): frame 0x"
                             f"{frame.arbitration_id:X}, length {len(frame.data)}"
                             f"{' (RTR)' if frame.is_remote_frame else ''}, expected "
                             f"{msg.length}")
        if self.has_counter:
            if not e2e.crc_valid(frame.data, self._data_id):
                raise FrameError("crc", f"{msg.name} (0x{msg.frame_id:X}): E2E CRC mismatch "
                                 f"(data {bytes(frame.data).hex()})")
            counter = e2e.counter_of(frame.data)
            if counter == 15:
                raise FrameError("counter", f"{msg.name} (0x{msg.frame_id:X}): alive counter "
                                 "15 (E2E Profile 1 counts 0..14; 15 is invalid)")
        else:
            counter = self._numbering.next()
        try:
            # not a container message, no choices decoded: numbers by signal name
            values = cast(Mapping[str, float],
                          msg.decode(bytes(frame.data), decode_choices=False, scaling=True))
            current = float(values[self.map.current]) * self._current_scale
            voltage = float(values[self.map.voltage]) * self._voltage_scale
        except (cantools.database.DecodeError, KeyError, TypeError, ValueError) as exc:
            raise FrameError("dlc", f"{msg.name} (0x{msg.frame_id:X}): cannot decode "
                             f"{bytes(frame.data).hex()}: {exc}") from None
        if not (math.isfinite(current) and math.isfinite(voltage)):
            raise FrameError("range", f"{msg.name} (0x{msg.frame_id:X}): non-finite value")
        return Measurement(counter, current, voltage)
