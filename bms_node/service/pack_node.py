"""The pack node: PACK_Measurement + PACK_CellVoltage frames in, pack and cell SOC out.

Like :class:`bms_node.service.node.EstimatorNode` (no bus, no clock of its own) for a pack
of ``pack.cells`` series cells. One sample is the PACK_Measurement frame (pack current and
voltage; the alive counter, range and plausibility checks of :class:`InputValidator`, with
voltage limits and resistances × the cell count) plus the PACK_CellVoltage frames with the
same counter. A sample is stepped once all its frames are in, or, when the measurement
of a later sample arrives first, with the cells it lacks as missing (those cells are
only predicted: an instant is never mixed with another). The watchdog never closes a
sample: after a stall its frames may still wait in the socket. A cell voltage outside
``input_limits`` counts as rejected ("range") and is missing; a pack voltage more than
``PACK_SUM_TOLERANCE_V`` + 1 % from the sum of the cells is counted
(``pack_sum_mismatch``) and logged, and the cells are used. Cell frames without their
PACK_Measurement are dropped.

Each step publishes BMS_PackSOC, BMS_PackLimits, the BMS_CellSOC frames, BMS_Diag and
BMS_DiagRx; the watchdog tick publishes the last estimate while samples lapse (input stale
after ``timing.stale_timeout_s``). Status as for one cell, from the pack SOC σ; model
mismatch when any cell reports it. The cells a rest check restarts or narrows are logged.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import can
import numpy as np

from bms_node.can.codec import FrameError, Measurement, Status
from bms_node.can.pack_codec import CELL_VOLTAGE, VOLTAGE_CELLS, PackCodec, PackOut, groups
from bms_node.estimation.kernel import PackEstimate, PackEstimator
from bms_node.estimation.pack import PackSoc, pack_soc
from bms_node.estimation.rest import NARROW, RESTART, RestVerdicts
from bms_node.service.config import NodeConfig
from bms_node.service.logs import RateLimitedLog
from bms_node.service.node import Diagnostics
from bms_node.service.rx import InputValidator
from bms_node.service.status import StatusLogic
from bms_node.service.watchdog import InputWatch

log = logging.getLogger(__name__)

MAX_LISTED_CELLS = 20  # a rest-check log line names at most this many cells
PACK_SUM_TOLERANCE_V = 0.05  # |pack voltage − Σ cells| allowed besides 1 % of the pack's


@dataclasses.dataclass
class _Sample:
    """The frames of one sample seen so far (cells NaN until their frame came)."""

    counter: int
    cells_v: np.ndarray
    groups_seen: set[int]
    measurement: Measurement | None = None
    periods: int = 1


class PackEstimatorNode:
    """Turns one pack's frames into pack and cell SOC frames (module docstring).

    :param estimator: a fresh :class:`PackEstimator` for ``cfg.pack.cells`` cells.
    :param capacity_ah: each cell's capacity (A·h) for the pack SOC (the estimator's).
    """

    def __init__(self, estimator: PackEstimator, codec: PackCodec, cfg: NodeConfig,
                 start_s: float) -> None:
        self.estimator = estimator
        self.codec = codec
        self.cfg = cfg
        self.cells = estimator.cells
        limits = cfg.input_limits
        n = self.cells
        pack_limits = dataclasses.replace(
            limits, voltage_min_v=n * limits.voltage_min_v, voltage_max_v=n * limits.voltage_max_v,
            voltage_step_v=n * limits.voltage_step_v,
            step_resistance_ohm=n * limits.step_resistance_ohm,
            current_step_min_ohm=n * limits.current_step_min_ohm,
            current_step_tolerance_v=n * limits.current_step_tolerance_v,
            voltage_drift_v_per_s=n * limits.voltage_drift_v_per_s)
        self.validator = InputValidator(codec, pack_limits, cfg.timing.max_counter_jump,
                                        cfg.timing.sample_period_s)
        self.status_logic = StatusLogic(cfg.status.tracking_soc_std)
        self.diag = Diagnostics()
        self.incomplete_samples = 0  # stepped with some cells missing
        self.pack_sum_mismatch = 0
        self.status = Status.INITIALIZING
        self.fault = False
        self.initialized = False
        self._groups = groups(n, VOLTAGE_CELLS)
        self._cell_voltage_id = codec.frame_id(CELL_VOLTAGE)
        self._pending: _Sample | None = None
        self._estimate: PackEstimate | None = None
        #: the last stepped sample: its alive counter and sample periods (for offline use)
        self.last_counter = -1
        self.last_periods = 0
        self._watch = InputWatch(cfg.timing, start_s, log)
        self._log = RateLimitedLog(log)

    # --- events -----------------------------------------------------------------------
    def on_frame(self, frame: can.Message, now_s: float,
                 newest: bool = True) -> list[can.Message]:
        """Handle a frame from the bus; returns the frames to publish (empty unless a sample
        was stepped). ``newest`` is accepted for the daemon's interface (no load shedding)."""
        del newest
        if frame.is_error_frame:
            self.diag.bus_errors += 1
            return []
        try:
            if frame.arbitration_id == self._cell_voltage_id:
                return self._on_cells(frame, now_s)
            sample, periods = self.validator.accept(frame)
        except FrameError as exc:
            self.diag.rejected[exc.reason] += 1
            self._watch.rejected_since_valid = True
            self._log.warning(exc.reason, f"rejected input frame ({exc.reason}): {exc}", now_s)
            return []
        out = self._close(now_s)  # a measurement opens the next sample
        pending = self._pending = _Sample(sample.counter, np.full(self.cells, np.nan), set())
        pending.measurement, pending.periods = sample, periods
        self._watch.valid(now_s)
        return out + self._close_if_complete(now_s)

    def on_tick(self, now_s: float, publish: bool = True) -> list[can.Message]:
        """Watchdog: publish if samples lapsed (input stale after ``stale_timeout_s``)."""
        stale = self._watch.tick(now_s)
        if stale is None:
            return []
        if stale:  # a pending sample stays open: its frames may wait in the socket
            if self.initialized:
                self.diag.missed_cycles += 1
            self.validator.resync()
        if not publish:
            return []
        self._watch.tick_publishing = True
        return self._publish(now_s, stale=stale)

    def publish_now(self, now_s: float) -> list[can.Message]:
        """This cycle's frames with the current estimate (none yet: initializing)."""
        return self._publish(now_s, stale=self._watch.stale)

    def summary(self) -> str:
        """One line of the counters, for the log at exit."""
        d = self.diag
        rejected = ", ".join(f"{r} {n}" for r, n in sorted(d.rejected.items()))
        soc = "none" if self._estimate is None else f"{100 * self.last_pack.soc:.2f} %"
        return (f"pack of {self.cells} cells: accepted {d.rx_accepted} samples "
                f"({self.incomplete_samples} with cells missing), rejected: {rejected or 'none'}"
                f"; missed cycles {d.missed_cycles}; pack-sum mismatches "
                f"{self.pack_sum_mismatch}; last pack SOC {soc} ({self.status.name})")

    # --- internals --------------------------------------------------------------------
    def _on_cells(self, frame: can.Message, now_s: float) -> list[can.Message]:
        group = self.codec.decode_cell_voltages(frame)
        pending = self._pending
        if pending is None or pending.counter != group.counter:
            self.diag.rejected["counter"] += 1  # no measurement of that sample (yet)
            self._log.warning("cells", f"cell voltages of counter {group.counter} without "
                              "their PACK_Measurement: dropped", now_s)
            return []
        limits = self.cfg.input_limits
        values = np.array(group.values)
        bad = (values < limits.voltage_min_v) | (values > limits.voltage_max_v)
        if bad.any():
            self.diag.rejected["range"] += 1
            self._log.warning("cell-range", f"cell voltages {values[bad].tolist()} V outside "
                              f"[{limits.voltage_min_v}, {limits.voltage_max_v}] V (cells "
                              f"{(group.first + np.flatnonzero(bad) + 1).tolist()}): missing",
                              now_s)
            values[bad] = np.nan
        pending.cells_v[group.first:group.first + len(values)] = values
        pending.groups_seen.add(group.first // VOLTAGE_CELLS)
        return self._close_if_complete(now_s)

    def _close_if_complete(self, now_s: float) -> list[can.Message]:
        pending = self._pending
        if pending is not None and len(pending.groups_seen) == self._groups:
            return self._close(now_s)
        return []

    def _close(self, now_s: float) -> list[can.Message]:
        """Step the pending sample with what it has (cells without a frame: missing)."""
        pending, self._pending = self._pending, None
        if pending is None or pending.measurement is None:
            return []
        m = pending.measurement
        if len(pending.groups_seen) < self._groups:
            self.incomplete_samples += 1
        cells = pending.cells_v
        if not np.isnan(cells).any():
            total = float(cells.sum())
            if abs(m.voltage_v - total) > PACK_SUM_TOLERANCE_V + 0.01 * abs(total):
                self.pack_sum_mismatch += 1
                self._log.warning("pack-sum", f"pack voltage {m.voltage_v:.3f} V, cells sum "
                                  f"to {total:.3f} V: using the cells", now_s)
        self.diag.rx_accepted += 1
        self.diag.missed_cycles += pending.periods - 1
        self.last_counter, self.last_periods = pending.counter, pending.periods
        dt_s = pending.periods * self.cfg.timing.sample_period_s
        current_a = self.cfg.current_sensor.true_current_a(m.current_a)
        began = time.perf_counter()
        try:
            self._estimate = self.estimator.step(current_a, cells, dt_s)
            self.fault = not np.all(np.isfinite(self._estimate.soc))
            if self._estimate.rest is not None:
                _log_rest(self._estimate.rest)
        except (ValueError, FloatingPointError) as exc:
            log.error("pack estimator step failed on sample %s: %s", m, exc)
            self.fault = True
        self.diag.step_time_s = time.perf_counter() - began
        self.initialized = self._estimate is not None
        self._watch.tick_publishing = False
        return self._publish(now_s, stale=False)

    @property
    def last_estimate(self) -> PackEstimate:
        """The estimate of the last stepped sample. :raises ValueError: none yet."""
        if self._estimate is None:
            raise ValueError("no sample stepped yet")
        return self._estimate

    @property
    def last_pack(self) -> PackSoc:
        """The pack SOC of :attr:`last_estimate`."""
        e = self.last_estimate
        return pack_soc(e.soc, e.soc_std, self.estimator.capacity_ah)

    def _publish(self, now_s: float, stale: bool) -> list[can.Message]:
        e = self._estimate
        if e is None:
            pack_soc_, pack_std, low, high = 0.0, 1.0, 0, 0
            cell_soc, cell_std = np.zeros(self.cells), np.ones(self.cells)
            mismatch = False
        else:
            p = self.last_pack
            pack_soc_, pack_std, low, high = p.soc, p.soc_std, p.min_cell, p.max_cell
            cell_soc, cell_std = e.soc, e.soc_std
            mismatch = bool(np.any(e.model_mismatch_v > 0.0))
        self.status = self.status_logic.update(
            fault=self.fault, stale=stale, rejected_while_stale=self._watch.rejected_since_valid,
            initialized=self.initialized, soc_std=pack_std if math.isfinite(pack_std) else 1.0,
            mismatch=mismatch)
        self._watch.last_publish_s = now_s
        out = PackOut(self.status, pack_soc_, pack_std, low, high, cell_soc, cell_std)
        return self.codec.encode_pack_outputs(out, self.diag.snapshot())


def _log_rest(verdicts: RestVerdicts) -> None:
    """Log the cells a rest check restarted (warning) or narrowed (info), 1-based."""
    for code, level, what in (
            (RESTART, logging.WARNING, "contradict the rested voltage: SOC restarted on the "
                                       "range it allows"),
            (NARROW, logging.INFO, "narrowed by the rested voltage")):
        cells = np.flatnonzero(verdicts.outcome == code)
        if cells.size:
            listed = ", ".join(str(c + 1) for c in cells[:MAX_LISTED_CELLS])
            extra = cells.size - MAX_LISTED_CELLS
            more = f" and {extra} more" if extra > 0 else ""
            log.log(level, "rest check after %.0f s at rest: cells %s%s %s", verdicts.rested_s,
                    listed, more, what)
