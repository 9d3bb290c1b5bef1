"""Input acceptance: which measurement frames the estimator may use, and why others not.

Checks in order: length/RTR ("dlc") and E2E CRC ("crc") in the codec (a valid CRC over the
never-sent counter value 15 is "counter"), then the value range ("range", which includes two
plausibility checks against the last accepted sample: a voltage step larger than
``voltage_step_v`` + ``step_resistance_ohm`` × |ΔI|, and a current step the voltage did not
follow, i.e. ΔV in the direction of ΔI smaller than ``current_step_min_ohm`` × |ΔI| −
``current_step_tolerance_v``: every real current step moves the terminal voltage through the
ohmic resistance at once, a sensor dropout to 0 A or a doubled reading does not; both
allowances widen with the counter gap to that sample by ``voltage_drift_v_per_s`` per second
of gap), then the alive counter ("counter": repeated, jumped by more than
``max_counter_jump``, or continuing a second, interleaved counter sequence).

A frame whose values fail changes no counter state: an 8-bit CRC passes one random frame in
256, so a frame with implausible values is taken for noise, not for a sample of our sender,
and cannot move the counter reference (a flood of random frames on the ID used to move it
and cost real samples). One bad value of the real sender still costs one sample: the next
frame counts the gap from the last accepted one (up to ``max_counter_jump``).

Counter jumps do not clear anything: a jumped counter with plausible values is remembered as
a second sequence. If the next frame continues it and no frame of the first sequence came in
between, the sender really skipped ahead (lost samples): the second sequence becomes the
reference and its frame is accepted (the periods since the jumped frame; the plausibility
reference is kept). If frames of both sequences keep coming, a second sender shares the ID:
the first sequence is kept, the other one's frames are rejected as "counter", and each of
them (and each repeated counter) counts in :attr:`InputValidator.foreign_frames`, which the
node turns into a reported fault. A frame with implausible values whose counter does not
follow the last frame seen is noted in :attr:`InputValidator.off_sequence` (noise, or a
second sender with other values). :meth:`InputValidator.resync` (after a stale period)
forgets all references, so a real change during a gap is accepted.
"""

from __future__ import annotations

import dataclasses

import can

from bms_node.can import e2e
from bms_node.can.codec import FrameError, Measurement, MeasurementDecoder
from bms_node.service.config import InputLimits


def pack_limits(limits: InputLimits, cells: int) -> InputLimits:
    """Per-cell ``limits`` for the pack voltage of ``cells`` series cells (× the count)."""
    n = cells
    return dataclasses.replace(
        limits, voltage_min_v=n * limits.voltage_min_v, voltage_max_v=n * limits.voltage_max_v,
        voltage_step_v=n * limits.voltage_step_v,
        step_resistance_ohm=n * limits.step_resistance_ohm,
        current_step_min_ohm=n * limits.current_step_min_ohm,
        current_step_tolerance_v=n * limits.current_step_tolerance_v,
        voltage_drift_v_per_s=n * limits.voltage_drift_v_per_s)


