"""``evaluate --trace``: the per-sample estimate of every configuration as one CSV, written
piece by piece as the run goes."""

from __future__ import annotations

import csv
import os
import tempfile
from pathlib import Path
from types import TracebackType
from typing import TextIO

import numpy as np

from bms_node.estimation import EstimatorConfig
from bms_node.evaluation.run import Trace
from bms_node.recording import Recording
from bms_node.service.config import StatusConfig
from bms_node.service.status import StatusLogic

#: columns, in order; ``soc_true`` only when the input has it
COLUMNS = ("config", "time_s", "dt_s", "soc", "soc_std", "up_v", "wp", "innovation_v",
           "model_mismatch_v", "status")


class Statuses:
    """The status the daemon would publish after each sample (CONVERGING, TRACKING or
    MODEL_MISMATCH: an offline run has no stale, invalid or conflicting input), over
    consecutive pieces of one run (the hysteresis carries on)."""

    def __init__(self, tracking_soc_std: float = StatusConfig.tracking_soc_std) -> None:
        self.logic = StatusLogic(tracking_soc_std)

    def of(self, soc_std: np.ndarray, mismatch_v: np.ndarray) -> list[str]:
        """The statuses after each of the next samples."""
        update = self.logic.update
        return [update(fault=False, stale=False, rejected_while_stale=False,
                       initialized=True, soc_std=s, mismatch=m > 0.0).name
                for s, m in zip(soc_std.tolist(), mismatch_v.tolist(), strict=True)]


def trace_columns(trace: Trace, piece: Recording,
                  statuses: Statuses) -> dict[str, np.ndarray | list[str]]:
    """One configuration's per-sample columns of a piece, in :data:`COLUMNS` order without
    ``config``: time (s), the step Δt the estimator used (s; more than the period where
    samples were lost), SOC and its 1σ (fractions), Up (V), w_p, innovation and model
    mismatch (V), status, and ``soc_true`` (fraction) if known."""
    columns: dict[str, np.ndarray | list[str]] = {
        "time_s": trace.time_s, "dt_s": trace.dt_s, "soc": trace.soc,
        "soc_std": trace.soc_std, "up_v": trace.up_v, "wp": trace.wp,
        "innovation_v": trace.innovation_v, "model_mismatch_v": trace.model_mismatch_v,
        "status": statuses.of(trace.soc_std, trace.model_mismatch_v)}
    if piece.soc_true is not None:
        columns["soc_true"] = piece.soc_true
    return columns


class TraceCsv:
    """A context that writes ``evaluate --trace``'s CSV: one row per configuration and
    sample, ``config`` and :func:`trace_columns` (numbers to 9 significant digits), the
    configurations one after the other. Give it each piece's trace (:meth:`add`, an
    :data:`~bms_node.evaluation.evaluate.PieceSink`); the file appears under its name
    only when the context ends without an error (a temporary file is renamed)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: TextIO | None = None
        self._tmp = ""
        self._header = False
        self._config: str | None = None
        self._statuses = Statuses()

    def __enter__(self) -> TraceCsv:
        fd, self._tmp = tempfile.mkstemp(dir=self.path.absolute().parent,
                                         prefix=f".{self.path.name}.", suffix=".tmp")
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # as open() would create it
        self._fh = os.fdopen(fd, "w", newline="")
        return self

    def add(self, config: EstimatorConfig, trace: Trace, piece: Recording) -> None:
        """Write a piece's rows."""
        assert self._fh is not None, "TraceCsv is used as a context"
        if config.name != self._config:
            self._config, self._statuses = config.name, Statuses()
        writer = csv.writer(self._fh)
        if not self._header:
            writer.writerow([*COLUMNS, *(("soc_true",) if piece.soc_true is not None else ())])
            self._header = True
        values = list(trace_columns(trace, piece, self._statuses).values())
        name = config.name
        writer.writerows([name, *(v[k] if isinstance(v, list) else f"{v[k]:.9g}"
                                  for v in values)] for k in range(len(trace.time_s)))

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        assert self._fh is not None
        self._fh.close()
        if kind is None:
            os.replace(self._tmp, self.path)
        else:
            os.unlink(self._tmp)
