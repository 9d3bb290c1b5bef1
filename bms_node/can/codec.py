"""Frame codec: SI-unit records ↔ E2E-protected ``can.Message`` s, through the DBC (cantools).

The DBC is the contract: IDs, bit layout, scaling, ranges and each message's E2E DataID
(attribute ``E2EDataID``) are read from it, never repeated here. Signal values are
converted between the DBC's units (%, mV, mΩ) and SI (fraction, V, Ω) in this module only.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, cast

import can
import cantools
from cantools.database.can import Message as DbcMessage

from bms_node.can import e2e

MEASUREMENT = "PACK_Measurement"
TRUTH = "SIM_Truth"
SOC = "BMS_SOC"
MODEL = "BMS_Model"
DIAG = "BMS_Diag"
DIAG_RX = "BMS_DiagRx"
OUTPUTS = (SOC, MODEL, DIAG, DIAG_RX)

#: Reasons an input frame is rejected; the order is the DBC's BMS_DiagRx signal order.
REJECT_REASONS = ("dlc", "crc", "counter", "range")
_REJECT_SIGNALS = {"dlc": "RejDlc", "crc": "RejCrc", "counter": "RejCounter", "range": "RejRange"}
#: Each message's E2E signals (CRC in byte 0, alive counter in the low nibble of byte 1):
#: named per message, so signal names are unique across the DBC (an ARXML export of it,
#: where a signal is a path under the cluster, then loads back into cantools).
E2E_SIGNALS = {MEASUREMENT: ("Meas_CRC", "Meas_Counter"), TRUTH: ("Truth_CRC", "Truth_Counter"),
               SOC: ("SOC_CRC", "SOC_Counter"), MODEL: ("Model_CRC", "Model_Counter"),
               DIAG: ("Diag_CRC", "Diag_Counter"), DIAG_RX: ("DiagRx_CRC", "DiagRx_Counter"),
               # a pack's frames (bms_node.can.pack_codec)
               "PACK_CellVoltage": ("CellV_CRC", "CellV_Counter"),
               "SIM_CellTruth": ("CellTruth_CRC", "CellTruth_Counter"),
               "BMS_PackSOC": ("PackSOC_CRC", "PackSOC_Counter"),
               "BMS_PackLimits": ("PackLim_CRC", "PackLim_Counter"),
               "BMS_CellSOC": ("CellSOC_CRC", "CellSOC_Counter"),
               # state of power (bms_node.can.power)
               "BMS_PowerLimits": ("PowLim_CRC", "PowLim_Counter"),
               "BMS_PowerLimitsW": ("PowLimW_CRC", "PowLimW_Counter"),
               # temperature frames (bms_node.can.temperature)
               "PACK_Temperature": ("PackT_CRC", "PackT_Counter"),
               "PACK_CellTemperature": ("CellT_CRC", "CellT_Counter"),
               "BMS_Temperature": ("BmsT_CRC", "BmsT_Counter"),
               "SIM_ThermalTruth": ("ThermTruth_CRC", "ThermTruth_Counter"),
               # input authentication (bms_node.service.auth)
               "BMS_DiagAuth": ("DiagAuth_CRC", "DiagAuth_Counter")}
#: The signals this code reads or writes, per message (besides the E2E ones).
REQUIRED_SIGNALS = {
    MEASUREMENT: ("Current", "Voltage"), TRUTH: ("SOC_True", "Up_True"),
    SOC: ("Status", "SOC", "SOC_Std", "Wp"), MODEL: ("Up", "Rp", "Innovation"),
    DIAG: ("RxAccepted", "StepTime", "MissedCycles"), DIAG_RX: tuple(_REJECT_SIGNALS.values()),
    "PACK_CellVoltage": ("CellV_Group",), "SIM_CellTruth": ("CellTruth_Group",),
    "BMS_PackSOC": ("PackStatus", "PackSOC", "PackSOC_Std", "CellCount"),
    "BMS_PackLimits": ("MinCellSOC", "MaxCellSOC", "MinCell", "MaxCell"),
    "BMS_CellSOC": ("CellSOC_Group",),
    "BMS_PowerLimits": ("PowLim_Horizon", "ChargeCurrentLimit", "DischargeCurrentLimit",
                        "ChargeLimitCell", "DischargeLimitCell"),
    "BMS_PowerLimitsW": ("PowLimW_Horizon", "ChargePowerLimit", "DischargePowerLimit"),
    "PACK_Temperature": ("PackT_Min", "PackT_Max", "PackT_Ambient", "PackT_Sensors"),
    "PACK_CellTemperature": ("CellT_Group",),
    "BMS_Temperature": ("BmsT_UsedMin", "BmsT_UsedMax", "BmsT_Status", "BmsT_Substituted"),
    "SIM_ThermalTruth": ("ThermTruth_Group",),
    "BMS_DiagAuth": ("AuthKey", "RejUnauth", "RejMac", "RejStale", "RejWindow"),
}


def counter_signal(name: str) -> str:
    """The alive-counter signal of message ``name`` (e.g. ``SOC_Counter`` of BMS_SOC)."""
    return E2E_SIGNALS[name][1]


class MeasurementDecoder(Protocol):
    """Where input samples come from: :class:`BmsCodec` (PACK_Measurement) or a signal map's
    :class:`~bms_node.can.signal_map.MappedInput` (a foreign DBC)."""

    @property
    def input_name(self) -> str:
        """Name of the measurement message (for messages)."""
        ...

    @property
    def input_frame_id(self) -> int:
        """CAN ID of the measurement message."""
        ...

    def decode_measurement(self, frame: can.Message) -> Measurement:
        """One cell's sample (A, positive = charge; V). :raises FrameError:"""
        ...