class InputValidator:
    """Stateful checker of PACK_Measurement frames.

    :meth:`accept` returns the sample and how many sample periods it covers (1 normally,
    more when the counter shows lost samples), or raises :class:`FrameError`.
    """

    def __init__(self, codec: MeasurementDecoder, limits: InputLimits, max_counter_jump: int,
                 sample_period_s: float = 0.1) -> None:
        self.codec = codec
        self.limits = limits
        self.max_counter_jump = max_counter_jump
        self._drift_per_step_v = limits.voltage_drift_v_per_s * sample_period_s
        self._last_counter: int | None = None
        self._alt_counter: int | None = None  # a sequence that left the window (a jump)
        self._primary_since_alt = False  # a frame of the reference sequence came since
        self._last_sample: Measurement | None = None
        self._last_seen: int | None = None  # the counter of the last decoded frame
        #: the counter of the last frame if its values failed and it did not follow the
        #: frame seen before it (one sender's bad sample does): noise, or a second sender
        #: with other values, which a pack's cell frames of that counter tell apart
        self.off_sequence: int | None = None
        #: frames that look like another sender's: repeated counters, frames continuing a
        #: second counter sequence while the first one goes on (cumulative)
        self.foreign_frames = 0

    def resync(self) -> None:
        """Forget the counter and sample references (after a stale period the gap is
        unknown)."""
        self._last_counter = None
        self._alt_counter = None
        self._last_sample = None
        self._last_seen = None

    def accept(self, frame: can.Message) -> tuple[Measurement, int]:
        """Check ``frame``; return (sample, sample periods since the previous accepted one).

        :raises FrameError: with ``reason`` dlc, crc, range or counter.
        """
        m = self.codec.decode_measurement(frame)
        seen, self._last_seen = self._last_seen, m.counter
        self.off_sequence = None
        try:
            self._check_values(m)
        except FrameError:
            if seen is not None and not 1 <= e2e.counter_delta(seen, m.counter) <= \
                    self.max_counter_jump:
                self.off_sequence = m.counter
            raise
        last_counter = self._last_counter
        if last_counter is None:
            periods = 1
        else:
            periods = e2e.counter_delta(last_counter, m.counter)
            if periods == 0:
                self.foreign_frames += 1
                raise FrameError("counter", f"PACK_Measurement: alive counter {m.counter} "
                                 "repeated")
            if periods > self.max_counter_jump:
                periods = self._off_sequence(m.counter, periods)
            else:
                self._primary_since_alt = True
        self._last_counter = m.counter
        self._last_sample = m
        return m, periods

    def _check_values(self, m: Measurement) -> None:
        """Range, then plausibility against the last accepted sample. :raises FrameError:"""
        lim = self.limits
        if not lim.current_min_a <= m.current_a <= lim.current_max_a:
            raise FrameError("range", f"PACK_Measurement: current {m.current_a} A outside "
                             f"[{lim.current_min_a}, {lim.current_max_a}]")
        if not lim.voltage_min_v <= m.voltage_v <= lim.voltage_max_v:
            raise FrameError("range", f"PACK_Measurement: voltage {m.voltage_v} V outside "
                             f"[{lim.voltage_min_v}, {lim.voltage_max_v}]")
        last = self._last_sample
        if last is None:
            return
        d_i = m.current_a - last.current_a
        d_v = m.voltage_v - last.voltage_v
        # the reference may be several samples old (rejected or lost ones in between): the
        # cell may have drifted by that much more
        gap = e2e.counter_delta(last.counter, m.counter) or e2e.COUNTER_MODULO
        drift = self._drift_per_step_v * (gap - 1)
        allowed = lim.voltage_step_v + drift + lim.step_resistance_ohm * abs(d_i)
        if abs(d_v) > allowed:
            raise FrameError("range", f"PACK_Measurement: implausible voltage step "
                             f"{last.voltage_v} -> {m.voltage_v} V with current "
                             f"{last.current_a} -> {m.current_a} A (max {allowed:.3f} V)")
        follow = d_v if d_i >= 0.0 else -d_v  # the voltage's move along the current's
        needed = lim.current_step_min_ohm * abs(d_i) - lim.current_step_tolerance_v - drift
        if follow < needed:
            raise FrameError("range", f"PACK_Measurement: implausible current step "
                             f"{last.current_a} -> {m.current_a} A with voltage "
                             f"{last.voltage_v} -> {m.voltage_v} V (a real step moves "
                             f"the voltage by at least {needed:.3f} V its way)")

    def _off_sequence(self, counter: int, delta: int) -> int:
        """A counter outside the reference's window: a jump, or a second sender. Returns the
        periods to count if the frame is accepted (the sender skipped ahead) or raises."""
        alt = self._alt_counter
        ahead = None if alt is None else e2e.counter_delta(alt, counter)
        if ahead is not None and 1 <= ahead <= self.max_counter_jump:
            if not self._primary_since_alt:  # the old sequence stopped: the sender skipped
                # ahead; periods count from the jumped frame (how many samples were lost
                # before it is unknown, as after a resync)
                self._alt_counter = None
                return ahead
            self._alt_counter = counter
            self._primary_since_alt = False
            self.foreign_frames += 1
            raise FrameError("counter", f"PACK_Measurement: alive counter {counter} continues "
                             f"a second counter sequence interleaved with this one (at "
                             f"{self._last_counter}): a second sender?")
        self._alt_counter = counter
        self._primary_since_alt = False
        raise FrameError("counter", f"PACK_Measurement: alive counter jumped by {delta} "
                         f"(max {self.max_counter_jump}) to {counter}")
