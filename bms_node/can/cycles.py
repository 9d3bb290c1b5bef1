"""Reassemble the BMS node's per-cycle frames (BMS_SOC, BMS_Model, BMS_Diag, BMS_DiagRx)
into one record per cycle, for monitors (``bms-node demo``) and tests.

The node sends the four frames of a cycle back to back, in that order, with the same alive
counter; a cycle is complete when its BMS_DiagRx arrives with BMS_SOC's counter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from bms_node.can.codec import DIAG_RX, OUTPUTS, SOC, TRUTH, BmsCodec, Status, counter_signal


@dataclass(frozen=True)
class Cycle:
    """One published cycle, in SI units (SOC fractions, V, Ω, s)."""

    timestamp: float  # bus timestamp of the BMS_SOC frame (s)
    counter: int
    status: Status
    soc: float
    soc_std: float
    wp: float
    up_v: float
    rp_ohm: float
    innovation_v: float
    rx_accepted: int
    step_time_s: float
    missed_cycles: int
    rejected: dict[str, int] = field(default_factory=dict)


class CycleAssembler:
    """Feed frames with :meth:`add`; it returns a :class:`Cycle` when one completes.

    Also remembers the latest SIM_Truth (``truth``) and counts frames that failed the
    E2E check (``bad_frames``) or came out of order (``broken_cycles``).
    """

    def __init__(self, codec: BmsCodec) -> None:
        self.codec = codec
        self.truth: tuple[float, float] | None = None  # (soc, up_v) of the latest SIM_Truth
        self.bad_frames = 0
        self.broken_cycles = 0
        self._parts: dict[str, tuple[float, dict[str, float]]] = {}

    def add(self, frame: can.Message) -> Cycle | None:
        """Take one frame (others than the BMS outputs and SIM_Truth are ignored)."""
        try:
            name, sig = self.codec.decode(frame)
        except ValueError:
            self.bad_frames += 1
            return None
        if name == TRUTH:
            self.truth = (sig["SOC_True"] / 100.0, sig["Up_True"] / 1000.0)
            return None
        if name not in OUTPUTS:
            return None
        if name == SOC:
            if self._parts:
                self.broken_cycles += 1
            self._parts = {}
        elif SOC not in self._parts or (self._parts[SOC][1][counter_signal(SOC)]
                                         != sig[counter_signal(name)]):
            self.broken_cycles += 1
            self._parts = {}
            return None
        self._parts[name] = (frame.timestamp, sig)
        if name != DIAG_RX or len(self._parts) != len(OUTPUTS):
            return None
        (ts, s), (_, m), (_, d), (_, r) = (self._parts[n] for n in OUTPUTS)
        self._parts = {}
        return Cycle(
            timestamp=ts, counter=int(s[counter_signal(SOC)]), status=Status(int(s["Status"])),
            soc=s["SOC"] / 100.0, soc_std=s["SOC_Std"] / 100.0, wp=s["Wp"],
            up_v=m["Up"] / 1000.0, rp_ohm=m["Rp"] / 1000.0, innovation_v=m["Innovation"] / 1000.0,
            rx_accepted=int(d["RxAccepted"]), step_time_s=d["StepTime"] * 1e-6,
            missed_cycles=int(d["MissedCycles"]),
            rejected={"dlc": int(r["RejDlc"]), "crc": int(r["RejCrc"]),
                      "counter": int(r["RejCounter"]), "range": int(r["RejRange"])})
