"""The fleet's logs: inputs (directories, globs, fsspec URLs) and the manifest that says,
log by log, how to score them; one :class:`~bms_node.fleet.task.LogSpec` per log.

A manifest is a CSV with a header, or YAML (a list of mappings, or a mapping with a
``logs`` list), with the columns / keys :data:`MANIFEST_KEYS`: ``log`` (required; a path
relative to the manifest, or a URL), ``vehicle``, ``signal_map``, ``dbc``, ``cell`` (files,
relative to the manifest), ``cells`` (series cells of a pack log), ``soc0_est`` (the
estimator's start SOC, a fraction: the start SOC policy), ``config`` (a shipped name or a
path). An empty CSV field or a missing key takes the command line's default.
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import fsspec
import yaml
from fsspec.implementations.local import LocalFileSystem

from bms_node import resources
from bms_node.fleet.task import LogSpec
from bms_node.io.canlog import log_suffix
from bms_node.recording import is_csv
from bms_node.service.config import MAX_PACK_CELLS

MANIFEST_KEYS = ("log", "vehicle", "signal_map", "dbc", "cell", "cells", "soc0_est", "config")
PATH_KEYS = ("signal_map", "dbc", "cell")


class InputError(ValueError):
    """An input that names no log, or a manifest that cannot be used (says which line)."""


@dataclass(frozen=True)
class Entry:
    """A manifest's line for one log: what it sets (None: the command line's default)."""

    vehicle: str | None = None
    signal_map: str | None = None
    dbc: str | None = None
    cell: str | None = None
    cells: int | None = None
    soc0_est: float | None = None
    config: str | None = None


def is_log_name(name: str) -> bool:
    """True for a name ``evaluate`` reads: a recording CSV or a CAN log (also ``.gz``)."""
    return is_csv(name) or log_suffix(name) is not None


def location(url: str) -> str:
    """``url`` in the form the fleet names logs by: an absolute path for a local file, the
    full URL (with its protocol) otherwise."""
    fs, path = fsspec.core.url_to_fs(url)
    return os.path.abspath(path) if isinstance(fs, LocalFileSystem) else fs.unstrip_protocol(path)


def expand(inputs: Sequence[str]) -> list[str]:
    """Every log named by ``inputs``, in order, once: a directory gives the logs under it
    (by name: :func:`is_log_name`), a glob its matching logs, anything else itself (a
    missing file then fails in its own row).

    :raises InputError: a directory or glob that names no log.
    """
    found: dict[str, None] = {}
    for item in inputs:
        fs, path = fsspec.core.url_to_fs(item)
        if glob.has_magic(path):
            names = [p for p in sorted(fs.glob(path)) if fs.isfile(p)]
        elif fs.isdir(path):
            names = sorted(fs.find(path))
        else:
            found.setdefault(location(item))
            continue
        logs = [p for p in names if is_log_name(p)]
        if not logs:
            raise InputError(f"{item}: names no log (recording .csv, CAN logs "
                             ".asc/.blf/.trc/.log/.csv/.mf4/.db, also .gz)")
        for p in logs:
            found.setdefault(location(fs.unstrip_protocol(p)))
    return list(found)


def load_manifest(path: Path) -> dict[str, Entry]:
    """The manifest at ``path`` (CSV or YAML, by suffix), keyed by :func:`location`.

    :raises InputError: unreadable, an unknown column, a bad value or a log listed twice.
    """
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"manifest {path}: cannot read: {exc}") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        rows = _yaml_rows(path, text)
    else:
        reader = csv.DictReader(text.splitlines())
        unknown = set(reader.fieldnames or ()) - set(MANIFEST_KEYS)
        if unknown or "log" not in (reader.fieldnames or ()):
            raise InputError(f"manifest {path}: the header needs 'log' and may have "
                             f"{', '.join(MANIFEST_KEYS[1:])}; unknown: {sorted(unknown)}")
        rows = [(f"line {n}", {k: v for k, v in row.items() if v not in (None, "")})
                for n, row in enumerate(reader, start=2)]
    entries: dict[str, Entry] = {}
    for where, row in rows:
        log, entry = _entry(path, where, row)
        if log in entries:
            raise InputError(f"manifest {path}, {where}: {log} is listed twice")
        entries[log] = entry
    return entries


def _yaml_rows(path: Path, text: str) -> list[tuple[str, dict[str, Any]]]:
    """The YAML manifest's mappings, each with where it is (``entry N``)."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(f"manifest {path}: not valid YAML: {exc}") from None
    if isinstance(data, dict) and set(data) == {"logs"}:
        data = data["logs"]
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise InputError(f"manifest {path}: a list of mappings (or 'logs:' with one) expected")
    rows = []
    for n, row in enumerate(data, start=1):
        if unknown := set(row) - set(MANIFEST_KEYS):
            raise InputError(f"manifest {path}, entry {n}: unknown keys {sorted(unknown)} "
                             f"(have {', '.join(MANIFEST_KEYS)})")
        rows.append((f"entry {n}", {k: v for k, v in row.items() if v is not None}))
    return rows


