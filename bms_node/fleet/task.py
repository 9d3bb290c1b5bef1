"""The fleet's Dask task: one log through ``bms-node evaluate``'s own code path.

:func:`run_log` hashes the input (sha256 of its bytes), reuses the result a previous run
left for the same input, code version and settings, or else evaluates the log with
:mod:`bms_node.evaluation.source` (as ``evaluate`` does), writes its per-sample trace as
Parquet under ``OUT/traces/vehicle=V/<input sha256>.parquet`` (the summary row in the
file's metadata) and returns the summary row. A log that cannot be scored (unreadable,
wrong DBC or signal map, bad cell file) gives a ``failed`` row with a one-line reason.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from fsspec.implementations.local import LocalFileSystem

import bms_node
from bms_node import resources
from bms_node.can.codec import DbcError, Status
from bms_node.can.signal_map import SignalMapError
from bms_node.estimation import EstimatorConfig, EstimatorConfigError
from bms_node.estimation.config import resolve_config_path
from bms_node.evaluation.metrics import BAND_PCT, HOLD_S, Metrics
from bms_node.evaluation.run import Trace
from bms_node.evaluation.source import (
    Settings,
    evaluate_pack_source,
    evaluate_source,
    pack_report,
    report,
)
from bms_node.evaluation.trace import Statuses, trace_columns
from bms_node.model import CellFileError
from bms_node.recording import Recording, RecordingError

#: what makes a log fail (its row says why) rather than the fleet
INPUT_ERRORS = (SignalMapError, DbcError, RecordingError, CellFileError, EstimatorConfigError,
                ValueError, OSError, EOFError)
METRIC_KEYS = tuple(f.name for f in dataclasses.fields(Metrics))
#: the statuses an offline run can publish (bms_node.evaluation.trace.statuses)
STATUSES = (Status.CONVERGING.name, Status.TRACKING.name, Status.MODEL_MISMATCH.name)
STATUS_KEYS = tuple(f"time_{s.lower()}_s" for s in STATUSES)
#: key of the summary row in a trace file's Parquet metadata
META_KEY = b"bms_node.fleet.row"
CHUNK_BYTES = 1 << 20


@dataclass(frozen=True)
class LogSpec:
    """One log of the fleet and how ``evaluate`` scores it: the input (a local path or an
    fsspec URL), its vehicle, estimator configuration (name or path), cell file, estimator
    start SOC (fraction), seed, convergence band (SOC %) and hold (s), signal map and DBC
    of a CAN log, series cells of a pack log (None: one cell), and the output directory."""

    input: str
    vehicle: str
    out: str
    config: str = "ekpf-dpr"
    cell: str = str(resources.cell_path())
    soc0_est: float = 0.5
    seed: int = 0
    band_pct: float = BAND_PCT
    hold_s: float = HOLD_S
    signal_map: str | None = None
    dbc: str | None = None
    cells: int | None = None

    @property
    def settings(self) -> Settings:
        """The :class:`~bms_node.evaluation.source.Settings` ``evaluate`` would use."""
        return Settings(Path(self.cell), self.soc0_est, self.seed, band_pct=self.band_pct,
                        hold_s=self.hold_s)

    def trace_path(self, input_sha256: str) -> Path:
        """Where this log's trace goes: ``OUT/traces/vehicle=V/<sha256>.parquet``."""
        return (Path(self.out) / "traces" / f"vehicle={partition_value(self.vehicle)}"
                / f"{input_sha256}.parquet")


