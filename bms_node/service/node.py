"""The estimator node's logic: measurement frames in, estimator steps, output frames out.

No bus and no clock of its own: :meth:`EstimatorNode.on_frame` and
:meth:`EstimatorNode.on_tick` take the frame and the monotonic time and return the frames
to send, so the same object runs under the daemon's event loop and in unit tests.

Timing model: one estimator step per accepted measurement sample, with Δt taken from the
measurement's own time base (alive-counter steps × ``sample_period_s``), never from the
wall clock. The wall clock only drives the watchdog (stale input, publishing while no
samples arrive).
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

import can

from bms_node.can.codec import (
    REJECT_REASONS,
    BmsCodec,
    DiagnosticsOut,
    EstimateOut,
    FrameError,
    Measurement,
    Status,
)
from bms_node.service.config import NodeConfig
from bms_node.service.logs import RateLimitedLog
from bms_node.service.rx import InputValidator
from bms_node.service.status import StatusLogic

log = logging.getLogger(__name__)


class Estimate(Protocol):
    """What an estimator step returns (SI units, SOC a fraction)."""

    soc: float
    soc_std: float
    up_v: float
    wp: float
    rp_ohm: float
    innovation_v: float


class Estimator(Protocol):
    """The part of :func:`bms_node.estimation.make_estimator`'s result the node uses."""

    def step(self, current_a: float, voltage_v: float, dt_s: float) -> Estimate: ...

    def init_from_voltage(self, voltage_v: float) -> None: ...


@dataclass
class Diagnostics:
    """Cumulative counters of the node (published in BMS_Diag / BMS_DiagRx)."""

    rx_accepted: int = 0
    missed_cycles: int = 0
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
    """

    def __init__(self, estimator: Estimator, codec: BmsCodec, cfg: NodeConfig,
                 start_s: float) -> None:
        self.estimator = estimator
        self.codec = codec
        self.cfg = cfg
        self.validator = InputValidator(codec, cfg.input_limits, cfg.timing.max_counter_jump)
        self.diag = Diagnostics()
        self.status_logic = StatusLogic(cfg.status.tracking_soc_std)
        self.status = Status.INITIALIZING
        self.initialized = False
        self.fault = False
        self.estimate = EstimateOut(Status.INITIALIZING,
                                    cfg.initial_soc if cfg.initial_soc is not None else 0.0,
                                    1.0, 0.0, 0.0, 0.0, 0.0)
        self._needs_voltage_init = cfg.initial_soc is None
        self._sample_index = -1  # of the last accepted sample, counted in sample periods
        self._last_valid_s = start_s
        self._last_publish_s = start_s
        self._rejected_since_valid = False
        self._stale = False
        self._reject_log = RateLimitedLog(log)

    # --- events -----------------------------------------------------------------------
    def on_frame(self, frame: can.Message, now_s: float) -> list[can.Message]:
        """Handle a frame from the bus; returns the frames to publish (empty if rejected)."""
        try:
            sample, periods = self.validator.accept(frame)
        except FrameError as exc:
            self.diag.rejected[exc.reason] += 1
            self._rejected_since_valid = True
            self._reject_log.warning(exc.reason, f"rejected input frame ({exc.reason}): {exc}")
            return []
        if self._stale:
            log.info("input back after %.1f s", now_s - self._last_valid_s)
            self._stale = False
        self.diag.rx_accepted += 1
        self.diag.missed_cycles += periods - 1
        self._last_valid_s = now_s
        self._rejected_since_valid = False
        # sample time t = (sample index) × period, Δt = t_k − t_(k−1): the same floats as
        # a recording's time_s = k × period gives bms-node evaluate, so both agree exactly
        period = self.cfg.timing.sample_period_s
        previous = self._sample_index
        self._sample_index += periods
        dt_s = (self._sample_index * period - previous * period) if previous >= 0 else period
        self._step(sample, dt_s)
        return self._publish(now_s, stale=False)

    def on_tick(self, now_s: float) -> list[can.Message]:
        """Watchdog, every ``watchdog_period_s``: publish if the sample-driven publication
        has lapsed (with the input-stale status once ``stale_timeout_s`` has passed)."""
        timing = self.cfg.timing
        if now_s - self._last_publish_s < 1.5 * timing.watchdog_period_s:
            return []
        stale = now_s - self._last_valid_s > timing.stale_timeout_s
        if stale:
            if not self._stale:
                log.warning("no valid input sample for %.2f s: status input %s",
                            now_s - self._last_valid_s,
                            "invalid" if self._rejected_since_valid else "stale")
            self._stale = True
            if self.initialized:  # before the first sample no cycle is expected
                self.diag.missed_cycles += 1
            self.validator.resync()
        return self._publish(now_s, stale=stale)

    def summary(self) -> str:
        """One line of the counters, for the log at exit."""
        d = self.diag
        rejected = ", ".join(f"{r} {d.rejected[r]}" for r in REJECT_REASONS)
        return (f"accepted {d.rx_accepted}, rejected: {rejected}; missed cycles "
                f"{d.missed_cycles}; last SOC {100 * self.estimate.soc:.2f} % "
                f"({self.status.name})")

    # --- internals --------------------------------------------------------------------
    def _step(self, sample: Measurement, dt_s: float) -> None:
        est = self.estimator
        start = time.perf_counter()
        try:
            if not self.initialized and self._needs_voltage_init:
                est.init_from_voltage(sample.voltage_v)
            out = est.step(sample.current_a, sample.voltage_v, dt_s)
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
        self.initialized = True
        self.estimate = EstimateOut(Status.TRACKING, *values)

    def _publish(self, now_s: float, stale: bool) -> list[can.Message]:
        self.status = self.status_logic.update(
            fault=self.fault, stale=stale, rejected_while_stale=self._rejected_since_valid,
            initialized=self.initialized, soc_std=self.estimate.soc_std)
        self._last_publish_s = now_s
        est = self.estimate
        out = EstimateOut(self.status, est.soc, est.soc_std, est.wp, est.up_v, est.rp_ohm,
                          est.innovation_v)
        return self.codec.encode_outputs(out, self.diag.snapshot())
