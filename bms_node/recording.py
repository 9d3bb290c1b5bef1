"""A measured (or simulated) time series and its CSV form.

CSV form (header row, comma separated, one row per sample, 10 Hz by convention)::

    time_s,current_a,voltage_v[,soc_true][,up_true_v][,segment][,temperature_c]

``current_a`` is positive for charge. ``soc_true`` is a fraction in [0, 1]. ``segment``
is a free-text label (e.g. ``udds``, ``cc_charge``, ``rest``). ``temperature_c`` is the
measured cell temperature (°C).
"""

from __future__ import annotations

import csv
import gzip
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

REQUIRED = ("time_s", "current_a", "voltage_v")
OPTIONAL_FLOAT = ("soc_true", "up_true_v", "temperature_c")
#: What :func:`read_csv` accepts: values outside are refused naming file, row and column (a
#: 1e308 current or a 1e300 s time step would otherwise overflow or never end downstream).
MAX_LINE_CHARS = 1 << 20
LIMITS = {"time_s": (-1e9, 1e10), "current_a": (-1e5, 1e5), "voltage_v": (0.0, 1e3),
          "soc_true": (-0.01, 1.01), "up_true_v": (-1e3, 1e3), "temperature_c": (-60.0, 100.0)}
MAX_TIME_STEP_S = 86400.0  # one day; the model sub-steps at 1 s, so a step costs its length
#: rows parsed at a time by :func:`read_csv` (its text is what it holds besides the arrays)
CHUNK_ROWS = 1 << 14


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
    temperature_c: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.time_s)
        for name in (*REQUIRED, *OPTIONAL_FLOAT, "segment"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise RecordingError(
                    f"{self.source}: column {name!r} has {len(value)} samples, expected {n}"
                )
        for start in range(0, n - 1, CHUNK_ROWS):  # in blocks: no second array as long
            block = self.time_s[start:start + CHUNK_ROWS + 1]
            bad = np.flatnonzero(np.diff(block) <= 0)
            if bad.size:
                r = start + int(bad[0])
                raise not_increasing(self.source, r + 3, self.time_s[r], self.time_s[r + 1])

    def __len__(self) -> int:
        return len(self.time_s)

    def slice(self, start: int, stop: int) -> Recording:
        """Return rows ``start:stop`` as a new recording."""
        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[start:stop]

        return Recording(
            self.time_s[start:stop], self.current_a[start:stop], self.voltage_v[start:stop],
            cut(self.soc_true), cut(self.up_true_v), cut(self.segment), self.source,
            cut(self.temperature_c),
        )


def not_increasing(source: str | Path, row: int, before_s: float,
                   time_s: float) -> RecordingError:
    """The error for a time at CSV row ``row`` that is not after the one before it."""
    return RecordingError(
        f"{source}: time_s not strictly increasing at row {row} ({time_s:g} s after "
        f"{before_s:g} s): time_s is each sample's own time; for a CAN log with bursty "
        "timestamps evaluate the log itself, which sequences its frames "
        "(docs/guide/signal-map.md, Reading CAN logs)")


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


def _count_lines(path: Path) -> int:
    """Lines in the (decompressed) file: an upper bound of its CSV rows."""
    opener = gzip.open if path.suffix.lower() == ".gz" else open
    lines, last = 0, b"\n"
    with opener(path, "rb") as fh:
        while block := fh.read(1 << 20):
            lines += block.count(b"\n")
            last = block[-1:]
    return lines + (last != b"\n")


class _Columns:
    """The numeric columns of a CSV, filled chunk by chunk into arrays preallocated for
    ``capacity`` rows (memory: 8 bytes per value, one chunk of rows as text besides), with
    each value checked: a strict decimal number (no ``_`` digit separators, no non-ASCII
    digits, both of which Python's ``float`` accepts: "3_3" read as 33 V), finite, within
    ``limits``, time steps at most :data:`MAX_TIME_STEP_S`."""

    def __init__(self, path: Path, index: Mapping[str, int], names: Mapping[str, str],
                 limits: Mapping[str, tuple[float, float]], capacity: int) -> None:
        self.path, self.names, self.limits = path, names, limits
        self.keys = [k for k in (*REQUIRED, *OPTIONAL_FLOAT) if names[k] in index]
        self.index = {k: index[names[k]] for k in self.keys}
        self.values = {k: np.empty(capacity) for k in self.keys}
        self.segment_at = index.get(names["segment"], -1)
        self.segment = np.empty(capacity, dtype=object) if self.segment_at >= 0 else None
        self._labels: dict[str, str] = {}  # one str object per distinct segment label
        self.rows = 0  # rows held in the arrays
        self.offset = 0  # rows of the file handed on by :meth:`take` before them
        self.last_time_s: float | None = None  # time_s of the row before the arrays' first

    def add(self, chunk: list[list[str]]) -> None:
        """Parse and check rows ``chunk`` (the rows after the ones added so far)."""
        start, stop = self.rows, self.rows + len(chunk)
        if stop > len(self.values["time_s"]):
            raise RecordingError(f"{self.path}: changed while read (more rows than lines)")
        for key in self.keys:
            self.values[key][start:stop] = self._parse(chunk, key, self.offset + start)
        time_s = self.values["time_s"]
        before = time_s[max(0, start - 1):start]
        if not start and self.last_time_s is not None:
            before = np.array([self.last_time_s])
        first = self.offset + start - len(before)  # file row index of steps[0]'s start
        steps = np.diff(np.concatenate((before, time_s[start:stop])))
        back = np.flatnonzero(steps <= 0)
        if back.size:
            r = int(back[0])
            earlier = before[r] if r < len(before) else time_s[start + r - len(before)]
            raise not_increasing(self.path, first + r + 3, float(earlier),
                                 float(time_s[start + r + 1 - len(before)]))
        big = np.flatnonzero(steps > MAX_TIME_STEP_S)
        if big.size:
            r = first + int(big[0])
            raise RecordingError(f"{self.path}: row {r + 3}, column {self.names['time_s']!r}: "
                                 f"time step {steps[big[0]]:g} s, more than "
                                 f"{MAX_TIME_STEP_S:g} s")
        if self.segment is not None:
            i, labels = self.segment_at, self._labels
            self.segment[start:stop] = [labels.setdefault(row[i], row[i]) if i < len(row)
                                        else "" for row in chunk]
        self.rows = stop

    def take(self, more: bool = True) -> Recording:
        """The rows held as a recording; the arrays then start again empty (new ones: the
        recording keeps its own) if ``more`` rows may follow."""
        n, v = self.rows, self.values

        def cut(key: str) -> np.ndarray | None:
            return v[key][:n] if key in v else None

        recording = Recording(
            v["time_s"][:n], v["current_a"][:n], v["voltage_v"][:n], cut("soc_true"),
            cut("up_true_v"), None if self.segment is None else self.segment[:n],
            str(self.path), cut("temperature_c"))
        self.last_time_s = float(v["time_s"][n - 1])
        self.offset += n
        self.rows = 0
        if not more:
            return recording
        self.values = {k: np.empty_like(a) for k, a in v.items()}
        if self.segment is not None:
            self.segment = np.empty_like(self.segment)
        return recording

    def _parse(self, chunk: list[list[str]], key: str, start: int) -> np.ndarray:
        i, name = self.index[key], self.names[key]
        out = None
        try:  # fast path; on failure the row loop below names the bad row
            cells = [row[i] for row in chunk]
            joined = "".join(cells)
            if "_" not in joined and joined.isascii():
                out = np.array(cells, dtype=float)
        except (ValueError, IndexError):
            pass
        if out is not None and np.all(np.isfinite(out)):
            return self._bounded(out, key, start)
        for r, row in enumerate(chunk, start=start):
            cell = row[i] if i < len(row) else None
            try:
                if cell is None or "_" in cell or not cell.isascii():
                    raise ValueError(cell)
                value = float(cell)
            except ValueError:
                raise RecordingError(
                    f"{self.path}: row {r + 2}, column {name!r}: not a number: "
                    f"{'<missing>' if cell is None else cell[:80]!r}") from None
            if not np.isfinite(value):
                raise RecordingError(f"{self.path}: row {r + 2}, column {name!r}: {value}")
        raise AssertionError("unreachable: the fast path failed on a valid chunk")

    def _bounded(self, out: np.ndarray, key: str, start: int) -> np.ndarray:
        lo, hi = self.limits[key]
        bad = np.flatnonzero(~((out >= lo) & (out <= hi)))
        if bad.size:
            r = start + int(bad[0])
            raise RecordingError(f"{self.path}: row {r + 2}, column {self.names[key]!r}: "
                                 f"{out[bad[0]]:g} outside [{lo:g}, {hi:g}]"
                                 + (" (soc_true is a fraction)" if key == "soc_true" else ""))
        return out


def read_csv(path: str | Path, columns: Mapping[str, str] | None = None,
             limits: Mapping[str, tuple[float, float]] | None = None) -> Recording:
    """Read a recording CSV (gzip-compressed if the name ends in ``.gz``), streamed: the
    file is counted once, then parsed :data:`CHUNK_ROWS` rows at a time into arrays made
    for it (memory: 8 bytes per number, about 32 bytes a row for four columns; a 10 M-row
    file once took 3.4 GB as rows of text). :func:`iter_csv` reads it in pieces instead.

    :param columns: maps our column name (``time_s``, ``current_a``, ...) to the file's
        header name, for files that name their columns differently.
    :param limits: accepted (low, high) per column, default :data:`LIMITS`.
    """
    [recording] = _pieces(Path(path), columns, limits, None)
    return recording


def iter_csv(path: str | Path, columns: Mapping[str, str] | None = None,
             limits: Mapping[str, tuple[float, float]] | None = None,
             piece_rows: int | None = None) -> Iterator[Recording]:
    """:func:`read_csv`'s recording as consecutive pieces of at most ``piece_rows`` rows
    (default :data:`CHUNK_ROWS`; each a :class:`Recording`; the same checks, errors
    naming rows of the whole file): memory of one piece, whatever the file's length."""
    return _pieces(Path(path), columns, limits, piece_rows or CHUNK_ROWS)


def _pieces(path: Path, columns: Mapping[str, str] | None,
            limits: Mapping[str, tuple[float, float]] | None,
            piece_rows: int | None) -> Iterator[Recording]:
    """The CSV as pieces of ``piece_rows`` rows, or whole (one piece) if None."""
    limits = LIMITS if limits is None else {**LIMITS, **limits}
    names = {key: key for key in (*REQUIRED, *OPTIONAL_FLOAT, "segment")}
    names.update(columns or {})
    blanks = 0  # blank rows since the last data row: trailing ones are dropped
    chunk_rows = CHUNK_ROWS if piece_rows is None else min(CHUNK_ROWS, piece_rows)
    try:
        with open_text(path) as fh:
            reader = csv.reader(_lines(fh, path))
            header = [h.strip() for h in next(reader)]
            index = _header_index(path, header, names)
            table = _Columns(path, index, names, limits,
                             _count_lines(path) if piece_rows is None else piece_rows)
            chunk: list[list[str]] = []
            for row in reader:
                if not any(cell.strip() for cell in row):
                    blanks += 1
                    continue
                if blanks:
                    raise RecordingError(f"{path}: row {table.offset + table.rows + len(chunk) + 2}"
                                         ": a blank row between data rows")
                chunk.append(row)
                if len(chunk) >= chunk_rows:
                    table.add(chunk)
                    chunk = []
                    if table.rows == piece_rows:
                        yield table.take()
            table.add(chunk)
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
    if not table.offset + table.rows:
        raise RecordingError(f"{path}: header only, no data rows")
    if table.rows:
        yield table.take(more=False)


def _header_index(path: Path, header: list[str], names: Mapping[str, str]) -> dict[str, int]:
    """Column positions by header name; refuses a name given twice or a missing column."""
    seen: set[str] = set()
    for h in header:
        if h in seen and h:
            raise RecordingError(f"{path}: column {h!r} appears twice in the header")
        seen.add(h)
    index = {h: i for i, h in enumerate(header)}
    for key in REQUIRED:
        if names[key] not in index:
            raise RecordingError(f"{path}: missing column {names[key]!r} (have {header})")
    return index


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
               "soc_true": "{:.6f}", "up_true_v": "{:.6f}", "temperature_c": "{:.2f}"}
        for r in range(len(recording)):
            writer.writerow(
                [fmt[name].format(a[r]) if name in fmt else a[r] for name, a in cols]
            )
