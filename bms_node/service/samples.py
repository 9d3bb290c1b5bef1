"""Sample assembly: which frames make one estimator sample, and the checks across them.

A sample is one accepted measurement (pack current and voltage, :mod:`.rx`) and one
voltage per cell (V, NaN: none in this sample). :class:`OneCell`: the measurement's voltage
is the cell's. :class:`CellGroups`: a pack's measurement plus its PACK_CellVoltage groups
(same alive counter); it closes once its groups are in, or when the next measurement comes
(the cells it lacks missing: instants are never mixed). A group missing from
``DEAD_AFTER_SAMPLES`` samples in a row is not waited for; one in time, or one late frame,
brings it back. The pack checks (a cell's range, a group repeated within a sample, the pack
sum, a cell's step; docs/guide/pack.md lists them) go into :attr:`Sample.rejected`, which
the node counts and reports; nothing here knows the clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can
import numpy as np

from bms_node.can.codec import FrameError, Measurement
from bms_node.can.pack_codec import CELL_VOLTAGE, VOLTAGE_CELLS, PackCodec, groups
from bms_node.service.config import InputLimits

PACK_SUM_TOLERANCE_V = 0.05  # |pack voltage − Σ cells| allowed besides 1 % of the pack's
DEAD_AFTER_SAMPLES = 2  # a group missing from this many samples in a row is not waited for


@dataclass
class Sample:
    """One sample: its measurement, the sample periods it covers (from the alive counter),
    each cell's voltage (V; NaN: none), and the checks it failed that the node counts
    (reject reason, the check's name, what)."""

    measurement: Measurement
    periods: int
    cells_v: np.ndarray
    rejected: list[tuple[str, str, str]] = field(default_factory=list)
    #: the checks left no cell voltage to use (only the current and time count)
    voltage_rejected: bool = False
    #: the cells whose frame did not come (None: all came)
    absent: np.ndarray | None = None


class OneCell:
    """One cell: the measurement's voltage is the cell's; every measurement a sample."""

    cells = 1
    cell_frame_id: int | None = None
    foreign_frames = 0

    def on_measurement(self, m: Measurement, periods: int) -> list[Sample]:
        """The samples this measurement completes: itself."""
        return [Sample(m, periods, np.array([m.voltage_v]))]

    def on_cells(self, frame: can.Message) -> list[Sample]:  # pragma: no cover - not routed
        raise FrameError("dlc", f"frame 0x{frame.arbitration_id:X}: no cell frames for one cell")

    def resync(self) -> None:
        """Forget the references (after a stale period)."""

    def suspect(self, counter: int) -> None:
        """A measurement of ``counter`` off the sequence was rejected (nothing for one cell)."""


@dataclass
class _Pending:
    counter: int
    sample: Sample
    waiting: set[int]  # the groups it waits for
    seen: dict[int, tuple[float, ...]] = field(default_factory=dict)  # group -> values
    conflicted: set[int] = field(default_factory=set)


class CellGroups:
    """A pack's measurement plus PACK_CellVoltage groups (module docstring).

    :param limits: per-cell input limits (V, A, Ω).
    :param sample_period_s: one alive-counter step (s), for the drift allowance.
    """

    def __init__(self, codec: PackCodec, limits: InputLimits, sample_period_s: float) -> None:
        self.codec = codec
        self.cells = codec.cells
        self.cell_frame_id: int | None = codec.frame_id(CELL_VOLTAGE)
        self.limits = limits
        self._groups = groups(self.cells, VOLTAGE_CELLS)
        self._drift_per_step_v = limits.voltage_drift_v_per_s * sample_period_s
        self._pending: _Pending | None = None
        self._missed = np.zeros(self._groups, dtype=int)  # samples in a row without it
        self._last_closed = -1  # alive counter of the last closed sample
        self._index = 0  # sample periods counted so far
        self._ref_v = np.full(self.cells, np.nan)  # each cell's last accepted voltage
        self._ref_i = np.zeros(self.cells)  # the pack current then (A)
        self._ref_index = np.zeros(self.cells, dtype=int)
        #: groups repeated within one sample, or of a rejected measurement off the sequence
        #: (a second sender's look; cumulative)
        self.foreign_frames = 0
        self._suspect: int | None = None  # the counter of such a measurement

    def resync(self) -> None:
        """Forget the cells' references (after a stale period the gap is unknown)."""
        self._ref_v[:] = np.nan

    def suspect(self, counter: int) -> None:
        """A measurement of ``counter`` off the sequence was rejected: if cell frames of it
        come, a second pack sender sent it (noise on the measurement ID sends no cells)."""
        self._suspect = counter

    def on_measurement(self, m: Measurement, periods: int) -> list[Sample]:
        """Open the next sample; returns the previous one if it was still open."""
        out = self._close()
        cells_v = np.full(self.cells, np.nan)
        waiting = set(np.flatnonzero(self._missed < DEAD_AFTER_SAMPLES).tolist())
        self._pending = _Pending(m.counter, Sample(m, periods, cells_v), waiting)
        return out + self._close_if_complete()

    def on_cells(self, frame: can.Message) -> list[Sample]:
        """Take one PACK_CellVoltage frame; returns the sample it completes, if any.

        :raises FrameError: undecodable, beyond the pack, without its measurement, or a
            group repeated as it was within the sample (reason "counter"; repeated with
            other voltages: :attr:`Sample.rejected`)."""
        group = self.codec.decode_cell_voltages(frame)
        g = group.first // VOLTAGE_CELLS
        pending = self._pending
        if pending is None or pending.counter != group.counter:
            if group.counter == self._last_closed:  # late, not dead: wait for it again
                self._missed[g] = 0
            elif group.counter == self._suspect:
                self.foreign_frames += 1
                self._suspect = None
            raise FrameError("counter", f"{CELL_VOLTAGE} group {g} of counter {group.counter} "
                             "without its open PACK_Measurement sample: dropped")
        cells = slice(group.first, group.first + len(group.values))
        sample = pending.sample
        if g in pending.seen:
            self.foreign_frames += 1
            if pending.seen[g] == group.values or g in pending.conflicted:
                raise FrameError("counter", f"{CELL_VOLTAGE} group {g} repeated in sample "
                                 f"{group.counter}: a second sender?")
            pending.conflicted.add(g)
            sample.cells_v[cells] = np.nan
            sample.rejected.append(("counter", "group", f"{CELL_VOLTAGE} group {g} twice in sample "
                                    f"{group.counter} with other voltages: a second sender? "
                                    f"(cells {cells.start + 1}-{cells.stop} not used in it)"))
            return []
        pending.seen[g] = group.values
        pending.waiting.discard(g)
        if g not in pending.conflicted:
            values = np.array(group.values)
            lim = self.limits
            bad = (values < lim.voltage_min_v) | (values > lim.voltage_max_v)
            if bad.any():
                where = cell_numbers(cells.start + np.flatnonzero(bad))
                sample.rejected.append(("range", "cell-range", f"cell voltages "
                                        f"{values[bad].tolist()} V outside "
                                        f"[{lim.voltage_min_v}, {lim.voltage_max_v}] V "
                                        f"(cells {where})"))
                values[bad] = np.nan
            sample.cells_v[cells] = values
        return self._close_if_complete()

    # --- internals --------------------------------------------------------------------
    def _close_if_complete(self) -> list[Sample]:
        pending = self._pending
        if pending is not None and not pending.waiting:
            return self._close()
        return []

    def _close(self) -> list[Sample]:
        pending, self._pending = self._pending, None
        if pending is None:
            return []
        sample = pending.sample
        if len(pending.seen) < self._groups:
            seen = np.zeros(self._groups, dtype=bool)
            seen[list(pending.seen)] = True
            self._missed = np.where(seen, 0, self._missed + 1)
            sample.absent = np.repeat(~seen, VOLTAGE_CELLS)[:self.cells]
        else:
            self._missed[:] = 0
        self._last_closed = pending.counter
        self._index += sample.periods
        self._check(sample)
        return [sample]

    def _check(self, sample: Sample) -> None:
        """The pack-sum and per-cell step checks (module docstring)."""
        m, cells = sample.measurement, sample.cells_v
        if not np.isnan(cells).any():
            total = float(cells.sum())
            if abs(m.voltage_v - total) > PACK_SUM_TOLERANCE_V + 0.01 * abs(total):
                sample.rejected.append(("range", "pack-sum", f"pack voltage {m.voltage_v:.3f} "
                                        f"V, its cells sum to {total:.3f} V: no cell voltage "
                                        "of the sample used"))
                sample.voltage_rejected = True
                cells[:] = np.nan
                return
        lim = self.limits
        known = ~np.isnan(cells) & ~np.isnan(self._ref_v)
        gap = self._index - self._ref_index
        allowed = (lim.voltage_step_v + self._drift_per_step_v * np.maximum(gap - 1, 0)
                   + lim.step_resistance_ohm * np.abs(m.current_a - self._ref_i))
        jumped = known & (np.abs(cells - self._ref_v) > allowed)
        if jumped.any():
            where = np.flatnonzero(jumped)
            sample.rejected.append(("range", "cell-step", f"implausible cell voltage step (cells "
                                    f"{cell_numbers(where)}: {self._ref_v[where].round(3).tolist()}"
                                    f" -> {cells[where].round(3).tolist()} V, max "
                                    f"{allowed[where].max():.3f} V): those cells not used"))
            cells[jumped] = np.nan
        fresh = ~np.isnan(cells)
        self._ref_v[fresh] = cells[fresh]
        self._ref_i[fresh] = m.current_a
        self._ref_index[fresh] = self._index
        if np.isnan(cells).all():
            sample.voltage_rejected = True


def cell_numbers(cells: np.ndarray, most: int = 20) -> str:
    """0-based cell indices as the bus numbers them (from 1), at most ``most`` listed."""
    listed = ", ".join(str(int(c) + 1) for c in cells[:most])
    return listed + (f" and {len(cells) - most} more" if len(cells) > most else "")
