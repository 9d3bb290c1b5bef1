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
#: What :func:`read_csv` accepts: values outside are refused naming file, row and column (a
#: 1e308 current or a 1e300 s time step would otherwise overflow or never end downstream).
MAX_LINE_CHARS = 1 << 20
LIMITS = {"time_s": (-1e9, 1e10), "current_a": (-1e5, 1e5), "voltage_v": (0.0, 1e3),
          "soc_true": (-0.01, 1.01), "up_true_v": (-1e3, 1e3)}
MAX_TIME_STEP_S = 86400.0  # one day; the model sub-steps at 1 s, so a step costs its length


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
                r = int(bad[0])
                raise RecordingError(
                    f"{self.source}: time_s not strictly increasing at row {r + 3} "
                    f"({self.time_s[r + 1]:g} s after {self.time_s[r]:g} s): time_s is each "
                    "sample's own time; for a CAN log with bursty timestamps evaluate the "
                    "log itself, which sequences its frames (docs/guide/signal-map.md, "
                    "Reading CAN logs)")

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
    if path.is_dir():
        raise IsADirectoryError(21, "is a directory, not a file", str(path))
    # utf-8-sig: a byte-order mark (spreadsheet exports) is not part of the first column name
    if path.suffix.lower() == ".gz":
        return gzip.open(path, "rt", newline="", encoding="utf-8-sig")
    return path.open(newline="", encoding="utf-8-sig")


def _lines(fh: TextIO, path: Path):
    """The file's lines, each at most :data:`MAX_LINE_CHARS` (a huge line is refused
    without first reading all of it)."""
    number = 0
    while True:
        line = fh.readline(MAX_LINE_CHARS + 1)
        if not line:
            return
        number += 1
        if len(line) > MAX_LINE_CHARS and not line.endswith("\n"):
            raise RecordingError(f"{path}: line {number} is longer than {MAX_LINE_CHARS} "
                                 "characters: not a recording")
        yield line


def read_csv(path: str | Path, columns: Mapping[str, str] | None = None,
             limits: Mapping[str, tuple[float, float]] | None = None) -> Recording:
    """Read a recording CSV (gzip-compressed if the name ends in ``.gz``).

    :param columns: maps our column name (``time_s``, ``current_a``, ...) to the file's
        header name, for files that name their columns differently.
    :param limits: accepted (low, high) per column, default :data:`LIMITS`.
    """
    limits = LIMITS if limits is None else {**LIMITS, **limits}
    path = Path(path)
    names = {key: key for key in (*REQUIRED, *OPTIONAL_FLOAT, "segment")}
    names.update(columns or {})
    try:
        with open_text(path) as fh:
            reader = csv.reader(_lines(fh, path))
            header = [h.strip() for h in next(reader)]
            rows = list(reader)
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, not a recording file") from None
    except StopIteration:
        raise RecordingError(f"{path}: empty file (no header row)") from None
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except (OSError, EOFError, csv.Error) as exc:
        raise RecordingError(f"{path}: cannot read: {' '.join(str(exc).split())}") from None
    while rows and not any(cell.strip() for cell in rows[-1]):
        rows.pop()  # trailing blank lines
    if not rows:
        raise RecordingError(f"{path}: header only, no data rows")
    seen: set[str] = set()
    for h in header:
        if h in seen and h:
            raise RecordingError(f"{path}: column {h!r} appears twice in the header")
        seen.add(h)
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

    def bounded(key: str) -> np.ndarray | None:
        out = column(key)
        if out is None:
            return None
        lo, hi = limits[key]
        bad = np.flatnonzero(~((out >= lo) & (out <= hi)))
        if bad.size:
            r = int(bad[0])
            raise RecordingError(f"{path}: row {r + 2}, column {names[key]!r}: {out[r]:g} "
                                 f"outside [{lo:g}, {hi:g}]"
                                 + (" (soc_true is a fraction)" if key == "soc_true" else ""))
        return out

    time_s = bounded("time_s")
    assert time_s is not None
    if time_s.size > 1:
        steps = np.diff(time_s)
        big = np.flatnonzero(steps > MAX_TIME_STEP_S)
        if big.size:
            r = int(big[0])
            raise RecordingError(f"{path}: row {r + 3}, column {names['time_s']!r}: time step "
                                 f"{steps[r]:g} s, more than {MAX_TIME_STEP_S:g} s")

    segment = None
    if names["segment"] in index:
        i = index[names["segment"]]
        segment = np.array([row[i] if i < len(row) else "" for row in rows], dtype=object)
    return Recording(
        time_s, bounded("current_a"), bounded("voltage_v"),  # type: ignore[arg-type]
        bounded("soc_true"), bounded("up_true_v"), segment, str(path),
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