def partition_value(vehicle: str) -> str:
    """``vehicle`` as a safe directory name (characters other than ``A-Za-z0-9._-`` → _)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", vehicle) or "_"


@functools.cache
def code_version() -> str:
    """``bms_node`` version + the first 12 hex digits of the sha256 of its Python sources."""
    root = Path(bms_node.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return f"{bms_node.__version__}+{digest.hexdigest()[:12]}"


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a local file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while chunk := fh.read(CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


def settings_sha256(spec: LogSpec) -> str:
    """sha256 of everything but the input that the result depends on: the spec's values
    and the bytes of the cell file, estimator configuration, signal map, DBC (the shipped
    one where none is given) and, for a pack, the shipped node.yaml."""
    values = {k: v for k, v in dataclasses.asdict(spec).items()
              if k not in ("input", "vehicle", "out")}
    digest = hashlib.sha256(json.dumps(values, sort_keys=True).encode())
    files: dict[str, str | Path | None] = {
        "cell": spec.cell, "config": resolve_config_path(spec.config),
        "signal_map": spec.signal_map, "dbc": spec.dbc or resources.dbc_path(),
        "node_yaml": resources.node_yaml_path() if spec.cells else None}
    for key, path in sorted(files.items()):
        if path is not None:
            digest.update(f"{key}={file_sha256(path)}".encode())
    return digest.hexdigest()


def empty_row(spec: LogSpec) -> dict[str, Any]:
    """The summary row of ``spec`` before anything is known (every figure None)."""
    return {"input": spec.input, "vehicle": spec.vehicle, "status": "failed", "reason": None,
            "input_sha256": None, "code_version": code_version(), "settings_sha256": None,
            "reused": False, "has_truth": None, "config": spec.config, "cells": spec.cells,
            "samples": None, "duration_s": None, "elapsed_s": None, "final_soc": None,
            "final_soc_std": None,
            "final_min_cell": None, "model_mismatch_share": None, "rest_restart": None,
            "rest_narrow": None, "rest_agree": None, **dict.fromkeys(METRIC_KEYS),
            **dict.fromkeys(STATUS_KEYS), "trace": None}


def failed_row(spec: LogSpec, reason: str, **known: Any) -> dict[str, Any]:
    """A ``failed`` row with its reason on one line."""
    return {**empty_row(spec), **known, "status": "failed",
            "reason": " ".join(reason.split())}


def run_log(spec: LogSpec) -> dict[str, Any]:
    """Score one log (see the module docstring); returns its summary row."""
    row = empty_row(spec)
    try:
        with local_copy(spec.input) as (path, input_sha256):
            row["input_sha256"] = input_sha256
            row["settings_sha256"] = settings_sha256(spec)
            trace_path = spec.trace_path(input_sha256)
            if (done := previous_row(trace_path, row)) is not None:
                return {**done, "input": spec.input, "reused": True}
            with TraceParquet(trace_path) as trace:
                row.update(evaluate_one(spec, path, trace), status="ok",
                           trace=trace_path.relative_to(spec.out).as_posix())
                trace.row = row
    except INPUT_ERRORS as exc:
        return failed_row(spec, f"{type(exc).__name__}: {exc}", input_sha256=row["input_sha256"],
                          settings_sha256=row["settings_sha256"])
    return row


@contextmanager
def local_copy(url: str) -> Iterator[tuple[Path, str]]:
    """A local path of ``url`` and the sha256 of its bytes: the file itself if local, else
    a temporary copy (same name, so the format is still told by suffix) streamed in 1 MiB
    chunks and removed afterwards."""
    fs, path = fsspec.core.url_to_fs(url)
    if isinstance(fs, LocalFileSystem):
        yield Path(path), file_sha256(path)
        return
    digest = hashlib.sha256()
    with tempfile.TemporaryDirectory(prefix="bms-fleet-") as tmp:
        local = Path(tmp) / Path(path).name
        with fs.open(path, "rb") as src, local.open("wb") as dst:
            while chunk := src.read(CHUNK_BYTES):
                digest.update(chunk)
                dst.write(chunk)
        yield local, digest.hexdigest()


def previous_row(trace_path: Path, row: dict[str, Any]) -> dict[str, Any] | None:
    """The row a previous run stored with ``trace_path`` if its input hash, code version
    and settings are ``row``'s, else None."""
    try:
        metadata = pq.read_metadata(trace_path).metadata or {}
        done = json.loads(metadata[META_KEY])
    except (OSError, KeyError, ValueError, pa.ArrowException):
        return None
    same = all(done.get(k) == row[k] for k in ("input_sha256", "code_version",
                                                "settings_sha256"))
    return done if same and done.get("status") == "ok" else None