class DbcError(ValueError):
    """The DBC cannot be used: unreadable, unparsable, or not this contract (a message,
    signal or ``E2EDataID`` attribute missing). The message names the file and the item."""


def default_dbc_path() -> Path:
    """The shipped ``dbc/bms.dbc`` (:func:`bms_node.resources.dbc_path`)."""
    from bms_node import resources

    return resources.dbc_path()


class Status(enum.IntEnum):
    """Estimator status, as the DBC's VAL_ table for BMS_SOC.Status."""

    INITIALIZING = 0
    CONVERGING = 1
    TRACKING = 2
    INPUT_STALE = 3
    INPUT_INVALID = 4
    FAULT = 5
    MODEL_MISMATCH = 6
    INPUT_CONFLICT = 7
    AUTH_FAILURE = 8


class FrameError(ValueError):
    """A received frame failed a check; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Measurement:
    """One pack sample: current (A, positive = charge) and terminal voltage (V)."""

    counter: int
    current_a: float
    voltage_v: float


@dataclass(frozen=True)
class Truth:
    """Simulated cell's true state at the measurement with the same counter."""

    counter: int
    soc: float  # fraction 0..1
    up_v: float


@dataclass(frozen=True)
class EstimateOut:
    """What the estimator publishes each cycle (SI units, SOC as a fraction)."""

    status: Status
    soc: float
    soc_std: float
    wp: float
    up_v: float
    rp_ohm: float
    innovation_v: float


@dataclass(frozen=True)
class DiagnosticsOut:
    """Diagnostics counters (cumulative; wrapped to the DBC's widths on encoding)."""

    rx_accepted: int
    step_time_s: float
    missed_cycles: int
    rejected: Mapping[str, int] = field(default_factory=dict)


