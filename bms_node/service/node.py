"""The estimator node's logic: measurement frames in, estimator steps, output frames out.

No bus and no clock of its own: :meth:`EstimatorNode.on_frame` and
:meth:`EstimatorNode.on_tick` take the frame and the monotonic time and return the frames
to send, so the same object runs under the daemon's event loop and in unit tests.

Timing model: one estimator step per accepted measurement sample, with Δt taken from the
measurement's own time base (alive-counter steps × ``sample_period_s``), never from the
wall clock. The wall clock only drives the watchdog (stale input, publishing while no
samples arrive) and bounds how much measurement time the estimator *corrects* with the
voltage: over any stretch of wall time at most ``timing.max_pace`` × that time +
``timing.pace_burst_s`` of it (a token bucket, refilled at ``max_pace`` per wall second,
capped at ``pace_burst_s``). A sample beyond the budget is "shed": counted as accepted and
as a missed cycle, nothing published, its voltage unused, but its time and its charge
kept: the shed samples since the last step are integrated by a time update without a
measurement (their charge at their mean current over their span, at most
``SHED_SPAN_MAX_S`` at a time, σ growing by the process noise over it) before the next
step, tick or snapshot. A frame with more waiting behind it (``newest`` False) leaves one
sample's budget for the newest, so a backlog steps its newest sample; once the backlog is
gone, only the budget decides, and shedding stops with it. Shedding and a second sender on
the ID (interleaved or repeated alive counters, see :mod:`bms_node.service.rx`) set the
status input conflict for ``CONFLICT_HOLD_S``; while a second sender is reported, a shed
frame is a duplicate and is dropped without its charge (each accepted sample counts one
period at most at real time).

Starts: a resumed state's SOC σ is widened by what the time off could have done (the cell's
largest current over that time: a pack can be charged or driven while the daemon is off); a
state so old that this reaches knowing nothing is not resumed. The estimator checks its SOC
against the rested voltage at every rest (its ``rest_check``,
:mod:`bms_node.estimation.rest`) and restarts or narrows it where that voltage says so;
the node logs each outcome that changes the SOC, and the first full check after a start
(of a resumed state, an estimate from the first voltage, a configured SOC) in any case.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

import can

from bms_node.can.bus import describe_error_frame
from bms_node.can.codec import (
    REJECT_REASONS,
    BmsCodec,
    DiagnosticsOut,
    EstimateOut,
    FrameError,
    Measurement,
    MeasurementDecoder,
    Status,
)
from bms_node.estimation.config import EstimatorConfig
from bms_node.estimation.rest import RestVerdict
from bms_node.model.params import CellParams
from bms_node.service.config import NodeConfig
from bms_node.service.logs import RateLimitedLog
from bms_node.service.rx import InputValidator
from bms_node.service.status import StatusLogic
from bms_node.service.watchdog import InputWatch

log = logging.getLogger(__name__)

#: a conflict (second sender, shedding) keeps the status input conflict this long (s)
CONFLICT_HOLD_S = 2.0
#: this many frames that look like a second sender's within SECOND_SENDER_WINDOW_S (wall
#: time) are reported as one (a single replayed frame or counter glitch is not)
SECOND_SENDER_FRAMES = 3
SECOND_SENDER_WINDOW_S = 1.0
#: while a second sender is reported, its counter offset looks like lost samples and a
#: stalled sender's catch-up like a skip ahead: each accepted sample counts one period and
#: measurement time runs at most at real time, ahead of it by at most this slack (s, the
#: arrival jitter of one sender)
SECOND_SENDER_SLACK_S = 0.3
#: SOC σ of knowing nothing (uniform on [0, 1]): a resumed state widened to this is dropped
UNIFORM_SOC_STD = math.sqrt(1.0 / 12.0)
#: shed samples are integrated in spans of at most this much measurement time (s; one
#: substep of the estimator's time update)
SHED_SPAN_MAX_S = 1.0


class Estimate(Protocol):
    """What an estimator step returns (SI units, SOC a fraction; read-only: a frozen
    dataclass fits)."""

    @property
    def soc(self) -> float: ...
    @property
    def soc_std(self) -> float: ...
    @property
    def up_v(self) -> float: ...
    @property
    def wp(self) -> float: ...
    @property
    def rp_ohm(self) -> float: ...
    @property
    def innovation_v(self) -> float: ...
    @property
    def model_mismatch_v(self) -> float:
        """V beyond the model error the model allows for; 0: consistent."""
        ...
    @property
    def rb_scale(self) -> float:
        """Factor on the cell file's Rb from online ohmic tracking (1: none)."""
        ...
    @property
    def rest(self) -> RestVerdict | None:
        """The rest check made before this step's update (None: none was due)."""
        ...


