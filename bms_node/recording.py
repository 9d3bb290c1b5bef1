"""A measured (or simulated) time series and its CSV form.

CSV form (header row, comma separated, one row per sample, 10 Hz by convention)::

    time_s,current_a,voltage_v[,soc_true][,up_true_v][,segment]

``current_a`` is positive for charge. ``soc_true`` is a fraction in [0, 1]. ``segment``
is a free-text label (e.g. ``udds``, ``cc_charge``, ``rest``).
"""

from __future__ import annotations

import csv
import gzip
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

REQUIRED = ("time_s", "current_a", "voltage_v")
OPTIONAL_FLOAT = ("soc_true", "up_true_v")


class RecordingError(ValueError):
    """A recording file or array is malformed; the message names file, column and row."""


@dataclass(frozen=True)
class Recording:
    """Samples of one run. Arrays share one length; time strictly increasing (s)."""

    time_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    soc_true: np.ndarray | None = None
    up_true_v: np.ndarray | None = None
    segment: np.ndarray | None = None
    source: str = field(default="<memory>", compare=False)

    def __post_init__(self) -> None:
        n = len(self.time_s)
        for name in (*REQUIRED, *OPTIONAL_FLOAT, "segment"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise RecordingError(
                    f"{self.source}: column {name!r} has {len(value)} samples, expected {n}"
                )
        if n > 1:
            bad = np.flatnonzero(np.diff(self.time_s) <= 0)
            if bad.size:
                raise RecordingError(
                    f"{self.source}: time_s not strictly increasing at row {bad[0] + 2}"
                )

    def __len__(self) -> int:
        return len(self.time_s)

    def slice(self, start: int, stop: int) -> Recording:
        """Return rows ``start:stop`` as a new recording."""
        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[start:stop]

        return Recording(
            self.time_s[start:stop], self.current_a[start:stop], self.voltage_v[start:stop],
            cut(self.soc_true), cut(self.up_true_v), cut(self.segment), self.source,
        )


def is_csv(path: str | Path) -> bool:
    """True for a ``.csv`` or ``.csv.gz`` name (any case)."""
    return str(path).lower().endswith((".csv", ".csv.gz"))


def open_text(path: str | Path) -> TextIO:
    """Open a CSV for reading as text, gunzipping it if the name ends in ``.gz``."""
    path = Path(path)
    if path.suffix.lower() == ".gz":
        return gzip.open(path, "rt", newline="")
    return path.open(newline="")


def read_csv(path: str | Path, columns: Mapping[str, str] | None = None) -> Recording:
    """Read a recording CSV (gzip-compressed if the name ends in ``.gz``).

    :param columns: maps our column name (``time_s``, ``current_a``, ...) to the file's
        header name, for files that name their columns differently.
    """
    path = Path(path)
    names = {key: key for key in (*REQUIRED, *OPTIONAL_FLOAT, "segment")}
    names.update(columns or {})
    try:
        with open_text(path) as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader)]
            rows = list(reader)
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except StopIteration:
        raise RecordingError(f"{path}: empty file (no header row)") from None
    except (OSError, EOFError, UnicodeDecodeError, csv.Error) as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    index = {h: i for i, h in enumerate(header)}
    for key in REQUIRED:
        if names[key] not in index:
            raise RecordingError(f"{path}: missing column {names[key]!r} (have {header})")

    def column(key: str) -> np.ndarray | None:
        if names[key] not in index:
            return None
        i = index[names[key]]
        try:  # fast path; on failure the row loop below names the bad row
            out = np.array([row[i] for row in rows], dtype=float)
            if np.all(np.isfinite(out)):
                return out
        except (ValueError, IndexError):
            pass
        out = np.empty(len(rows))
        for r, row in enumerate(rows):
            try:
                out[r] = float(row[i])
            except (ValueError, IndexError):
                raise RecordingError(
                    f"{path}: row {r + 2}, column {names[key]!r}: not a number: "
                    f"{row[i] if i < len(row) else '<missing>'!r}"
                ) from None
            if not np.isfinite(out[r]):
                raise RecordingError(f"{path}: row {r + 2}, column {names[key]!r}: {out[r]}")
        return out

    segment = None
    if names["segment"] in index:
        i = index[names["segment"]]
        segment = np.array([row[i] if i < len(row) else "" for row in rows], dtype=object)
    return Recording(
        column("time_s"), column("current_a"), column("voltage_v"),  # type: ignore[arg-type]
        column("soc_true"), column("up_true_v"), segment, str(path),
    )


def write_csv(recording: Recording, path: str | Path) -> None:
    """Write a recording in the CSV form above (optional columns only where present)."""
    cols: list[tuple[str, np.ndarray]] = [
        (name, getattr(recording, name))
        for name in (*REQUIRED, *OPTIONAL_FLOAT, "segment")
        if getattr(recording, name) is not None
    ]
    with Path(path).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([name for name, _ in cols])
        fmt = {"time_s": "{:.3f}", "current_a": "{:.4f}", "voltage_v": "{:.5f}",
               "soc_true": "{:.6f}", "up_true_v": "{:.6f}"}
        for r in range(len(recording)):
            writer.writerow(
                [fmt[name].format(a[r]) if name in fmt else a[r] for name, a in cols]
            )
