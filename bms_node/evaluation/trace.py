"""``evaluate --trace``: the per-sample estimate of every configuration as one CSV."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bms_node.evaluation.evaluate import Result
from bms_node.evaluation.run import step_lengths
from bms_node.recording import Recording
from bms_node.service.config import StatusConfig
from bms_node.service.status import StatusLogic

#: columns, in order; ``soc_true`` only when the input has it
COLUMNS = ("config", "time_s", "dt_s", "soc", "soc_std", "up_v", "wp", "innovation_v",
           "model_mismatch_v", "status")


def statuses(soc_std: np.ndarray, mismatch_v: np.ndarray,
             tracking_soc_std: float = StatusConfig.tracking_soc_std) -> list[str]:
    """The status the daemon would publish after each sample (CONVERGING, TRACKING or
    MODEL_MISMATCH: an offline run has no stale, invalid or conflicting input)."""
    logic = StatusLogic(tracking_soc_std)
    return [logic.update(fault=False, stale=False, rejected_while_stale=False,
                         initialized=True, soc_std=s, mismatch=m > 0.0).name
            for s, m in zip(soc_std.tolist(), mismatch_v.tolist(), strict=True)]


def trace_columns(result: Result, recording: Recording) -> dict[str, np.ndarray | list[str]]:
    """One configuration's per-sample columns, in :data:`COLUMNS` order without ``config``:
    time (s), the step Δt the estimator used (s; more than the period where samples were
    lost), SOC and its 1σ (fractions), Up (V), w_p, innovation and model mismatch (V),
    status, and ``soc_true`` (fraction) if known."""
    tr = result.trace
    columns: dict[str, np.ndarray | list[str]] = {
        "time_s": tr.time_s, "dt_s": step_lengths(tr.time_s), "soc": tr.soc,
        "soc_std": tr.soc_std, "up_v": tr.up_v, "wp": tr.wp, "innovation_v": tr.innovation_v,
        "model_mismatch_v": tr.model_mismatch_v,
        "status": statuses(tr.soc_std, tr.model_mismatch_v)}
    if recording.soc_true is not None:
        columns["soc_true"] = recording.soc_true
    return columns


def write_trace(results: Sequence[Result], recording: Recording, path: str | Path) -> None:
    """One CSV row per configuration and sample: ``config`` and :func:`trace_columns`
    (numbers to 9 significant digits)."""
    with Path(path).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([*COLUMNS, *(("soc_true",) if recording.soc_true is not None else ())])
        for r in results:
            values = list(trace_columns(r, recording).values())
            for k in range(len(r.trace.time_s)):
                writer.writerow([r.config.name, *(v[k] if isinstance(v, list) else
                                                  f"{v[k]:.9g}" for v in values)])