class Estimator(Protocol):
    """The part of :func:`bms_node.estimation.make_estimator`'s result the node (and the
    daemon's resume check) uses."""

    cell: CellParams
    config: EstimatorConfig

    def step(self, current_a: float, voltage_v: float, dt_s: float) -> Estimate: ...

    def predict_only(self, current_a: float, dt_s: float) -> Estimate: ...

    def init_from_voltage(self, voltage_v: float) -> object: ...

    def widen_soc(self, extra_std: float) -> None: ...

    def snapshot(self) -> dict: ...

    def restore(self, snapshot: dict) -> None: ...


@dataclass
class Diagnostics:
    """Cumulative counters of the node (published in BMS_Diag / BMS_DiagRx)."""

    rx_accepted: int = 0
    bus_errors: int = 0  # SocketCAN error frames (bus-off, error passive, ...): not input
    missed_cycles: int = 0
    shed: int = 0  # accepted samples dropped beyond timing.max_pace (also missed cycles)
    second_sender_frames: int = 0  # frames rejected as "counter" that look like a 2nd sender's
    step_time_s: float = 0.0
    rejected: Counter = field(default_factory=Counter)

    def snapshot(self) -> DiagnosticsOut:
        """The counters as the codec publishes them."""
        return DiagnosticsOut(self.rx_accepted, self.step_time_s, self.missed_cycles,
                              {r: self.rejected[r] for r in REJECT_REASONS})


