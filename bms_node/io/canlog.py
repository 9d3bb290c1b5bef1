"""Read a CAN log (any format python-can reads) into a :class:`~bms_node.recording.Recording`.

Formats: ``.asc``, ``.blf``, ``.csv`` (python-can's), ``.db``, ``.log`` (candump ``-L``),
``.mf4`` (needs python-can's optional ``asammdf``), ``.trc``, each also gzip-compressed
(``.asc.gz``); read with :class:`can.LogReader`.

Measurement frames are accepted exactly as the daemon accepts them
(:class:`bms_node.service.rx.InputValidator`: length, E2E CRC, alive counter, value range).
They are PACK_Measurement of ``dbc/bms.dbc``, or with a signal map
(:class:`~bms_node.can.signal_map.MappedInput`) the user's message, scaled to one cell.

Time base (the sample index × the sample period, never the raw log timestamps):

- with an alive counter (PACK_Measurement, or a map with ``e2e: true``): counter steps,
  as the daemon's Δt. ``bms-node evaluate`` on a log and a daemon fed the log by
  ``canplayer`` see the same samples with the same Δt.
- without (``e2e: false``): each frame is the next sample, one period after the one before;
  it counts as more periods only when its log timestamp is more than half a period past
  that sample clock (lost samples): sample k's index is max(index_(k−1) + 1,
  round((t_k − t_0) / period)). So bursts (a logger or gateway writing frames late, several
  at one instant), duplicate and near-duplicate or even backward timestamps keep one
  period per frame, and a real gap still shows.

SIM_Truth frames, where present (native logs), give ``soc_true`` and ``up_true_v`` (matched
by alive counter to the measurement just before them); if the log ends between a
measurement and its truth frame, that last measurement is dropped.

A log cut short (a copy interrupted, a logger killed) is read up to where it stops and
reported with a warning (logger ``bms_node.io.canlog``) naming the file, the byte and the
frames read: a text log whose last line has no line end, a BLF log shorter than its header
says, a reader error after the first frame (a gzip stream that ends early, an unparsable
line); a reader error before any frame is still an error.
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path

import can
import numpy as np

from bms_node.can.codec import MEASUREMENT, TRUTH, BmsCodec, FrameError, MeasurementDecoder
from bms_node.can.signal_map import MappedInput
from bms_node.recording import MAX_TIME_STEP_S, Recording, RecordingError
from bms_node.service.config import InputLimits
from bms_node.service.rx import InputValidator

log = logging.getLogger(__name__)

#: suffixes :class:`can.LogReader` reads (each also with ``.gz`` appended)
LOG_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")
#: the text formats among them: one frame per line
_TEXT_SUFFIXES = (".asc", ".csv", ".log", ".trc")


def log_suffix(path: str | Path) -> str | None:
    """The python-can log suffix of ``path`` (``.asc``, ``.asc.gz``, ...), or None."""
    suffixes = [s.lower() for s in Path(path).suffixes[-2:]]
    if suffixes and suffixes[-1] == ".gz":
        return suffixes[0] + ".gz" if len(suffixes) == 2 and suffixes[0] in LOG_SUFFIXES else None
    return suffixes[-1] if suffixes and suffixes[-1] in LOG_SUFFIXES else None


def timestamp_index(stamps: Sequence[float], period_s: float, source: str) -> np.ndarray:
    """Sample index of each frame from its log timestamp (s): the next one after the one
    before, or later when the timestamp is more than half a period past that (see the
    module docstring). :raises RecordingError: a gap longer than one day."""
    index = np.empty(len(stamps), dtype=np.int64)
    t0, k = stamps[0], 0
    index[0] = 0
    for row, ts in enumerate(stamps[1:], start=1):
        nxt = max(k + 1, round((ts - t0) / period_s))
        if (nxt - k) * period_s > MAX_TIME_STEP_S:
            raise RecordingError(f"{source}: measurement frame {row + 1} at timestamp {ts:.6f} "
                                 f"s: {(nxt - k) * period_s:g} s after the one before, more "
                                 f"than {MAX_TIME_STEP_S:g} s")
        index[row] = k = nxt
    return index


def log_frames(path: Path) -> Iterator[can.Message]:
    """The log's frames, with python-can's reader errors as :class:`RecordingError`; a log
    cut short yields what precedes the cut and logs a warning saying where it stops."""
    try:
        reader = can.LogReader(path)
    except (ImportError, NotImplementedError):  # .mf4 without python-can's asammdf
        raise RecordingError(f"{path}: reading {log_suffix(path)} needs python-can's "
                             "optional asammdf (pip install 'python-can[mf4]'), or convert "
                             "the log first: python -m can.logconvert IN OUT.blf") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except Exception as exc:  # python-can's readers raise many kinds (struct, zlib, BLF, ...)
        raise _unreadable(path, exc) from None
    count, last_s = 0, math.nan
    try:
        with reader:
            for frame in reader:
                count, last_s = count + 1, frame.timestamp
                yield frame
    except Exception as exc:  # as above, while reading on
        if not count:
            raise _unreadable(path, exc) from None
        where = _cut(path)
        if where is None and isinstance(exc, EOFError):  # gzip: the stream ended early
            where = f"at byte {os.path.getsize(path)}, the end of the file, inside its stream"
        log.warning("%s: truncated or damaged: reading stops %s (%s: %s); scoring the %d "
                    "frames before it (the last at log time %.6f s)", path,
                    where or f"at frame {count + 1}", type(exc).__name__,
                    " ".join(str(exc).split())[:120], count, last_s)
        return
    where = _cut(path, getattr(reader, "file_size", None))
    if where is not None:
        log.warning("%s: truncated: it stops %s; scoring the %d frames before it (the last "
                    "at log time %.6f s)", path, where, count, last_s)


def _cut(path: Path, header_size: int | None = None) -> str | None:
    """Where an uncompressed log ends mid-record, or None: a text log's last line without
    its line end (from its first byte), a BLF log shorter than ``header_size`` (bytes, as
    its header says). (A gzip-compressed log that ends early says so by its reader's
    error.)"""
    suffix = log_suffix(path)
    try:
        size = os.path.getsize(path)
        if suffix in _TEXT_SUFFIXES and size:
            with path.open("rb") as fh:
                fh.seek(max(0, size - (1 << 16)))
                tail = fh.read()
            if not tail.endswith(b"\n"):
                end = tail.rfind(b"\n")
                if end < 0 and len(tail) < size:
                    return f"mid-line (its last {len(tail)} of {size} bytes have no line end)"
                start = size - len(tail) + end + 1
                return f"mid-line at byte {start} of {size} (its last line has no line end)"
    except OSError:
        return None
    if suffix == ".blf" and isinstance(header_size, int) and header_size > size:
        return f"at byte {size}, where its header says it has {header_size} bytes"
    return None


def _unreadable(path: Path, exc: Exception) -> RecordingError:
    return RecordingError(f"{path}: not a readable {log_suffix(path)} log: "
                          f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}")


def read_log(path: str | Path, codec: BmsCodec | None = None,
             decoder: MappedInput | None = None, sample_period_s: float = 0.1,
             limits: InputLimits | None = None, max_counter_jump: int = 3) -> Recording:
    """Decode the measurement (and truth) frames of log ``path``.

    :param decoder: a signal map's input (foreign DBC, one cell's values); default
        ``codec``'s PACK_Measurement, with ``sample_period_s`` (the map has its own).
    :param limits: per cell (after the map's scaling), default :class:`InputLimits`.
    :raises RecordingError: no such file, an unreadable log, or no valid measurement frame;
        the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file" if not path.exists()
                             else f"{path}: not a regular file")
    codec = codec or BmsCodec()
    source: MeasurementDecoder
    if decoder is not None:
        source, name, extended = decoder, decoder.input_name, decoder.is_extended_id
        period, has_counter, truth_id = decoder.sample_period_s, decoder.has_counter, None
    else:
        source, name, extended = codec, MEASUREMENT, False
        period, has_counter, truth_id = sample_period_s, True, codec.frame_id(TRUTH)
    validator = InputValidator(source, limits or InputLimits(), max_counter_jump, period)
    meas_id = source.input_frame_id
    periods, stamps, current, voltage, soc_true, up_true = [], [], [], [], [], []
    rejected: Counter = Counter()
    first_rejection = ""
    last_counter = None
    for frame in log_frames(path):
        if frame.is_error_frame or frame.is_extended_id != extended:
            continue
        if frame.arbitration_id == meas_id:
            try:
                sample, steps = validator.accept(frame)
            except FrameError as exc:
                rejected[exc.reason] += 1
                first_rejection = first_rejection or str(exc)
                continue
            periods.append(steps)
            stamps.append(frame.timestamp)
            current.append(sample.current_a)
            voltage.append(sample.voltage_v)
            soc_true.append(math.nan)
            up_true.append(math.nan)
            last_counter = sample.counter
        elif frame.arbitration_id == truth_id and current:
            try:
                truth = codec.decode_truth(frame)
            except FrameError:
                continue
            if truth.counter == last_counter:
                soc_true[-1], up_true[-1] = truth.soc, truth.up_v
    if not current:
        raise RecordingError(f"{path}: no valid {name} frame (0x{meas_id:X}); rejected: "
                             f"{dict(rejected) or 'none'}"
                             + (f"; first: {first_rejection}" if first_rejection else "")
                             + ("" if decoder is None or not first_rejection else
                                " (one cell's values, after the map's scaling)")
                             + ("; another vehicle's bus needs a signal map and its DBC"
                                if decoder is None and not rejected else ""))
    soc, up = np.array(soc_true), np.array(up_true)
    n = len(current)
    missing = np.flatnonzero(np.isnan(soc))
    if 0 < missing.size < n and (missing == np.arange(n - missing.size, n)).all():
        n -= missing.size  # the log ends between a measurement and its truth frame
    has_truth = not np.isnan(soc[:n]).any()
    if has_counter:
        index = np.cumsum(periods[:n]) - periods[0]
    else:
        index = timestamp_index(stamps[:n], period, str(path))
    return Recording(index * period, np.array(current[:n]), np.array(voltage[:n]),
                     soc[:n] if has_truth else None, up[:n] if has_truth else None,
                     source=str(path))