def _entry(path: Path, where: str, row: dict[str, Any]) -> tuple[str, Entry]:
    """One manifest line as (log location, Entry); relative paths are the manifest's."""
    def fail(message: str) -> InputError:
        return InputError(f"manifest {path}, {where}: {message}")

    def local(value: Any) -> str:
        return str(path.parent / str(value)) if "://" not in str(value) else str(value)

    if "log" not in row:
        raise fail("no 'log'")
    values: dict[str, Any] = {k: str(row[k]) for k in ("vehicle", *PATH_KEYS, "config")
                              if k in row}
    for key in PATH_KEYS:
        if key in values:
            values[key] = local(values[key])
    if "config" in values and not resources.is_name(values["config"], (".yaml", ".yml")):
        values["config"] = local(values["config"])
    try:
        if "cells" in row:
            values["cells"] = int(row["cells"])
        if "soc0_est" in row:
            values["soc0_est"] = float(row["soc0_est"])
    except (TypeError, ValueError):
        raise fail("cells must be an integer and soc0_est a number") from None
    entry = Entry(**values)
    if problem := setting_problem(entry.soc0_est, entry.cells, entry.signal_map):
        raise fail(problem)
    return location(local(row["log"])), entry


def setting_problem(soc0_est: float | None, cells: int | None,
                    signal_map: str | None) -> str | None:
    """Why these settings cannot score a log (as ``evaluate`` would refuse them), or None."""
    if soc0_est is not None and not 0.0 <= soc0_est <= 1.0:
        return f"soc0_est must be in [0, 1] (got {soc0_est})"
    if cells is not None and not 1 <= cells <= MAX_PACK_CELLS:
        return f"cells must be in 1..{MAX_PACK_CELLS} (got {cells})"
    if cells is not None and signal_map is not None:
        return "a pack log (cells) is decoded with its DBC, not a signal map"
    return None


def plan(logs: Iterable[str], manifest: dict[str, Entry], defaults: LogSpec) -> list[LogSpec]:
    """One spec per log (the inputs, then manifest logs not among them): the manifest's
    values over ``defaults``; the vehicle defaults to the log's parent directory name."""
    specs = []
    for log in dict.fromkeys([*logs, *manifest]):
        entry = manifest.get(log, Entry())
        values = {k: v for k, v in dataclasses.asdict(entry).items() if v is not None}
        values.setdefault("vehicle", Path(fsspec.core.url_to_fs(log)[1]).parent.name)
        spec = dataclasses.replace(defaults, input=log, **values)
        if problem := setting_problem(spec.soc0_est, spec.cells, spec.signal_map):
            raise InputError(f"{log}: {problem}")
        specs.append(spec)
    return specs