class EstimatorNode:
    """Turns PACK_Measurement frames into BMS output frames.

    :param estimator: a fresh estimator, made with ``cfg.initial_soc``. If that is None, the
        first accepted sample initializes it from its voltage (OCV) before the first step.
    :param start_s: monotonic time at start (the watchdog counts staleness from it).
    :param decoder: where input samples come from (default ``codec``: PACK_Measurement; a
        signal map's :class:`~bms_node.can.signal_map.MappedInput` gives one cell's values).
    """

    def __init__(self, estimator: Estimator, codec: BmsCodec, cfg: NodeConfig,
                 start_s: float, decoder: MeasurementDecoder | None = None) -> None:
        self.estimator = estimator
        self.codec = codec
        self.cfg = cfg
        self.validator = InputValidator(decoder or codec, cfg.input_limits,
                                        cfg.timing.max_counter_jump, cfg.timing.sample_period_s)
        self.diag = Diagnostics()
        self.status_logic = StatusLogic(cfg.status.tracking_soc_std)
        self.status = Status.INITIALIZING
        self.initialized = False
        self.fault = False
        self.mismatch = False
        self.estimate = EstimateOut(Status.INITIALIZING,
                                    cfg.initial_soc if cfg.initial_soc is not None else 0.0,
                                    1.0, 0.0, 0.0, 0.0, 0.0)
        self._needs_voltage_init = cfg.initial_soc is None
        # the estimator as made: a re-initialization after a failed step starts from it,
        # so nothing the failure (or a resumed state) left behind survives it
        self._fresh = estimator.snapshot()
        # what the first full rest check after the start checks (for its log line), or
        # None once it is done
        self._rest_check: str | None = ("estimate from the first voltage"
                                        if cfg.initial_soc is None else "configured SOC")
        self._sample_index = -1  # of the last accepted sample, counted in sample periods
        self._watch = InputWatch(cfg.timing, start_s, log)
        self._credit_s = cfg.timing.pace_burst_s  # measurement time the pace still allows
        self._credit_at_s = start_s
        self._conflict_until_s = -math.inf
        self._second_sender_until_s = -math.inf
        self._foreign_seen = 0  # validator.foreign_frames already looked at
        self._foreign_times: list[float] = []  # the last SECOND_SENDER_FRAMES of them
        self._shedding_until_s = -math.inf
        self._shed_span_s = 0.0  # measurement time of the shed samples not yet integrated
        self._shed_charge_c = 0.0  # their charge (A·s, calibrated current)
        self._log = RateLimitedLog(log)  # rejections, bus errors, model mismatch

    # --- events -----------------------------------------------------------------------
    def on_frame(self, frame: can.Message, now_s: float,
                 newest: bool = True) -> list[can.Message]:
        """Handle a frame from the bus; returns the frames to publish (empty if rejected).

        :param newest: False if more frames already wait behind this one (the daemon's
            receive batch): such a frame is stepped only if the pace budget still holds one
            more sample after it (for the newest), else shed.

        A SocketCAN error frame (the controller's report of bus-off, error passive, ...) is
        not an input frame: it is counted in ``diag.bus_errors`` and logged (rate-limited).
        """
        if frame.is_error_frame:
            self.diag.bus_errors += 1
            self._log.warning("bus-error", f"CAN error frame: {describe_error_frame(frame)}",
                              now_s)
            return []
        try:
            sample, periods = self.validator.accept(frame)
        except FrameError as exc:
            self.diag.rejected[exc.reason] += 1
            self._watch.rejected_since_valid = True
            if self.validator.foreign_frames != self._foreign_seen:
                self._second_sender(now_s, str(exc))
            self._log.warning(exc.reason, f"rejected input frame ({exc.reason}): {exc}", now_s)
            return []
        self._watch.valid(now_s)
        timing = self.cfg.timing
        # the pace budget: measurement time may not run ahead of wall time × max_pace
        pace, burst_s = timing.max_pace, timing.pace_burst_s
        second_sender = now_s < self._second_sender_until_s
        if second_sender:
            periods = 1
            pace, burst_s = min(pace, 1.0), min(burst_s, SECOND_SENDER_SLACK_S)
        self.diag.rx_accepted += 1
        self.diag.missed_cycles += periods - 1
        period = timing.sample_period_s
        credit = min(self._credit_s + pace * (now_s - self._credit_at_s), burst_s)
        self._credit_at_s = now_s
        dt_budget = periods * period
        if dt_budget + (0.0 if newest else period) > credit + 1e-9:
            self._credit_s = credit
            self._shed(now_s, pace)
            if not second_sender:  # a real sample: its time and charge still count
                dt_s = self._advance(periods)
                current_a = self.cfg.current_sensor.true_current_a(sample.current_a)
                self._shed_span_s += dt_s
                self._shed_charge_c += current_a * dt_s
                if self._shed_span_s >= SHED_SPAN_MAX_S - 1e-9:
                    self._integrate_shed()
            return []
        self._credit_s = credit - dt_budget
        self._integrate_shed()
        self._step(sample, self._advance(periods), now_s)
        self._watch.tick_publishing = False
        return self._publish(now_s, stale=False)

    def _advance(self, periods: int) -> float:
        """Count ``periods`` more sample periods; the Δt (s) to the previous sample."""
        # sample time t = (sample index) × period, Δt = t_k − t_(k−1): the same floats as
        # a recording's time_s = k × period gives bms-node evaluate, so both agree exactly
        period = self.cfg.timing.sample_period_s
        previous = self._sample_index
        self._sample_index += periods
        return (self._sample_index * period - previous * period) if previous >= 0 else period

    def on_tick(self, now_s: float, publish: bool = True) -> list[can.Message]:
        """Watchdog, every ``watchdog_period_s``: publish if the sample-driven publication
        has lapsed (with the input-stale status once ``stale_timeout_s`` has passed;
        :class:`bms_node.service.watchdog.InputWatch`).

        :param publish: False while there is no bus to publish on (no frames are encoded;
            the stale bookkeeping still runs).
        """
        self._integrate_shed()
        stale = self._watch.tick(now_s)
        if stale is None:
            return []
        if stale:
            if self.initialized:  # before the first sample no cycle is expected
                self.diag.missed_cycles += 1
            self.validator.resync()
        if not publish:
            return []
        self._watch.tick_publishing = True
        return self._publish(now_s, stale=stale)

    @property
    def sample_time_s(self) -> float:
        """Measurement time of the last accepted sample since start (s; -period before one)."""
        return self._sample_index * self.cfg.timing.sample_period_s

    @property
    def last_sample_s(self) -> float:
        """Monotonic time (s) the last sample was accepted (the start time before one)."""
        return self._watch.last_valid_s

    def publish_now(self, now_s: float) -> list[can.Message]:
        """This cycle's frames with the current estimate (e.g. the restored one at start)."""
        return self._publish(now_s, stale=self._watch.stale)

    def snapshot(self) -> dict:
        """JSON-able state to resume from (estimator snapshot + last estimate), up to the
        last accepted sample (shed ones integrated first)."""
        self._integrate_shed()
        e = self.estimate
        return {"estimator": self.estimator.snapshot(),
                "estimate": {"soc": e.soc, "soc_std": e.soc_std, "wp": e.wp, "up_v": e.up_v,
                             "rp_ohm": e.rp_ohm}}

    def restore(self, payload: dict, off_s: float) -> float:
        """Resume from :meth:`snapshot` output saved ``off_s`` wall seconds ago (negative:
        the clock went back, the time off is unknown). Returns the SOC σ added for it.

        While the daemon is off the pack may be charged or driven at up to the cell file's
        largest current |I|max: the SOC may have moved by up to a = |I|max × ``off_s`` /
        capacity, taken as uniform on ±a, so σ² grows by a²/3. A state whose σ would reach
        that of knowing nothing (1/√12: after about 7.5 min at 32 A on 8 Ah) is not resumed.

        :raises ValueError: it does not fit or is too old (the node is unchanged then).
        """
        try:
            e = payload["estimate"]
            values = [float(e[k]) for k in ("soc", "soc_std", "wp", "up_v", "rp_ohm")]
            snapshot = payload["estimator"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"node snapshot malformed ({exc!r})") from None
        if not all(math.isfinite(v) for v in values) or not 0.0 <= values[0] <= 1.0:
            raise ValueError(f"node snapshot: implausible estimate {values}")
        cell = self.estimator.cell
        current_a = max(-cell.limits.current_min_a, cell.limits.current_max_a)
        if not 0.0 <= off_s < math.inf:
            raise ValueError(f"node snapshot: saved {-off_s:.0f} s in the future by the wall "
                             "clock: the time off is unknown, the pack may have been charged "
                             "or discharged since")
        moved = min(1.0, current_a * off_s / cell.capacity_c)
        extra = moved / math.sqrt(3.0)
        soc_std = math.hypot(values[1], extra)
        if soc_std >= UNIFORM_SOC_STD:
            raise ValueError(f"node snapshot: saved {off_s:.0f} s ago; at up to "
                             f"{current_a:.3g} A the pack may have been charged or "
                             f"discharged by {100 * moved:.0f} % since")
        self.estimator.restore(snapshot)
        if extra > 0.0:
            self.estimator.widen_soc(extra)
        soc, _, wp, up_v, rp_ohm = values  # the saved estimate with the widened SOC σ
        self.estimate = EstimateOut(Status.TRACKING, soc, soc_std, wp, up_v, rp_ohm, 0.0)
        self.initialized = True
        self._needs_voltage_init = False
        self._rest_check = "resumed state"
        return extra

    def summary(self) -> str:
        """One line of the counters, for the log at exit."""
        d = self.diag
        rejected = ", ".join(f"{r} {d.rejected[r]}" for r in REJECT_REASONS)
        return (f"accepted {d.rx_accepted}, rejected: {rejected}; missed cycles "
                f"{d.missed_cycles} (shed beyond the pace {d.shed}); second-sender frames "
                f"{d.second_sender_frames}; bus error frames {d.bus_errors}; measurement "
                f"time {max(0.0, self.sample_time_s):.1f} s; last SOC "
                f"{100 * self.estimate.soc:.2f} % ({self.status.name})")

    # --- internals --------------------------------------------------------------------
    def _second_sender(self, now_s: float, what: str) -> None:
        """A frame looked like another sender's; several within a second are a conflict."""
        self._foreign_seen = self.validator.foreign_frames
        self.diag.second_sender_frames += 1
        times = self._foreign_times
        times.append(now_s)
        if len(times) > SECOND_SENDER_FRAMES:
            del times[0]
        if len(times) == SECOND_SENDER_FRAMES and now_s - times[0] <= SECOND_SENDER_WINDOW_S:
            if now_s >= self._conflict_until_s:
                log.warning("input conflict: %d frames in %.2f s look like a second sender on "
                            "PACK_Measurement (last: %s); using the first counter sequence "
                            "only, one period per sample, at most real time", SECOND_SENDER_FRAMES,
                            now_s - times[0], what)
            self._conflict_until_s = max(self._conflict_until_s, now_s + CONFLICT_HOLD_S)
            self._second_sender_until_s = now_s + CONFLICT_HOLD_S

    def _shed(self, now_s: float, pace: float) -> None:
        """Count an accepted sample beyond the pace budget (``pace`` × wall time) as shed:
        no step, no voltage update, nothing published (the caller keeps its charge)."""
        self.diag.shed += 1
        self.diag.missed_cycles += 1
        if now_s >= self._shedding_until_s:
            log.warning("input conflict: measurement frames faster than %g x real time "
                        "(%s): samples beyond it are integrated without their voltage, "
                        "stepping the newest of a backlog", pace,
                        "timing.max_pace" if pace == self.cfg.timing.max_pace
                        else "a second sender: its frames dropped")
        self._shedding_until_s = now_s + CONFLICT_HOLD_S
        self._conflict_until_s = max(self._conflict_until_s, now_s + CONFLICT_HOLD_S)

    def _integrate_shed(self) -> None:
        """Advance the estimator over the shed samples not yet integrated: a time update
        without a measurement at their mean (calibrated) current over their span, so their
        charge counts and the SOC σ grows by the process noise over it. Before the
        estimator has a SOC (a start or re-initialization from the voltage still to come)
        there is nothing to advance."""
        span_s, charge_c = self._shed_span_s, self._shed_charge_c
        self._shed_span_s = self._shed_charge_c = 0.0
        if span_s <= 0.0 or (not self.initialized and self._needs_voltage_init):
            return
        try:
            out = self.estimator.predict_only(charge_c / span_s, span_s)
            values = (out.soc, out.soc_std, out.wp, out.up_v, out.rp_ohm)
            if not all(math.isfinite(v) for v in values):
                raise FloatingPointError(f"non-finite estimate {values}")
        except Exception as exc:  # as for a failing step: FAULT, re-init from the voltage
            log.error("estimator time update over %.2f s of shed samples failed: %s",
                      span_s, exc)
            self.fault = True
            self.initialized = False
            self._needs_voltage_init = True
            return
        self.estimate = EstimateOut(self.estimate.status, *values, 0.0)

    def _step(self, sample: Measurement, dt_s: float, now_s: float) -> None:
        est = self.estimator
        current_a = self.cfg.current_sensor.true_current_a(sample.current_a)
        start = time.perf_counter()
        try:
            if not self.initialized and self._needs_voltage_init:
                if self.fault:
                    est.restore(self._fresh)
                est.init_from_voltage(sample.voltage_v)
            out = est.step(current_a, sample.voltage_v, dt_s)
            values = (out.soc, out.soc_std, out.wp, out.up_v, out.rp_ohm, out.innovation_v)
            if not all(math.isfinite(v) for v in values):
                raise FloatingPointError(f"non-finite estimate {values}")
        except Exception as exc:  # the daemon must survive a failing step: FAULT, re-init
            log.error("estimator step failed on sample %s: %s", sample, exc)
            self.fault = True
            self.initialized = False
            self._needs_voltage_init = True
            return
        finally:
            self.diag.step_time_s = time.perf_counter() - start
        if self.fault:
            log.info("estimator re-initialized from voltage %.3f V", sample.voltage_v)
        self.fault = False
        if out.rest is not None:
            self._log_rest(out.rest)
        mismatch = out.model_mismatch_v > 0.0
        if mismatch and not self.mismatch:
            self._log.warning(
                "mismatch", f"model mismatch: the voltage is {1000 * out.model_mismatch_v:.0f} mV "
                "further from the cell model than it allows for (aged cell, wrong cell file?); "
                + (f"ohmic resistance {out.rb_scale:.2f}x the cell file's; "
                   if out.rb_scale != 1.0 else "")
                + f"SOC 1σ widened to {100 * out.soc_std:.1f} %", now_s)
        self.mismatch = mismatch
        self.initialized = True
        self.estimate = EstimateOut(Status.TRACKING, *values)

    def _log_rest(self, verdict: RestVerdict) -> None:
        """Log a rest check: a restart as a warning, a narrowing, and the first full check
        after a start, as info (later agreements at debug level)."""
        what = self._rest_check or "the estimate"
        detail = verdict.describe()
        if verdict.outcome == "restart":
            log.warning("%s contradicts the rested voltage: %s; restarting the SOC on that "
                        "range", what, detail)
        elif verdict.outcome == "narrow":
            log.info("%s agrees with the rested voltage, which narrows it: %s; SOC now within "
                     "%.1f-%.1f %%", what, detail, 100 * verdict.soc_band[0],
                     100 * verdict.soc_band[1])
        else:
            (log.info if self._rest_check else log.debug)(
                "%s agrees with the rested voltage: %s", what, detail)
        if verdict.final:
            self._rest_check = None

    def _publish(self, now_s: float, stale: bool) -> list[can.Message]:
        self.status = self.status_logic.update(
            fault=self.fault, stale=stale,
            rejected_while_stale=self._watch.rejected_since_valid,
            initialized=self.initialized, soc_std=self.estimate.soc_std,
            mismatch=self.mismatch, conflict=now_s < self._conflict_until_s)
        self._watch.last_publish_s = now_s
        est = self.estimate
        out = EstimateOut(self.status, est.soc, est.soc_std, est.wp, est.up_v, est.rp_ohm,
                          est.innovation_v)
        return self.codec.encode_outputs(out, self.diag.snapshot())