class BmsCodec:
    """Encode and decode the frames of ``dbc/bms.dbc`` with E2E Profile 1 protection.

    :param dbc_path: the DBC file (default :func:`default_dbc_path`).
    :param messages: further messages of :data:`E2E_SIGNALS` to check and encode (a pack's).
    """

    def __init__(self, dbc_path: str | Path | None = None,
                 messages: tuple[str, ...] = ()) -> None:
        path = Path(dbc_path) if dbc_path is not None else default_dbc_path()
        self.path = path
        self.db = load_dbc(path)
        self._messages = {name: _checked_message(self.db, path, name)
                          for name in (MEASUREMENT, TRUTH, *OUTPUTS, *messages)}
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._counters = {name: e2e.CounterSequence() for name in self._messages}
        self._signals = {name: {sig.name: sig for sig in msg.signals}
                         for name, msg in self._messages.items()}

    # --- look-ups ---------------------------------------------------------------------
    def message(self, name: str) -> DbcMessage:
        """The DBC message called ``name``."""
        return self._messages[name]

    def frame_id(self, name: str) -> int:
        """CAN ID of message ``name``."""
        return self._messages[name].frame_id

    #: the input message
    input_name = MEASUREMENT

    @property
    def input_frame_id(self) -> int:
        """CAN ID of PACK_Measurement, the input."""
        return self._messages[MEASUREMENT].frame_id

    def data_id(self, message: DbcMessage) -> int:
        """E2E DataID of ``message`` (DBC attribute ``E2EDataID``)."""
        dbc = message.dbc
        assert dbc is not None  # a message loaded from a DBC file carries its attributes
        return int(dbc.attributes["E2EDataID"].value)

    # --- generic ----------------------------------------------------------------------
    def encode(self, name: str, signals: Mapping[str, float], counter: int | None = None,
               timestamp: float = 0.0) -> can.Message:
        """Encode ``signals`` (DBC units, saturated to each signal's range) into an
        E2E-protected frame. ``counter`` defaults to this codec's next counter for ``name``."""
        msg, table = self._messages[name], self._signals[name]
        values: dict[str, float] = dict.fromkeys(E2E_SIGNALS[name], 0)
        for key, value in signals.items():
            sig = table.get(key)
            if sig is not None:
                values[key] = _saturate(sig, value)
        data = bytearray(msg.encode(values, strict=True))
        if counter is None:
            counter = self._counters[name].next()
        e2e.protect(data, self.data_id(msg), counter)
        return can.Message(arbitration_id=msg.frame_id, is_extended_id=False, data=data,
                           timestamp=timestamp)

    def decode(self, frame: can.Message) -> tuple[str, dict[str, float]]:
        """Check and decode any frame of the DBC; returns (message name, signals in DBC units).

        :raises FrameError: unknown ID, wrong length or RTR ("dlc"), bad CRC ("crc"), a valid
            CRC over the invalid alive counter 15 ("counter").
        """
        msg = self._by_id.get(frame.arbitration_id)
        if msg is None or frame.is_extended_id:
            raise FrameError("dlc", f"frame ID 0x{frame.arbitration_id:X} is not in {self.path}")
        if frame.is_remote_frame or frame.is_error_frame or len(frame.data) != msg.length:
            raise FrameError(
                "dlc", f"{msg.name} (0x{msg.frame_id:X}): length {len(frame.data)}"
                f"{' (RTR)' if frame.is_remote_frame else ''}, expected {msg.length}")
        if not e2e.check(frame.data, self.data_id(msg)):
            if e2e.counter_of(frame.data) == 15 and e2e.crc_valid(frame.data,
                                                                  self.data_id(msg)):
                raise FrameError("counter", f"{msg.name} (0x{msg.frame_id:X}): alive counter "
                                 "15 (E2E Profile 1 counts 0..14; 15 is invalid)")
            raise FrameError("crc", f"{msg.name} (0x{msg.frame_id:X}): E2E CRC mismatch "
                             f"(data {bytes(frame.data).hex()})")
        # no container messages in the DBC and no choices decoded: a dict of numbers
        return msg.name, cast(dict[str, float],
                              msg.decode(bytes(frame.data), decode_choices=False, scaling=True))

    # --- typed ------------------------------------------------------------------------
    def encode_measurement(self, m: Measurement, timestamp: float = 0.0) -> can.Message:
        """PACK_Measurement frame for sample ``m``."""
        return self.encode(MEASUREMENT, {"Current": m.current_a, "Voltage": m.voltage_v},
                           m.counter, timestamp)

    def decode_measurement(self, frame: can.Message) -> Measurement:
        """Check and decode a PACK_Measurement frame. :raises FrameError:"""
        name, s = self.decode(frame)
        if name != MEASUREMENT:
            raise FrameError("dlc", f"frame 0x{frame.arbitration_id:X} is {name}, "
                             f"not {MEASUREMENT}")
        return Measurement(int(s[counter_signal(MEASUREMENT)]), float(s["Current"]),
                           float(s["Voltage"]))

    def encode_truth(self, t: Truth, timestamp: float = 0.0) -> can.Message:
        """SIM_Truth frame for the true state ``t``."""
        return self.encode(TRUTH, {"SOC_True": 100.0 * t.soc, "Up_True": 1000.0 * t.up_v},
                           t.counter, timestamp)

    def decode_truth(self, frame: can.Message) -> Truth:
        """Check and decode a SIM_Truth frame. :raises FrameError:"""
        name, s = self.decode(frame)
        if name != TRUTH:
            raise FrameError("dlc", f"frame 0x{frame.arbitration_id:X} is {name}, not {TRUTH}")
        return Truth(int(s[counter_signal(TRUTH)]), s["SOC_True"] / 100.0, s["Up_True"] / 1000.0)

    def encode_outputs(self, est: EstimateOut, diag: DiagnosticsOut,
                       timestamp: float = 0.0) -> list[can.Message]:
        """The four BMS frames of one cycle, each with its own next alive counter."""
        return [
            self.encode(SOC, {"Status": int(est.status), "SOC": 100.0 * est.soc,
                              "SOC_Std": 100.0 * est.soc_std, "Wp": est.wp},
                        timestamp=timestamp),
            self.encode(MODEL, {"Up": 1000.0 * est.up_v, "Rp": 1000.0 * est.rp_ohm,
                                "Innovation": 1000.0 * est.innovation_v},
                        timestamp=timestamp),
            *self.encode_diagnostics(diag, timestamp),
        ]

    def encode_diagnostics(self, diag: DiagnosticsOut,
                           timestamp: float = 0.0) -> list[can.Message]:
        """BMS_Diag and BMS_DiagRx of one cycle."""
        rejected = {_REJECT_SIGNALS[r]: diag.rejected.get(r, 0) % 4096 for r in REJECT_REASONS}
        return [
            self.encode(DIAG, {"RxAccepted": diag.rx_accepted % 65536,
                               "StepTime": diag.step_time_s * 1e6,
                               "MissedCycles": diag.missed_cycles % 65536},
                        timestamp=timestamp),
            self.encode(DIAG_RX, rejected, timestamp=timestamp),
        ]


