"""Input acceptance: which measurement frames the estimator may use, and why others not.

Checks in order: length/RTR ("dlc") and E2E CRC ("crc") in the codec, then the alive counter
("counter": repeated, or jumped by more than ``max_counter_jump``), then the value range
("range", which includes the plausibility check: a voltage step from the last accepted
sample larger than ``voltage_step_v`` + ``step_resistance_ohm`` × |ΔI|). A frame that passed
the CRC advances the counter reference even if its value is then rejected, so one bad value
costs one sample, not a counter resynchronisation. :meth:`InputValidator.resync` (after a
stale period) also forgets the last sample, so a real change during a gap is accepted.
"""

from __future__ import annotations

import can

from bms_node.can import e2e
from bms_node.can.codec import BmsCodec, FrameError, Measurement
from bms_node.service.config import InputLimits


class InputValidator:
    """Stateful checker of PACK_Measurement frames.

    :meth:`accept` returns the sample and how many sample periods it covers (1 normally,
    more when the counter shows lost samples), or raises :class:`FrameError`.
    """

    def __init__(self, codec: BmsCodec, limits: InputLimits, max_counter_jump: int) -> None:
        self.codec = codec
        self.limits = limits
        self.max_counter_jump = max_counter_jump
        self._last_counter: int | None = None
        self._pending_steps = 0
        self._last_sample: Measurement | None = None

    def resync(self) -> None:
        """Forget the counter and sample references (after a stale period the gap is
        unknown)."""
        self._last_counter = None
        self._pending_steps = 0
        self._last_sample = None

    def accept(self, frame: can.Message) -> tuple[Measurement, int]:
        """Check ``frame``; return (sample, sample periods since the previous accepted one).

        :raises FrameError: with ``reason`` dlc, crc, counter or range.
        """
        m = self.codec.decode_measurement(frame)
        if self._last_counter is None:
            delta = 1
        else:
            delta = e2e.counter_delta(self._last_counter, m.counter)
            if delta == 0:
                raise FrameError("counter", f"PACK_Measurement: alive counter {m.counter} "
                                 "repeated")
            if delta > self.max_counter_jump:
                self.resync()
                self._last_counter = m.counter
                raise FrameError("counter", f"PACK_Measurement: alive counter jumped by "
                                 f"{delta} (max {self.max_counter_jump}) to {m.counter}")
        self._last_counter = m.counter
        self._pending_steps += delta
        lim = self.limits
        if not lim.current_min_a <= m.current_a <= lim.current_max_a:
            raise FrameError("range", f"PACK_Measurement: current {m.current_a} A outside "
                             f"[{lim.current_min_a}, {lim.current_max_a}]")
        if not lim.voltage_min_v <= m.voltage_v <= lim.voltage_max_v:
            raise FrameError("range", f"PACK_Measurement: voltage {m.voltage_v} V outside "
                             f"[{lim.voltage_min_v}, {lim.voltage_max_v}]")
        last = self._last_sample
        if last is not None:
            allowed = lim.voltage_step_v + lim.step_resistance_ohm * abs(m.current_a
                                                                         - last.current_a)
            if abs(m.voltage_v - last.voltage_v) > allowed:
                raise FrameError("range", f"PACK_Measurement: implausible voltage step "
                                 f"{last.voltage_v} -> {m.voltage_v} V with current "
                                 f"{last.current_a} -> {m.current_a} A (max {allowed:.3f} V)")
        self._last_sample = m
        steps, self._pending_steps = self._pending_steps, 0
        return m, steps
