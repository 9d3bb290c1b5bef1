"""The temperature frames of ``dbc/bms.dbc``: pack and cell temperatures in, the
temperatures the estimator used out, the simulator's true cell temperatures.

One sample's temperatures are PACK_Temperature (lowest, highest and ambient reading, sensor
count) plus PACK_CellTemperature frames, four cells each (multiplexer ``CellT_Group`` g:
cells 4g+1..4g+4), all carrying the sample's alive counter; BMS_Temperature reports what
the parameters were looked up at (:mod:`bms_node.estimation.temperature_input` chooses
it); SIM_ThermalTruth carries the simulator's true cell temperatures. Temperatures in °C
(0.1 K, −40 … +164.7 °C on the bus); cells 1-based on the bus, 0-based here. E2E as every
frame of the DBC. No plausibility here: a decoded reading is what the sensor sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from bms_node.can.codec import BmsCodec, DbcError, FrameError, counter_signal
from bms_node.can.pack_codec import CellGroup, groups

PACK_TEMPERATURE = "PACK_Temperature"
CELL_TEMPERATURE = "PACK_CellTemperature"
BMS_TEMPERATURE = "BMS_Temperature"
THERMAL_TRUTH = "SIM_ThermalTruth"
TEMPERATURE_CELLS = 4  # cells per PACK_CellTemperature and SIM_ThermalTruth frame
_GROUP = {CELL_TEMPERATURE: ("CellT_Group", "T"), THERMAL_TRUTH: ("ThermTruth_Group", "T_True")}


@dataclass(frozen=True)
class PackTemperature:
    """PACK_Temperature: lowest, highest and ambient reading (°C), sensor count."""

    counter: int
    min_c: float
    max_c: float
    ambient_c: float
    sensors: int


@dataclass(frozen=True)
class TemperatureUsed:
    """BMS_Temperature: the lowest and highest temperature used (°C), the worst input
    status (:data:`bms_node.estimation.temperature_input.STATUS_NAMES`) and how many cells
    ran on a substitute."""

    min_c: float
    max_c: float
    status: int
    substituted: int


class TemperatureCodec(BmsCodec):
    """Encode and decode the temperature frames for a pack of ``cells`` cells (1: one cell).

    :raises DbcError: the DBC lacks a temperature message or a cell's signal.
    """

    def __init__(self, cells: int, dbc_path: str | Path | None = None) -> None:
        names = (PACK_TEMPERATURE, CELL_TEMPERATURE, BMS_TEMPERATURE, THERMAL_TRUTH)
        super().__init__(dbc_path, names)
        if cells < 1:
            raise DbcError(f"a pack needs at least 1 cell, got {cells}")
        self.cells = cells
        for name, (_, suffix) in _GROUP.items():
            if f"Cell{cells}_{suffix}" not in self._signals[name]:
                raise DbcError(f"{self.path}: message {name} has no signal Cell{cells}_{suffix}:"
                               f" the DBC does not carry {cells} cells")

    def encode_pack_temperature(self, counter: int, t: PackTemperature | None = None, *,
                                readings_c: np.ndarray | None = None,
                                ambient_c: float = float("nan")) -> can.Message:
        """PACK_Temperature of one sample: from ``t``, or summarizing ``readings_c``."""
        if t is None:
            assert readings_c is not None
            values = np.asarray(readings_c, dtype=float)
            t = PackTemperature(counter, float(values.min()), float(values.max()), ambient_c,
                                len(values))
        return self.encode(PACK_TEMPERATURE, {"PackT_Min": t.min_c, "PackT_Max": t.max_c,
                                              "PackT_Ambient": t.ambient_c,
                                              "PackT_Sensors": t.sensors}, counter)

    def decode_pack_temperature(self, frame: can.Message) -> PackTemperature:
        """Check and decode PACK_Temperature. :raises FrameError:"""
        s = self._decode_as(frame, PACK_TEMPERATURE)
        return PackTemperature(int(s[counter_signal(PACK_TEMPERATURE)]), float(s["PackT_Min"]),
                               float(s["PackT_Max"]), float(s["PackT_Ambient"]),
                               int(s["PackT_Sensors"]))

    def encode_cell_temperatures(self, counter: int, temperatures_c: np.ndarray | list[float]
                                 ) -> list[can.Message]:
        """The PACK_CellTemperature frames of one sample (°C, cell order)."""
        return self._encode_groups(CELL_TEMPERATURE, counter, temperatures_c)

    def decode_cell_temperatures(self, frame: can.Message) -> CellGroup:
        """Check and decode one PACK_CellTemperature frame (°C). :raises FrameError:"""
        return self._decode_group(frame, CELL_TEMPERATURE)

    def encode_thermal_truth(self, counter: int, temperatures_c: np.ndarray | list[float]
                             ) -> list[can.Message]:
        """The SIM_ThermalTruth frames of one sample (true °C, cell order)."""
        return self._encode_groups(THERMAL_TRUTH, counter, temperatures_c)

    def decode_thermal_truth(self, frame: can.Message) -> CellGroup:
        """Check and decode one SIM_ThermalTruth frame (°C). :raises FrameError:"""
        return self._decode_group(frame, THERMAL_TRUTH)

    def encode_temperature_used(self, used: TemperatureUsed, timestamp: float = 0.0
                                ) -> can.Message:
        """BMS_Temperature, with this codec's next alive counter."""
        return self.encode(BMS_TEMPERATURE, {"BmsT_UsedMin": used.min_c,
                                             "BmsT_UsedMax": used.max_c,
                                             "BmsT_Status": used.status,
                                             "BmsT_Substituted": used.substituted},
                           timestamp=timestamp)

    def decode_temperature_used(self, frame: can.Message) -> TemperatureUsed:
        """Check and decode BMS_Temperature. :raises FrameError:"""
        s = self._decode_as(frame, BMS_TEMPERATURE)
        return TemperatureUsed(float(s["BmsT_UsedMin"]), float(s["BmsT_UsedMax"]),
                               int(s["BmsT_Status"]), int(s["BmsT_Substituted"]))

    # --- internals --------------------------------------------------------------------
    def _decode_as(self, frame: can.Message, name: str) -> dict[str, float]:
        got, s = self.decode(frame)
        if got != name:
            raise FrameError("dlc", f"frame 0x{frame.arbitration_id:X} is {got}, not {name}")
        return s

    def _encode_groups(self, name: str, counter: int, values: np.ndarray | list[float]
                       ) -> list[can.Message]:
        values = [float(v) for v in values]
        if len(values) != self.cells:
            raise ValueError(f"{name}: expected {self.cells} temperatures, got {len(values)}")
        group, suffix = _GROUP[name]
        frames = []
        for g in range(groups(self.cells, TEMPERATURE_CELLS)):
            signals: dict[str, float] = {group: g}
            for n in range(TEMPERATURE_CELLS * g, TEMPERATURE_CELLS * (g + 1)):
                # slots past the pack: the signal's minimum
                signals[f"Cell{n + 1}_{suffix}"] = values[n] if n < self.cells else -40.0
            frames.append(self.encode(name, signals, counter))
        return frames

    def _decode_group(self, frame: can.Message, name: str) -> CellGroup:
        s = self._decode_as(frame, name)
        group, suffix = _GROUP[name]
        g = int(s[group])
        first = TEMPERATURE_CELLS * g
        if first >= self.cells:
            raise FrameError("range", f"{name}: group {g} (cells {first + 1}..) beyond the "
                             f"pack's {self.cells} cells")
        last = min(first + TEMPERATURE_CELLS, self.cells)
        return CellGroup(int(s[counter_signal(name)]), first,
                         tuple(float(s[f"Cell{n + 1}_{suffix}"]) for n in range(first, last)))