def evaluate_one(spec: LogSpec, path: Path, trace: TraceParquet) -> dict[str, Any]:
    """Run ``evaluate`` (one cell, or ``--cells N``) on the local file ``path``, its
    per-sample trace written to ``trace`` as it goes; returns the row's figures, taken from
    ``evaluate --json``'s report."""
    settings = spec.settings
    dbc = Path(spec.dbc) if spec.dbc is not None else None
    if spec.cells is not None:
        pack = evaluate_pack_source(path, spec.config, spec.cells, settings, dbc=dbc)
        rep = pack_report(path, spec.config, spec.cells, settings, pack)
        columns: dict[str, np.ndarray | list] = {
            "time_s": pack.time_s, "pack_soc": pack.pack_soc, "pack_soc_std": pack.pack_soc_std,
            "pack_soc_true": pack.pack_soc_true, "min_cell": pack.min_cell + 1}
        for c in range(spec.cells):
            columns[f"soc_cell{c + 1}"] = pack.soc[:, c]
            columns[f"soc_std_cell{c + 1}"] = pack.soc_std[:, c]
            columns[f"soc_true_cell{c + 1}"] = pack.soc_true[:, c]
        trace.write(columns)
        return {"has_truth": rep["pack_metrics"] is not None,
                "samples": rep["samples"], "final_soc": rep["final_pack_soc"],
                "final_soc_std": float(pack.pack_soc_std[-1]),
                "final_min_cell": rep["final_min_cell"], **(rep["pack_metrics"] or {}),
                "duration_s": float(pack.time_s[-1] - pack.time_s[0])}
    signal_map = Path(spec.signal_map) if spec.signal_map is not None else None
    statuses = Statuses()
    status_s = dict.fromkeys(STATUSES, 0.0)
    times: list[float] = []

    def write(_: EstimatorConfig, piece_trace: Trace, piece: Recording) -> None:
        columns = trace_columns(piece_trace, piece, statuses)
        status = np.asarray(columns["status"])
        for name in STATUSES:
            status_s[name] += float(np.sum(piece_trace.dt_s[status == name]))
        times[:] = [times[0] if times else float(piece_trace.time_s[0]),
                    float(piece_trace.time_s[-1])]
        trace.write(columns)

    _, [result] = evaluate_source(path, [spec.config], settings, dbc=dbc,
                                  signal_map=signal_map, on_piece=write)
    [res] = report(path, settings, [result], None)["results"]
    return {"config": res["config"], "has_truth": result.metrics is not None,
            "samples": result.summary.samples, "elapsed_s": res["elapsed_s"],
            "final_soc": res["final_soc"], "final_soc_std": res["final_soc_std"],
            "model_mismatch_share": res["model_mismatch_share"],
            **{f"rest_{k}": v for k, v in res["rest_checks"].items()},
            **(res["metrics"] or {}),
            **{key: status_s[name] for key, name in zip(STATUS_KEYS, STATUSES, strict=True)},
            "duration_s": times[1] - times[0]}


class TraceParquet:
    """A context that writes a log's trace as Parquet, piece by piece (:meth:`write`: a
    row group each), with :attr:`row` (JSON) in the file's key-value metadata; the file
    appears under its name only when the context ends without an error (a temporary file
    renamed into place, so a failed or killed task leaves no partial trace)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.row: dict[str, Any] | None = None
        self._tmp = ""
        self._writer: pq.ParquetWriter | None = None

    def __enter__(self) -> TraceParquet:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".",
                                         suffix=".parquet.tmp")
        os.close(fd)
        return self

    def write(self, columns: dict[str, np.ndarray | list]) -> None:
        """Append a piece's columns (the first piece's fix the schema)."""
        table = pa.table(columns)
        if self._writer is None:
            self._writer = pq.ParquetWriter(self._tmp, table.schema)
        self._writer.write_table(table.cast(self._writer.schema))

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            if self._writer is not None:
                if kind is None and self.row is not None:
                    self._writer.add_key_value_metadata({META_KEY: json.dumps(self.row)})
                self._writer.close()
            if kind is None and self._writer is not None:
                os.replace(self._tmp, self.path)
        finally:
            if os.path.exists(self._tmp):
                os.unlink(self._tmp)
