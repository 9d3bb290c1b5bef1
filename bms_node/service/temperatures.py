"""The node's temperature input: PACK_Temperature and PACK_CellTemperature frames in, each
cell's temperature for the kernel and BMS_Temperature out.

Each PACK_CellTemperature frame updates its four cells' readings with the time it came;
PACK_Temperature is checked and kept (its ambient reading goes into the log). Every step
:func:`bms_node.estimation.temperature_input.choose` turns the readings and their ages into
the temperature each cell's parameters are looked up at: a reading older than
:data:`STALE_S`, missing, or outside the plausible range (−40 °C, an open NTC's code, is
outside) gets its status and a substitute (the pack's median good reading, else the cell's
last good one, else the cell file's reference temperature), so a broken sensor never moves
the parameters to a wrong set and the SOC does not jump. A status change is logged once
(cells named), so is the first reading; BMS_Temperature reports the range used, the worst
status and the count of substituted cells every cycle (:attr:`TemperatureInput.in_use`).
A cell file without a temperature
axis: everything above happens, and the estimate does not depend on it (logged once).
No clock of its own: times come in.
"""

from __future__ import annotations

import logging
import math

import can
import numpy as np

from bms_node.can.codec import BmsCodec, DbcError
from bms_node.can.temperature import (
    CELL_TEMPERATURE,
    PACK_TEMPERATURE,
    TemperatureCodec,
    TemperatureUsed,
)
from bms_node.estimation.temperature_input import (
    OK,
    STATUS_NAMES,
    TemperatureChoice,
    TemperatureRules,
    choose,
)
from bms_node.service.samples import cell_numbers

log = logging.getLogger(__name__)

#: a reading older than this is stale (s): five samples of 0.1 s, so one or two late or lost
#: frames do not flag a sensor, and a stopped one is flagged within one second of its stop
#: (stale after 0.5 s, seen at the next sample, published with it)
STALE_S = 0.5
#: the cell file's reference temperature where it has no temperature axis (°C)
NO_AXIS_REFERENCE_C = 25.0
RULES = TemperatureRules(stale_s=STALE_S)  # the plausible range and σ as the function's


class TemperatureInput:
    """Temperature readings of ``cells`` cells → the temperatures used (module docstring).

    :param codec: the temperature frames' codec (the node's DBC).
    :param reference_c: the cell file's reference temperature (°C), the last substitute.
    :param has_axis: the cell file has a temperature axis (the estimate depends on it).
    """

    def __init__(self, codec: TemperatureCodec, reference_c: float, has_axis: bool,
                 rules: TemperatureRules = RULES) -> None:
        self.codec = codec
        self.cells = c = codec.cells
        self.reference_c = reference_c
        self.has_axis = has_axis
        self.rules = rules
        self.frame_ids = (codec.frame_id(PACK_TEMPERATURE), codec.frame_id(CELL_TEMPERATURE))
        self._readings_c = np.full(c, np.nan)
        self._received_s = np.full(c, -math.inf)
        self._last_good_c = np.full(c, np.nan)
        self._status = np.full(c, OK, dtype=np.int8)
        self._first = True  # no PACK_CellTemperature received yet
        self._told_none = False
        #: the latest PACK_Temperature (None: none yet)
        self.ambient_c: float | None = None
        #: the choice of the last :meth:`choose` (None before one)
        self.choice: TemperatureChoice | None = None

    @classmethod
    def for_node(cls, codec: BmsCodec, cells: int, reference_c: float | None
                 ) -> TemperatureInput | None:
        """The temperature input of a node on ``codec``'s DBC (``reference_c``: the cell
        file's axis reference, None: no axis); None if that DBC has no temperature frames."""
        try:
            tcodec = TemperatureCodec(cells, codec.path)
        except DbcError as exc:
            log.info("no temperature input: %s", exc)
            return None
        return cls(tcodec, NO_AXIS_REFERENCE_C if reference_c is None else reference_c,
                   reference_c is not None)

    def on_frame(self, frame: can.Message, now_s: float) -> None:
        """Take a PACK_Temperature or PACK_CellTemperature frame received at ``now_s``.

        :raises FrameError: undecodable (E2E), or a group beyond the pack."""
        if frame.arbitration_id == self.frame_ids[0]:
            self.ambient_c = self.codec.decode_pack_temperature(frame).ambient_c
            return
        group = self.codec.decode_cell_temperatures(frame)
        cells = slice(group.first, group.first + len(group.values))
        self._readings_c[cells] = group.values
        self._received_s[cells] = now_s
        if self._first:
            self._first = False
            log.info("temperature input: first PACK_CellTemperature (cells %d-%d: %s degC)%s",
                     cells.start + 1, cells.stop, ", ".join(f"{v:.1f}" for v in group.values),
                     "" if self.has_axis else "; the cell file has no temperature axis: "
                     "temperatures are checked and published but do not change the estimate")

    @property
    def in_use(self) -> bool:
        """The cell file has a temperature axis, or a PACK_CellTemperature came: then
        BMS_Temperature is published every cycle (a node without either has no
        temperature to report and publishes none)."""
        return self.has_axis or not self._first

    def choose(self, now_s: float) -> TemperatureChoice:
        """Each cell's temperature for a step at ``now_s``; logs status changes."""
        choice = choose(self._readings_c, now_s - self._received_s, self._last_good_c,
                        self.reference_c, self.rules)
        good = choice.status == OK
        self._last_good_c[good] = choice.temperature_c[good]
        changed = choice.status != self._status
        if self._first:  # no temperature frame yet: one line, and only if it matters
            if self.has_axis and not self._told_none:
                log.warning("temperature input: no PACK_CellTemperature yet: parameters at "
                            "the cell file's reference %.1f degC", self.reference_c)
            self._told_none = True
        elif changed.any():
            self._log_changes(choice, changed)
        self._status = choice.status.copy()
        self.choice = choice
        return choice

    def used(self) -> TemperatureUsed:
        """BMS_Temperature's content for the last :meth:`choose` (the reference temperature,
        every cell missing, before one)."""
        choice = self.choice
        if choice is None:
            return TemperatureUsed(self.reference_c, self.reference_c, STATUS_NAMES.index(
                "missing"), self.cells)
        t = choice.temperature_c
        return TemperatureUsed(float(t.min()), float(t.max()), int(choice.status.max()),
                               int(np.count_nonzero(choice.status != OK)))

    def encode(self, timestamp: float = 0.0) -> can.Message:
        """BMS_Temperature for the last :meth:`choose`."""
        return self.codec.encode_temperature_used(self.used(), timestamp)

    def _log_changes(self, choice: TemperatureChoice, changed: np.ndarray) -> None:
        for code, name in enumerate(STATUS_NAMES):
            cells = np.flatnonzero(changed & (choice.status == code))
            if not cells.size:
                continue
            used = choice.temperature_c[cells]
            if code == OK:
                log.info("temperature input: cells %s ok again (%s degC)", cell_numbers(cells),
                         ", ".join(f"{v:.1f}" for v in used[:8]))
                continue
            readings = self._readings_c[cells]
            log.warning("temperature input: cells %s %s (reading %s degC, stale after %g s, "
                        "plausible (%g, %g) degC): substitute %s degC (1 sigma %g K)%s",
                        cell_numbers(cells), name,
                        ", ".join(f"{v:.1f}" for v in readings[:8]), self.rules.stale_s,
                        self.rules.min_c, self.rules.max_c,
                        ", ".join(f"{v:.1f}" for v in used[:8]), self.rules.substitute_std_k,
                        "" if self.has_axis else " (no temperature axis: estimate unaffected)")