def load_dbc(path: Path, strict: bool = True,
             database_format: str | None = "dbc") -> cantools.database.can.Database:
    """Load a CAN database (``database_format`` None: any cantools format, by suffix).

    :raises DbcError: naming the file.
    """
    if not path.is_file():
        raise DbcError(f"{path}: no such DBC file" if not path.exists()
                       else f"{path}: not a regular file")
    try:
        db = cantools.database.load_file(str(path), database_format=database_format,
                                         strict=strict)
    except OSError as exc:
        raise DbcError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise DbcError(f"{path}: not a text DBC file (byte {exc.start})") from None
    except Exception as exc:  # cantools' parse errors have no common base class
        raise DbcError(f"{path}: not a valid DBC: {' '.join(str(exc).split())[:300]}") from None
    if not isinstance(db, cantools.database.can.Database):
        raise DbcError(f"{path}: not a CAN database")
    return db


def _checked_message(db: cantools.database.can.Database, path: Path, name: str) -> DbcMessage:
    """The message ``name`` with every signal this code uses and the E2E layout it assumes
    (CRC in byte 0, counter in the low nibble of byte 1, a DataID attribute)."""
    try:
        msg = db.get_message_by_name(name)
    except KeyError:
        raise DbcError(f"{path}: message {name} is missing") from None
    signals = {sig.name: sig for sig in msg.signals}
    crc_name, counter_name = E2E_SIGNALS[name]
    for sig_name in (crc_name, counter_name, *REQUIRED_SIGNALS[name]):
        if sig_name not in signals:
            raise DbcError(f"{path}: message {name}: signal {sig_name} is missing "
                           f"(has {', '.join(signals) or 'none'})")
    for sig_name, start, length in ((crc_name, 0, 8), (counter_name, 8, 4)):
        sig = signals[sig_name]
        if (sig.start, sig.length, sig.byte_order) != (start, length, "little_endian"):
            raise DbcError(f"{path}: message {name}: signal {sig_name} must be "
                           f"{start}|{length}@1 (E2E Profile 1 layout), got "
                           f"{sig.start}|{sig.length}")
    attributes = msg.dbc.attributes if msg.dbc is not None else {}
    if "E2EDataID" not in attributes:
        raise DbcError(f"{path}: message {name}: attribute E2EDataID is missing")
    try:
        data_id = int(attributes["E2EDataID"].value)
    except (TypeError, ValueError):
        data_id = -1
    if not 0 <= data_id <= 0xFFFF:
        raise DbcError(f"{path}: message {name}: attribute E2EDataID must be 0..65535, got "
                       f"{attributes['E2EDataID'].value!r}")
    return msg


def _saturate(sig: cantools.database.can.Signal, value: float) -> float:
    """Clamp ``value`` to the signal's [minimum, maximum]; NaN becomes the minimum."""
    lo = sig.minimum if sig.minimum is not None else float("-inf")
    hi = sig.maximum if sig.maximum is not None else float("inf")
    value = float(value)
    if value != value:  # NaN: encode the minimum rather than fail; status says FAULT
        return lo
    if sig.scale == 1 and sig.offset == 0:
        value = round(value)
    return min(max(value, lo), hi)
