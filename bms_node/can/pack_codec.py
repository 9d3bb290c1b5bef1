"""The pack's frames: per-cell voltages in, per-cell and pack SOC out (``dbc/bms.dbc``).

One pack sample is PACK_Measurement (pack current, pack voltage) plus PACK_CellVoltage
frames, three cells each (multiplexer ``CellV_Group`` g: cells 3g+1..3g+3), all carrying
the sample's alive counter. The outputs of one cycle are BMS_PackSOC, BMS_PackLimits and
BMS_CellSOC frames (two cells each), then BMS_Diag and BMS_DiagRx as for one cell.
SIM_CellTruth carries the simulator's true cell SOCs (two cells per frame). Cells are
numbered from 1 on the bus and from 0 in the arrays here. E2E as every frame of the DBC.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import numpy as np

from bms_node.can.codec import (
    BmsCodec,
    DbcError,
    DiagnosticsOut,
    FrameError,
    Status,
    counter_signal,
)

CELL_VOLTAGE = "PACK_CellVoltage"
CELL_TRUTH = "SIM_CellTruth"
PACK_SOC = "BMS_PackSOC"
PACK_LIMITS = "BMS_PackLimits"
CELL_SOC = "BMS_CellSOC"
VOLTAGE_CELLS = 3  # cells per PACK_CellVoltage frame
SOC_CELLS = 2  # cells per BMS_CellSOC and SIM_CellTruth frame
_GROUP = {CELL_VOLTAGE: "CellV_Group", CELL_TRUTH: "CellTruth_Group", CELL_SOC: "CellSOC_Group"}


@dataclass(frozen=True)
class CellGroup:
    """One multiplexed frame's cells: ``first`` (0-based) and its values (SI: V, or SOC
    as a fraction), with the sample's alive counter."""

    counter: int
    first: int
    values: tuple[float, ...]


@dataclass(frozen=True)
class PackOut:
    """What the pack estimator publishes each cycle (SOC as fractions, cells 0-based)."""

    status: Status
    soc: float
    soc_std: float
    min_cell: int
    max_cell: int
    cell_soc: np.ndarray
    cell_soc_std: np.ndarray


