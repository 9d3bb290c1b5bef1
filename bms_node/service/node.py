"""The node's logic: input frames in, one kernel step per sample, output frames out.

One node for one cell and a pack of C cells (docs/guide/pack.md): the kernel
(:class:`~bms_node.estimation.kernel.PackEstimator`) behind a sample assembler
(:mod:`.samples`). No bus and no clock of its own: :meth:`Node.on_frame` and
:meth:`Node.on_tick` take the frame and the monotonic time and return the frames to send
(one cell: BMS_SOC, BMS_Model; a pack: BMS_PackSOC, BMS_PackLimits, BMS_CellSOC; then
BMS_Diag, BMS_DiagRx; then, given a state-of-power source and where the output DBC has
them, BMS_PowerLimits and BMS_PowerLimitsW per horizon), for the daemon,
``bms-node evaluate --cells`` and tests alike.

Timing (docs/guide/daemon.md): one step per accepted sample, Δt from the alive counter ×
``sample_period_s``. The wall clock drives the watchdog and a token bucket: at most
``max_pace`` × wall time + ``pace_burst_s`` of measurement time is corrected with voltages;
a sample beyond it is shed (accepted, a missed cycle, nothing published) but its time and
charge are integrated by a time update (spans of at most ``SHED_SPAN_MAX_S``) before the
next step, tick or snapshot; a sample with frames waiting behind it (``newest`` False)
leaves budget for the newest. Shedding and a second sender (:mod:`.rx`; a cell group
repeated within a sample) set input conflict for ``CONFLICT_HOLD_S``, and while a second
sender is reported each sample counts one period at real time at most (its shed frames
are dropped). Cells rejected by the assembler's checks set input invalid for
``CONFLICT_HOLD_S``; a sample left without voltages keeps its charge as a shed one; a cell
without a frame for ``DEAD_CELL_S`` is reported by number (input invalid while it lasts).

State of power (:mod:`.sop`): :meth:`Node.on_idle` (the daemon: its socket drained after
a sample) hands a snapshot of the kernel to a worker thread at most once per
``POWER_PERIOD_S``; every cycle sends the newest finished limits, none once they are older
than ``timing.power_max_age_s`` (from their snapshot), before a first result, after a
failed step or while it faults.

Starts: a resumed state's SOC σ widens by what the cell file's largest current could have
done in the time off (too old: not resumed). Rest checks are the kernel's; the node logs
each that changes a SOC, and the first full one after a start.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field

import can
import numpy as np

from bms_node.can.bus import describe_error_frame
from bms_node.can.codec import (
    REJECT_REASONS,
    BmsCodec,
    DbcError,
    DiagnosticsOut,
    EstimateOut,
    FrameError,
    MeasurementDecoder,
    Status,
)
from bms_node.can.pack_codec import PackCodec, PackOut
from bms_node.can.power import MESSAGES as POWER_MESSAGES
from bms_node.can.power import encode_power_limits
from bms_node.estimation.kernel import PackEstimate, PackEstimator
from bms_node.estimation.pack import PackSoc, pack_soc
from bms_node.estimation.rest import AGREE, NARROW, RESTART, RestVerdicts
from bms_node.service.config import NodeConfig
from bms_node.service.logs import RateLimitedLog
from bms_node.service.rx import InputValidator, pack_limits
from bms_node.service.samples import CellGroups, OneCell, Sample, cell_numbers
from bms_node.service.sop import PowerFeed, Snapshot
from bms_node.service.status import StatusLogic
from bms_node.service.temperatures import TemperatureInput
from bms_node.service.watchdog import InputWatch

log = logging.getLogger(__name__)

#: a conflict (second sender, shedding) or rejected cells keep their status this long (s)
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
#: substep of the kernel's time update)
SHED_SPAN_MAX_S = 1.0
#: a cell without a voltage for this long (wall time, s) is reported as dead
DEAD_CELL_S = 0.5
DETAILED_CELLS = 3  # a rest check logs each cell with one outcome up to this many
ESTIMATE_KEYS = ("soc", "soc_std", "up_v", "rp_ohm")


@dataclass
class Diagnostics:
    """Cumulative counters of the node (published in BMS_Diag / BMS_DiagRx)."""

    rx_accepted: int = 0
    bus_errors: int = 0  # SocketCAN error frames (bus-off, error passive, ...): not input
    missed_cycles: int = 0
    shed: int = 0  # accepted samples dropped beyond timing.max_pace (also missed cycles)
    second_sender_frames: int = 0  # frames rejected as "counter" that look like a 2nd sender's
    incomplete_samples: int = 0  # stepped with some cell without a voltage
    step_time_s: float = 0.0
    rejected: Counter = field(default_factory=Counter)

    def snapshot(self) -> DiagnosticsOut:
        """The counters as the codec publishes them."""
        return DiagnosticsOut(self.rx_accepted, self.step_time_s, self.missed_cycles,
                              {r: self.rejected[r] for r in REJECT_REASONS})


def _estimate(c: int, soc: np.ndarray, soc_std: np.ndarray, up_v: np.ndarray,
              rp_ohm: np.ndarray, wp: float) -> PackEstimate:
    """A kernel estimate of ``c`` cells not from a step (a start, a resumed state)."""
    return PackEstimate(soc, soc_std, up_v, np.full(c, np.nan), np.zeros(c), wp, rp_ohm,
                        np.full(c, np.nan), np.ones(c))


def _finite(e: PackEstimate) -> bool:
    """All published numbers finite (a failed step is not published)."""
    return bool(math.isfinite(e.wp) and all(np.all(np.isfinite(getattr(e, k)))
                                            for k in ESTIMATE_KEYS))


class Node:
    """Turns input frames into BMS output frames for one cell or a pack (module docstring).

    :param estimator: a fresh kernel for ``estimator.cells`` cells, made with
        ``cfg.initial_soc``; if that is None, the first stepped sample initializes it from
        its cell voltages (OCV) before its step (a cell without one: the configured start).
    :param codec: a :class:`PackCodec` for a pack (cell frames in, pack frames out), else
        one cell.
    :param start_s: monotonic time at start (the watchdog counts staleness from it).
    :param decoder: where measurements come from (default ``codec``: PACK_Measurement; a
        signal map's :class:`~bms_node.can.signal_map.MappedInput` for one cell).
    :param power_source: snapshots of the state of power (:func:`.sop.kernel_snapshot` of
        ``estimator``); None: no state-of-power frames. :meth:`close` stops its worker.
    """

    def __init__(self, estimator: PackEstimator, codec: BmsCodec, cfg: NodeConfig,
                 start_s: float, decoder: MeasurementDecoder | None = None,
                 power_source: Snapshot | None = None) -> None:
        self.estimator = estimator
        self.codec = codec
        self.cfg = cfg
        self.cells = c = estimator.cells
        timing = cfg.timing
        self.samples: OneCell | CellGroups
        if isinstance(codec, PackCodec):
            if codec.cells != c:
                raise ValueError(f"a {codec.cells}-cell codec for a {c}-cell estimator")
            self.samples = CellGroups(codec, cfg.input_limits, timing.sample_period_s)
            limits = pack_limits(cfg.input_limits, c)
        else:
            if c != 1:
                raise ValueError(f"a {c}-cell estimator needs a pack codec")
            self.samples, limits = OneCell(), cfg.input_limits
        self.validator = InputValidator(decoder or codec, limits, timing.max_counter_jump,
                                        timing.sample_period_s)
        self.diag = Diagnostics()
        #: the state of power (None: not sent) and the codec of its frames
        self.power: PowerFeed | None = None
        self._power_codec: BmsCodec | None = None
        self._power_sample = -1  # the sample index of the last snapshot
        if power_source is not None:
            try:  # the state-of-power frames, where the output DBC has them
                self._power_codec = BmsCodec(codec.path, POWER_MESSAGES)
            except DbcError as exc:
                log.warning("no state of power on the bus: %s", exc)
            else:
                self.power = PowerFeed(power_source, timing.power_max_age_s)
        self.status_logic = StatusLogic(cfg.status.tracking_soc_std)
        self.status = Status.INITIALIZING
        self.initialized = False
        self.fault = False
        self.mismatch = False
        soc0 = cfg.initial_soc if cfg.initial_soc is not None else 0.0
        #: the kernel's estimate after the last sample (innovation NaN: no voltage used)
        self.estimate = _estimate(c, np.full(c, soc0), np.ones(c), np.zeros(c), np.zeros(c),
                                  0.0)
        #: the last stepped sample: its alive counter and sample periods (for offline use)
        self.last_counter = -1
        self.last_periods = 0
        self._needs_voltage_init = cfg.initial_soc is None
        # the kernel as made: a re-initialization after a failed step starts from it
        self._fresh = estimator.snapshot()
        # what the first full rest check after the start checks (for its log line)
        self._rest_check: str | None = ("estimate from the first voltage"
                                        if cfg.initial_soc is None else "configured SOC")
        self._sample_index = -1  # of the last accepted sample, counted in sample periods
        self._watch = InputWatch(timing, start_s, log)
        self._credit_s = timing.pace_burst_s  # measurement time the pace still allows
        self._credit_at_s = start_s
        self._conflict_until_s = -math.inf
        self._invalid_until_s = -math.inf
        self._second_sender_until_s = -math.inf
        self._foreign_seen = 0  # validator.foreign_frames already looked at
        self._foreign_times: list[float] = []  # the last SECOND_SENDER_FRAMES of them
        self._shedding_until_s = -math.inf
        self._shed_span_s = 0.0  # measurement time of the samples not stepped, to integrate
        self._shed_charge_c = 0.0  # their charge (A·s, calibrated current)
        self._missing_since_s = np.full(c, math.inf)  # wall time each cell lost its voltage
        self._dead = np.zeros(c, dtype=bool)  # reported as dead
        self._log = RateLimitedLog(log)  # rejections, bus errors, model mismatch
        axis = estimator.cell.temperature
        #: temperature frames in, BMS_Temperature out (None: the DBC has none)
        self.temperatures = TemperatureInput.for_node(
            codec, c, None if axis is None else axis.reference_c)

    # --- events -----------------------------------------------------------------------
    def on_frame(self, frame: can.Message, now_s: float,
                 newest: bool = True) -> list[can.Message]:
        """Handle a frame from the bus; returns the frames to publish (empty unless a sample
        was stepped).

        :param newest: False if more frames already wait behind this one (the daemon's
            receive batch): a sample it completes is stepped only if the pace budget still
            holds one more sample after it (for the newest), else shed.

        A SocketCAN error frame (the controller's report of bus-off, error passive, ...) is
        not an input frame: it is counted in ``diag.bus_errors`` and logged (rate-limited).
        """
        if frame.is_error_frame:
            self.diag.bus_errors += 1
            self._log.warning("bus-error", f"CAN error frame: {describe_error_frame(frame)}",
                              now_s)
            return []
        try:
            if self._temperature_frame(frame, now_s):
                return []
            if frame.arbitration_id == self.samples.cell_frame_id:
                done = self.samples.on_cells(frame)
            else:
                measurement, periods = self.validator.accept(frame)
                self._watch.valid(now_s)
                done = self.samples.on_measurement(measurement, periods)
        except FrameError as exc:
            if self.validator.off_sequence is not None:
                self.samples.suspect(self.validator.off_sequence)
            self._reject(exc.reason, str(exc), now_s)
            return []
        out: list[can.Message] = []
        for i, sample in enumerate(done):
            out += self._take(sample, now_s, newest and i == len(done) - 1)
        return out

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
        if stale:  # an open pack sample stays open: its frames may wait in the socket
            if self.initialized:  # before the first sample no cycle is expected
                self.diag.missed_cycles += 1
            self.validator.resync()
            self.samples.resync()
        if not publish:
            return []
        self._watch.tick_publishing = True
        return self._publish(now_s, stale=stale)

    def on_idle(self, now_s: float) -> None:
        """Nothing waits and this cycle's frames are out: start the next state-of-power
        computation if one is due (a sample stepped since the last, ``POWER_PERIOD_S``
        passed, none under way)."""
        if (self.power is None or not self.initialized or self.fault
                or self._sample_index == self._power_sample):
            return
        if self.power.start(now_s):
            self._power_sample = self._sample_index

    def close(self) -> None:
        """Stop the state of power's worker (if any)."""
        if self.power is not None:
            self.power.close()

    @property
    def sample_time_s(self) -> float:
        """Measurement time of the last accepted sample since start (s; -period before one)."""
        return self._sample_index * self.cfg.timing.sample_period_s

    @property
    def last_sample_s(self) -> float:
        """Monotonic time (s) the last sample was accepted (the start time before one)."""
        return self._watch.last_valid_s

    @property
    def last_pack(self) -> PackSoc:
        """The pack SOC of the current estimate (one cell: its own)."""
        e = self.estimate
        return pack_soc(e.soc, e.soc_std, self.estimator.capacity_ah)

    def publish_now(self, now_s: float) -> list[can.Message]:
        """This cycle's frames with the current estimate (e.g. the restored one at start)."""
        return self._publish(now_s, stale=self._watch.stale)

    def snapshot(self) -> dict:
        """JSON-able state to resume from (kernel snapshot + the estimate, per cell), up to
        the last accepted sample (samples not stepped integrated first)."""
        self._integrate_shed()
        e = self.estimate
        estimate: dict = {k: getattr(e, k).tolist() for k in ESTIMATE_KEYS}
        estimate["wp"] = e.wp
        return {"estimator": self.estimator.snapshot(), "estimate": estimate}

    def restore(self, payload: dict, off_s: float) -> float:
        """Resume from :meth:`snapshot` output saved ``off_s`` wall seconds ago (negative:
        the clock went back, the time off is unknown). Returns the SOC σ added for it.

        While the daemon is off the pack may be charged or driven at up to the cell file's
        largest current |I|max: a cell's SOC may have moved by up to a = |I|max × ``off_s``
        / its capacity (the smallest cell's, for all), taken as uniform on ±a, so σ² grows
        by a²/3. A state whose σ would reach that of knowing nothing (1/√12: after about
        7.5 min at 32 A on 8 Ah) is not resumed.

        :raises ValueError: it does not fit (cell count, cell file, configuration) or is
            too old (the node is unchanged then).
        """
        c = self.cells
        try:
            e = payload["estimate"]
            saved = payload["estimator"].get("cells", 1)  # absent in single-cell state files
            if saved != c:
                raise ValueError(f"node snapshot: made for {saved!r} cells, this node has {c} "
                                 "(pack.cells changed?)")
            values = {k: np.broadcast_to(np.asarray(e[k], dtype=float), (c,)).copy()
                      for k in ESTIMATE_KEYS}
            wp = float(e["wp"])
            snapshot = payload["estimator"]
        except (KeyError, TypeError, AttributeError, ValueError) as exc:
            if str(exc).startswith("node snapshot"):
                raise
            raise ValueError(f"node snapshot malformed ({exc!r})") from None
        if not (all(np.all(np.isfinite(v)) for v in values.values()) and math.isfinite(wp)
                and np.all((values["soc"] >= 0.0) & (values["soc"] <= 1.0))):
            raise ValueError(f"node snapshot: implausible estimate {e}")
        cell = self.estimator.cell
        current_a = max(-cell.limits.current_min_a, cell.limits.current_max_a)
        if not 0.0 <= off_s < math.inf:
            raise ValueError(f"node snapshot: saved {-off_s:.0f} s in the future by the wall "
                             "clock: the time off is unknown, the pack may have been charged "
                             "or discharged since")
        capacity_c = 3600.0 * float(np.min(self.estimator.capacity_ah))
        moved = min(1.0, current_a * off_s / capacity_c)
        extra = moved / math.sqrt(3.0)
        soc_std = np.hypot(values["soc_std"], extra)
        if float(soc_std.max()) >= UNIFORM_SOC_STD:
            raise ValueError(f"node snapshot: saved {off_s:.0f} s ago; at up to "
                             f"{current_a:.3g} A the pack may have been charged or "
                             f"discharged by {100 * moved:.0f} % since")
        self.estimator.restore(snapshot)
        if extra > 0.0:
            self.estimator.widen_soc(extra)
        self.estimate = _estimate(c, values["soc"], soc_std, values["up_v"], values["rp_ohm"],
                                  wp)
        self.initialized = True
        self._needs_voltage_init = False
        self._rest_check = "resumed state"
        return extra

    def summary(self) -> str:
        """One line of the counters, for the log at exit."""
        d = self.diag
        rejected = ", ".join(f"{r} {d.rejected[r]}" for r in REJECT_REASONS)
        cells = (f"{self.cells} cells, {d.incomplete_samples} samples with cells missing; "
                 if self.cells > 1 else "")
        return (f"{cells}accepted {d.rx_accepted}, rejected: {rejected}; missed cycles "
                f"{d.missed_cycles} (shed beyond the pace {d.shed}); second-sender frames "
                f"{d.second_sender_frames}; bus error frames {d.bus_errors}; measurement "
                f"time {max(0.0, self.sample_time_s):.1f} s; last SOC "
                f"{100 * self.last_pack.soc:.2f} % ({self.status.name})")

    # --- a sample ---------------------------------------------------------------------
    def _take(self, sample: Sample, now_s: float, newest: bool) -> list[can.Message]:
        """Count a complete sample, check its cells, and step, shed or integrate it."""
        for reason, check, what in sample.rejected:
            self._reject(reason, what, now_s, check)
        periods = sample.periods
        timing = self.cfg.timing
        pace, burst_s = timing.max_pace, timing.pace_burst_s
        second_sender = now_s < self._second_sender_until_s
        if second_sender:
            periods = 1
            pace, burst_s = min(pace, 1.0), min(burst_s, SECOND_SENDER_SLACK_S)
        self.diag.rx_accepted += 1
        self.diag.missed_cycles += periods - 1
        if np.isnan(sample.cells_v).any():
            self.diag.incomplete_samples += 1
        self._follow_cells(sample.absent, now_s)
        period = timing.sample_period_s
        credit = min(self._credit_s + pace * (now_s - self._credit_at_s), burst_s)
        self._credit_at_s = now_s
        dt_budget = periods * period
        if dt_budget + (0.0 if newest else period) > credit + 1e-9:
            self._credit_s = credit
            self._shed(now_s, pace)
            if not second_sender:  # a real sample: its time and charge still count
                self._keep_charge(sample, self._advance(periods))
            return []
        self._credit_s = credit - dt_budget
        dt_s = self._advance(periods)
        if sample.voltage_rejected:
            self._keep_charge(sample, dt_s)  # nothing to correct with
            self._integrate_shed()
        else:
            self._integrate_shed()
            self._step(sample, dt_s, now_s)
        self.last_counter, self.last_periods = sample.measurement.counter, periods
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

    def _keep_charge(self, sample: Sample, dt_s: float) -> None:
        """A sample not corrected with: its time and charge go to the next time update."""
        current_a = self.cfg.current_sensor.true_current_a(sample.measurement.current_a)
        self._shed_span_s += dt_s
        self._shed_charge_c += current_a * dt_s
        if self._shed_span_s >= SHED_SPAN_MAX_S - 1e-9:
            self._integrate_shed()

    def _step(self, sample: Sample, dt_s: float, now_s: float) -> None:
        est = self.estimator
        cells_v = sample.cells_v
        current_a = self.cfg.current_sensor.true_current_a(sample.measurement.current_a)
        start = time.perf_counter()
        try:
            if not self.initialized and self._needs_voltage_init:
                if self.fault:
                    est.restore(self._fresh)
                if not np.isnan(cells_v).any():  # else the configured start, for every cell
                    est.init_from_voltage(cells_v)
            temperatures_c = self._temperatures_c(now_s)
            out = (est.step(current_a, cells_v, dt_s) if temperatures_c is None
                   else est.step(current_a, cells_v, dt_s, temperatures_c=temperatures_c))
            if not _finite(out):
                raise FloatingPointError(f"non-finite estimate {out}")
        except Exception as exc:  # the daemon must survive a failing step: FAULT, re-init
            log.error("estimator step failed on sample %s: %s", sample.measurement, exc)
            self._faulted()
            return
        finally:
            self.diag.step_time_s = time.perf_counter() - start
        if self.fault:
            log.info("estimator re-initialized from the cell voltages")
        self.fault = False
        if out.rest is not None:
            self._log_rest(out.rest)
        worst = int(np.argmax(out.model_mismatch_v))
        mismatch = bool(out.model_mismatch_v[worst] > 0.0)
        if mismatch and not self.mismatch:
            where = f" (cell {worst + 1})" if self.cells > 1 else ""
            rb = float(out.rb_scale[worst])
            self._log.warning(
                "mismatch", f"model mismatch{where}: the voltage is "
                f"{1000 * out.model_mismatch_v[worst]:.0f} mV further from the cell model than "
                "it allows for (aged cell, wrong cell file?); "
                + (f"ohmic resistance {rb:.2f}x the cell file's; " if rb != 1.0 else "")
                + f"SOC 1σ widened to {100 * out.soc_std[worst]:.1f} %", now_s)
        self.mismatch = mismatch
        self.initialized = True
        self.estimate = out

    def _faulted(self) -> None:
        """The kernel failed: FAULT until it is re-initialized from the voltages; the state
        of power computed from its state is dropped."""
        self.fault = True
        self.initialized = False
        self._needs_voltage_init = True
        if self.power is not None:
            self.power.drop()

    def _integrate_shed(self) -> None:
        """Advance the kernel over the samples not yet integrated: a time update without a
        measurement at their mean (calibrated) current over their span, so their charge
        counts and the SOC σ grows by the process noise over it. Before the kernel has a
        SOC (a start from the voltages still to come) there is nothing to advance."""
        span_s, charge_c = self._shed_span_s, self._shed_charge_c
        self._shed_span_s = self._shed_charge_c = 0.0
        if span_s <= 0.0 or (not self.initialized and self._needs_voltage_init):
            return
        try:
            out = self.estimator.predict_only(charge_c / span_s, span_s)
            if not _finite(out):
                raise FloatingPointError(f"non-finite estimate {out}")
        except Exception as exc:  # as for a failing step: FAULT, re-init from the voltage
            log.error("estimator time update over %.2f s without voltages failed: %s",
                      span_s, exc)
            self._faulted()
            return
        self.estimate = out

    # --- reports ----------------------------------------------------------------------
    def _reject(self, reason: str, what: str, now_s: float, check: str | None = None) -> None:
        """Count a rejected frame, or a sample's cells that failed ``check``; a second
        sender's look is a conflict, a sample's rejected cells input invalid for a while."""
        self.diag.rejected[reason] += 1
        foreign = self.validator.foreign_frames + self.samples.foreign_frames
        if check is not None:
            self._invalid_until_s = now_s + CONFLICT_HOLD_S
        else:
            self._watch.rejected_since_valid = True
        if foreign != self._foreign_seen:
            self._foreign_seen = foreign
            self._second_sender(now_s, what)
        self._log.warning(check or reason, f"rejected input ({reason}): {what}", now_s)

    def _second_sender(self, now_s: float, what: str) -> None:
        """A frame looked like another sender's; several within a second are a conflict."""
        self.diag.second_sender_frames += 1
        times = self._foreign_times
        times.append(now_s)
        if len(times) > SECOND_SENDER_FRAMES:
            del times[0]
        if len(times) == SECOND_SENDER_FRAMES and now_s - times[0] <= SECOND_SENDER_WINDOW_S:
            if now_s >= self._conflict_until_s:
                log.warning("input conflict: %d frames in %.2f s look like a second sender on "
                            "the input (last: %s); using the first counter sequence only, one "
                            "period per sample, at most real time", SECOND_SENDER_FRAMES,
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

    def _follow_cells(self, absent: np.ndarray | None, now_s: float) -> None:
        """Track which cells' frames do not come (``absent``, None: all came); report one
        gone for ``DEAD_CELL_S`` (once) and its return."""
        if absent is None and not self._dead.any():
            self._missing_since_s[:] = math.inf
            return
        missing = np.zeros(self.cells, dtype=bool) if absent is None else absent
        since = self._missing_since_s
        back = ~missing & self._dead
        if back.any():
            log.info("cell voltage back: cells %s", cell_numbers(np.flatnonzero(back)))
            self._dead &= missing
        since[~missing] = math.inf
        since[missing] = np.minimum(since[missing], now_s)
        dead = missing & ~self._dead & (now_s - since >= DEAD_CELL_S)
        if dead.any():
            self._dead |= dead
            log.warning("no voltage from cells %s for %.1f s (dead cell sensor or wiring?): "
                        "those cells predicted only, status input invalid while it lasts",
                        cell_numbers(np.flatnonzero(dead)), DEAD_CELL_S)

    @property
    def dead_cells(self) -> list[int]:
        """The cells (numbered from 1) reported without a voltage."""
        return [int(c) + 1 for c in np.flatnonzero(self._dead)]

    def _log_rest(self, verdicts: RestVerdicts) -> None:
        """Log a rest check: a restart as a warning, a narrowing, and the first full check
        after a start, as info (later agreements at debug level); each cell with its
        verdict, or, beyond ``DETAILED_CELLS`` cells with one outcome, one line naming them."""
        what = self._rest_check or "the estimate"
        for code, level, outcome in (
                (RESTART, logging.WARNING, "contradict the rested voltage: SOC restarted on "
                                           "the range it allows"),
                (NARROW, logging.INFO, "are narrowed by the rested voltage"),
                (AGREE, logging.INFO if self._rest_check else logging.DEBUG,
                 "agree with the rested voltage")):
            cells = np.flatnonzero(verdicts.outcome == code)
            if cells.size > DETAILED_CELLS:
                log.log(level, "rest check after %.0f s at rest: cells %s %s",
                        verdicts.rested_s, cell_numbers(cells), outcome)
                continue
            for c in cells:
                v = verdicts.cell(int(c))
                assert v is not None
                where = f" of cell {c + 1}" if self.cells > 1 else ""
                if code == RESTART:
                    log.warning("%s%s contradicts the rested voltage: %s; restarting the SOC "
                                "on that range", what, where, v.describe())
                elif code == NARROW:
                    log.info("%s%s agrees with the rested voltage, which narrows it: %s; SOC "
                             "now within %.1f-%.1f %%", what, where, v.describe(),
                             100 * v.soc_band[0], 100 * v.soc_band[1])
                else:
                    log.log(level, "%s%s agrees with the rested voltage: %s", what, where,
                            v.describe())
        if verdicts.final:
            self._rest_check = None

    def _publish(self, now_s: float, stale: bool) -> list[can.Message]:
        """This cycle's estimate frames, then BMS_Temperature (once temperatures are in
        use: :attr:`TemperatureInput.in_use`)."""
        frames = self._publish_estimate(now_s, stale)
        t = self.temperatures
        if t is not None and t.in_use:
            t.choose(now_s)  # after a step: the same choice as it used
            frames.append(t.encode())
        return frames

    # --- temperatures -----------------------------------------------------------------
    def _temperature_frame(self, frame: can.Message, now_s: float) -> bool:
        """Take ``frame`` if it is a temperature frame (:mod:`.temperatures`).

        :raises FrameError: a temperature frame that does not decode."""
        t = self.temperatures
        if t is None or frame.arbitration_id not in t.frame_ids:
            return False
        t.on_frame(frame, now_s)
        return True

    def _temperatures_c(self, now_s: float) -> np.ndarray | None:
        """Each cell's temperature for a step at ``now_s`` (°C; None: no temperature input,
        or a cell file without a temperature axis, which the kernel would not use)."""
        t = self.temperatures
        return None if t is None or not t.has_axis else t.choose(now_s).temperature_c

    def _publish_estimate(self, now_s: float, stale: bool) -> list[can.Message]:
        pack = self.last_pack
        soc_std = pack.soc_std if math.isfinite(pack.soc_std) else 1.0
        self.status = self.status_logic.update(
            fault=self.fault, stale=stale,
            rejected_while_stale=self._watch.rejected_since_valid,
            initialized=self.initialized, soc_std=soc_std, mismatch=self.mismatch,
            conflict=now_s < self._conflict_until_s,
            invalid=now_s < self._invalid_until_s or bool(self._dead.any()))
        self._watch.last_publish_s = now_s
        e = self.estimate
        if isinstance(self.codec, PackCodec):
            frames = self.codec.encode_pack_outputs(
                PackOut(self.status, pack.soc, soc_std, pack.min_cell, pack.max_cell, e.soc,
                        e.soc_std), self.diag.snapshot())
        else:
            innovation_v = float(np.nan_to_num(e.innovation_v[0]))  # none: 0
            out = EstimateOut(self.status, float(e.soc[0]), float(e.soc_std[0]), e.wp,
                              float(e.up_v[0]), float(e.rp_ohm[0]), innovation_v)
            frames = self.codec.encode_outputs(out, self.diag.snapshot())
        return frames + self._power_frames(now_s)

    def _power_frames(self, now_s: float) -> list[can.Message]:
        """This cycle's state-of-power frames: the newest limits not older than
        ``timing.power_max_age_s`` (none before the first, while the filter faults)."""
        if self.power is None or self._power_codec is None or self.fault:
            return []
        limits = self.power.current(now_s)
        if limits is None:
            return []
        return encode_power_limits(self._power_codec, limits, now_s)