def groups(cells: int, per_frame: int) -> int:
    """Frames needed for ``cells`` cells at ``per_frame`` per frame."""
    return -(-cells // per_frame)


class PackCodec(BmsCodec):
    """:class:`BmsCodec` plus the pack frames for a pack of ``cells`` series cells.

    :raises DbcError: the DBC lacks a pack message, or a cell signal for one of the cells.
    """

    def __init__(self, cells: int, dbc_path: str | Path | None = None) -> None:
        super().__init__(dbc_path, (CELL_VOLTAGE, CELL_TRUTH, PACK_SOC, PACK_LIMITS, CELL_SOC))
        if cells < 1:
            raise DbcError(f"a pack needs at least 1 cell, got {cells}")
        self.cells = cells
        for name, suffixes in ((CELL_VOLTAGE, ("V",)), (CELL_TRUTH, ("SOC_True",)),
                               (CELL_SOC, ("SOC", "SOC_Std"))):
            for suffix in suffixes:
                signal = f"Cell{cells}_{suffix}"
                if signal not in self._signals[name]:
                    raise DbcError(f"{self.path}: message {name} has no signal {signal}: the "
                                   f"DBC does not carry {cells} cells")

    # --- inputs -----------------------------------------------------------------------
    def encode_cell_voltages(self, counter: int, voltages_v: np.ndarray | list[float]
                             ) -> list[can.Message]:
        """The PACK_CellVoltage frames of one sample (cell voltages in V, cell order)."""
        return self._encode_groups(CELL_VOLTAGE, VOLTAGE_CELLS, counter,
                                   {"V": [float(v) for v in voltages_v]})

    def decode_cell_voltages(self, frame: can.Message) -> CellGroup:
        """Check and decode one PACK_CellVoltage frame (V). :raises FrameError:"""
        return self._decode_group(frame, CELL_VOLTAGE, VOLTAGE_CELLS, "V", 1.0)

    def encode_cell_truth(self, counter: int, soc: np.ndarray | list[float]
                          ) -> list[can.Message]:
        """The SIM_CellTruth frames of one sample (true SOC, fractions)."""
        return self._encode_groups(CELL_TRUTH, SOC_CELLS, counter,
                                   {"SOC_True": [100.0 * float(v) for v in soc]})

    def decode_cell_truth(self, frame: can.Message) -> CellGroup:
        """Check and decode one SIM_CellTruth frame (SOC fractions). :raises FrameError:"""
        return self._decode_group(frame, CELL_TRUTH, SOC_CELLS, "SOC_True", 0.01)

    # --- outputs ----------------------------------------------------------------------
    def encode_pack_outputs(self, out: PackOut, diag: DiagnosticsOut,
                            timestamp: float = 0.0) -> list[can.Message]:
        """One cycle: BMS_PackSOC, BMS_PackLimits, the BMS_CellSOC frames, BMS_Diag and
        BMS_DiagRx, each message with its own next alive counter."""
        soc = out.cell_soc
        frames = [
            self.encode(PACK_SOC, {"PackStatus": int(out.status), "PackSOC": 100.0 * out.soc,
                                   "PackSOC_Std": 100.0 * out.soc_std,
                                   "CellCount": self.cells}, timestamp=timestamp),
            self.encode(PACK_LIMITS, {"MinCellSOC": 100.0 * float(soc[out.min_cell]),
                                      "MaxCellSOC": 100.0 * float(soc[out.max_cell]),
                                      "MinCell": out.min_cell + 1,
                                      "MaxCell": out.max_cell + 1}, timestamp=timestamp),
        ]
        counter = self._counters[CELL_SOC].next()  # one counter for the cycle's cell frames
        frames += self._encode_groups(CELL_SOC, SOC_CELLS, counter, {
            "SOC": (100.0 * out.cell_soc).tolist(),
            "SOC_Std": (100.0 * out.cell_soc_std).tolist()}, timestamp)
        return frames + self.encode_diagnostics(diag, timestamp)

    # --- internals --------------------------------------------------------------------
    def _encode_groups(self, name: str, per_frame: int, counter: int,
                       columns: dict[str, list[float]], timestamp: float = 0.0
                       ) -> list[can.Message]:
        lengths = {len(v) for v in columns.values()}
        if lengths != {self.cells}:
            raise ValueError(f"{name}: expected {self.cells} values per signal, got "
                             f"{sorted(lengths)}")
        frames = []
        for g in range(groups(self.cells, per_frame)):
            signals: dict[str, float] = {_GROUP[name]: g}
            for n in range(per_frame * g, per_frame * (g + 1)):  # slots past the pack: 0
                for suffix, values in columns.items():
                    signals[f"Cell{n + 1}_{suffix}"] = values[n] if n < self.cells else 0.0
            frames.append(self.encode(name, signals, counter, timestamp))
        return frames

    def _decode_group(self, frame: can.Message, name: str, per_frame: int, suffix: str,
                      scale: float) -> CellGroup:
        try:
            got, s = self.decode(frame)
        except cantools.database.DecodeError as exc:  # a multiplexer value the DBC lacks
            raise FrameError("range", f"{name} (0x{frame.arbitration_id:X}): undecodable "
                             f"({exc}; data {bytes(frame.data).hex()})") from None
        if got != name:
            raise FrameError("dlc", f"frame 0x{frame.arbitration_id:X} is {got}, not {name}")
        g = int(s[_GROUP[name]])
        first = per_frame * g
        if first >= self.cells:
            raise FrameError("range", f"{name}: group {g} (cells {first + 1}..) beyond the "
                             f"pack's {self.cells} cells")
        last = min(first + per_frame, self.cells)
        values = tuple(scale * float(s[f"Cell{n + 1}_{suffix}"]) for n in range(first, last))
        return CellGroup(int(s[counter_signal(name)]), first, values)
