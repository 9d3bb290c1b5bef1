"""The estimator's state on disk: atomic, versioned, checksummed, so a restart resumes.

File form (one JSON object, UTF-8, keys in this order)::

    {"format": "bms-node-state", "version": 1, "saved_at_unix_s": 1765612800.25,
     "sha256": "<64 hex>", "payload": {...the estimator's snapshot...}}

``sha256`` is the SHA-256 of the *canonical* JSON (sorted keys, no spaces, ASCII) of the
other four fields: it covers the payload and the timestamp too. A damaged file that still
parses is reported as a checksum mismatch, or as incompatible if the damage hit the
``format`` or ``version`` field (those are checked first, so a future format can change
the checksum scheme). Floats are written with ``repr`` precision, so a
payload round-trips bit for bit; NaN and infinities are refused on save.

:meth:`StateStore.save` never leaves a partial file under the real name: it writes a
temporary file in the same directory, flushes and fsyncs it, ``os.replace``\\ s it over the
old file and fsyncs the directory. A crash at any point leaves either the old file or the
new one; leftover temporary files (``.<name>.*.tmp``) are ignored by :meth:`~StateStore.load`
and removed by the first :meth:`~StateStore.save`. :class:`BackgroundSaver` does the
writing on a worker thread, so a slow fsync never delays the estimator's cycle.

The payload is any JSON object with string keys (numbers, lists, nested objects; objects
with a ``tolist()`` method such as numpy arrays are written as lists and come back as lists).

One file, one process: :meth:`StateStore.claim` takes an exclusive ``flock`` on the lock
file beside it (``.<name>.lock``, holding the holder's pid), so a second daemon on the same
file is refused and told whose it is, and refuses a path that holds something other than a
state file of this program (a node.yaml, say): :meth:`~StateStore.save` never replaces such
a file either. :func:`check_resumable` range-checks the numbers of a resumed node snapshot
against the cell file and the input limits (:class:`ResumeLimits`): a hand-edited state
with a recomputed checksum is refused like a corrupt one.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import math
import os
import re
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

FORMAT = "bms-node-state"
VERSION = 1
MAX_FILE_BYTES = 16 * 1024 * 1024
_TEMP_SUFFIX = ".tmp"
_LOCK_SUFFIX = ".lock"
#: A state file of this program: a JSON object whose first ``_MAGIC_BYTES`` bytes hold the
#: format field (the writer puts it first; a hand edit with jq or json.dump keeps it early)
_MAGIC = re.compile(rb'\A\s*\{[^\x00]*?"format"\s*:\s*"' + FORMAT.encode() + rb'"')
_MAGIC_BYTES = 4096
SAVE_ERROR_INTERVAL_S = 30.0  # BackgroundSaver reports a failing save at most this often
_KINDS = ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory"))


def _kind(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def check_path(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be a state file, or None if it can (missing, or a regular file
    owned by this user). Symbolic links are not followed: a link is refused, whatever it
    points to, and so is a FIFO, a device, a socket or a directory. Nothing is opened, so
    a FIFO cannot block this check."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"cannot be examined: {exc.strerror}"
    if not stat.S_ISREG(st.st_mode):
        return f"is {_kind(st.st_mode)}, not a regular file (refused: never followed or replaced)"
    if st.st_uid != os.geteuid():
        return (f"is owned by uid {st.st_uid}, not by this process (uid {os.geteuid()}): "
                "refused, it is not ours to replace")
    return None


class StateFileError(Exception):
    """A state file cannot be used; the message names the file and the case.

    :ivar path: the state file concerned.
    """

    def __init__(self, path: Path, message: str) -> None:
        super().__init__(f"state file {path}: {message}")
        self.path = path
        self.detail = message


class StateFileMissing(StateFileError):
    """The state file (or its directory) does not exist: a first start."""


class StateFileUnreadable(StateFileError):
    """The state file exists but cannot be read (permissions, a directory, too large)."""


class StateFileTruncated(StateFileError):
    """The state file is empty, truncated or otherwise not valid JSON."""


class StateFileCorrupt(StateFileError):
    """The state file parses but its checksum does not match its content."""


class StateFileIncompatible(StateFileError):
    """The state file is not a bms-node state document or has another format version."""


class StateFileForeign(StateFileError):
    """The path holds a file that is not a bms-node state file: it is never replaced."""


class StateFileLocked(StateFileError):
    """Another process (another daemon) holds the state file."""


class StatePayloadError(StateFileError):
    """The payload is of the wrong type (on load), or cannot be written as JSON (on save)."""


class StateWriteError(StateFileError):
    """The state file could not be written (directory missing, disk full, permissions)."""


@dataclass(frozen=True)
class SavedState:
    """A loaded state file: the payload and when it was written (wall clock, Unix s)."""

    payload: dict[str, Any]
    saved_at_unix_s: float


@dataclass(frozen=True)
class ResumeLimits:
    """What the numbers of a resumed node snapshot may be (:func:`check_resumable`); the
    daemon derives them from the cell file, the input limits and the estimator's settings.

    :param current_min_a: lowest current (A) the estimator can have been given.
    :param current_max_a: highest current (A).
    :param voltage_max_v: the cell's highest voltage (V): no polarization, bias or
        slow-branch voltage is larger, and no innovation power exceeds its square (V²).
    :param transient_max_a: largest current transient (A): a full swing per sample, summed
        over the transient's decay time.
    :param rp_max_ohm: largest polarization resistance (Ω) the estimate can report.
    """

    current_min_a: float
    current_max_a: float
    voltage_max_v: float
    transient_max_a: float
    rp_max_ohm: float


#: Rows of the estimator's state array (bms_node.estimation.gaussian): SOC, Up, bias and
#: their variances, checked by :func:`check_resumable` (SOC in [0, 1] by the estimator).
_UP_ROW, _BIAS_ROW, _P00_ROW, _P11_ROW, _P22_ROW = 1, 2, 3, 6, 8


def check_resumable(path: Path, payload: Mapping[str, Any], limits: ResumeLimits) -> None:
    """Refuse a node snapshot (``{"estimator": ..., "estimate": ...}``) that holds a number
    no run can have produced: every number the estimator carries from sample to sample
    (previous current, transient, innovation power, slow-branch voltage, the wp tracker's
    currents, each particle's Up, bias and variances) and the saved estimate, against
    ``limits``. What is absent or not a number is left to the estimator's own restore.

    :raises StatePayloadError: naming the field, its value and the range."""
    cur, volt = (limits.current_min_a, limits.current_max_a), (-limits.voltage_max_v,
                                                              limits.voltage_max_v)
    power = (0.0, limits.voltage_max_v ** 2)

    def check(where: str, value: Any, bounds: tuple[float, float], unit: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return
        low, high = bounds
        if not low <= value <= high:
            raise StatePayloadError(path, f"{where} = {value!r:.40} outside [{low:.4g}, "
                                    f"{high:.4g}]{unit}: no run gives that, not resumed")

    def items(value: Any) -> list[Any]:
        return value if isinstance(value, list) else []

    estimate = payload.get("estimate")
    if isinstance(estimate, Mapping):
        for key, bounds, unit in (("soc", (0.0, 1.0), ""), ("soc_std", (0.0, 1.0), ""),
                                  ("wp", (0.0, 1.0), ""), ("up_v", volt, " V"),
                                  ("rp_ohm", (0.0, limits.rp_max_ohm), " Ω")):
            value = estimate.get(key)
            if isinstance(value, list):  # one number per cell
                for c, v in enumerate(value):
                    check(f"estimate.{key}[{c}]", v, bounds, unit)
            else:
                check(f"estimate.{key}", value, bounds, unit)
    est = payload.get("estimator")
    if not isinstance(est, Mapping):
        return
    check("estimator.previous_current_a", est.get("previous_current_a"), cur, " A")
    check("estimator.transient_a", est.get("transient_a"), (0.0, limits.transient_max_a), " A")
    for i, v in enumerate(items(est.get("excess_v2"))):
        check(f"estimator.excess_v2[{i}]", v, power, " V²")
    check("estimator.slow_v", est.get("slow_v"), volt, " V")
    rows = items(est.get("state"))
    for row, name, bounds, unit in ((_UP_ROW, "Up", volt, " V"), (_BIAS_ROW, "bias", volt, " V"),
                                    (_P00_ROW, "SOC variance", (0.0, 1.0), ""),
                                    (_P11_ROW, "Up variance", power, " V²"),
                                    (_P22_ROW, "bias variance", power, " V²")):
        for k, v in enumerate(items(rows[row]) if len(rows) > row else []):
            check(f"estimator.state[{row}][{k}] ({name})", v, bounds, unit)
    tracker = est.get("wp_tracker")
    if isinstance(tracker, Mapping):
        check("estimator.wp_tracker.previous_current_a", tracker.get("previous_current_a"),
              cur, " A")
        for k, entry in enumerate(items(tracker.get("window"))):
            if isinstance(entry, list) and len(entry) == 2:
                check(f"estimator.wp_tracker.window[{k}] current", entry[0], cur, " A")
                check(f"estimator.wp_tracker.window[{k}] dt", entry[1], (0.0, 3600.0), " s")
        sums = items(tracker.get("sums"))
        if len(sums) == 3 and all(isinstance(v, int | float) for v in sums):
            seconds = sum(e[1] for e in items(tracker.get("window"))
                          if isinstance(e, list) and len(e) == 2
                          and isinstance(e[1], int | float)) + 1.0
            peak = max(-cur[0], cur[1])
            for i, bound in enumerate((seconds, peak * seconds, peak * peak * seconds)):
                check(f"estimator.wp_tracker.sums[{i}]", sums[i],
                      (0.0 if i != 1 else -2.0 * bound, 2.0 * bound), "")


def _dumps(value: Any) -> str:
    """Canonical JSON: sorted keys, compact, ASCII, finite numbers only."""
    return json.dumps(
        value, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_to_json
    )


def _to_json(value: Any) -> Any:
    tolist = getattr(value, "tolist", None)
    if tolist is None:
        raise TypeError(f"{type(value).__name__} is not JSON serializable")
    return tolist()


def _checksum(payload_json: str, saved_at_json: str) -> str:
    """SHA-256 of the canonical JSON of the four header/payload fields (keys sorted)."""
    digest = hashlib.sha256()
    for part in (
        '{"format":', json.dumps(FORMAT), ',"payload":', payload_json,
        ',"saved_at_unix_s":', saved_at_json, ',"version":', str(VERSION), "}",
    ):
        digest.update(part.encode("ascii"))
    return digest.hexdigest()


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name} is not allowed")


class StateStore:
    """One state file: atomic :meth:`save`, checked :meth:`load`, throttled by :meth:`take_due`.

    :param path: the state file, e.g. ``/var/lib/bms-node/state.json``. Its directory must
        exist (systemd's ``StateDirectory=`` creates it); it is not created here, so a wrong
        path is reported instead of silently writing somewhere unexpected.
    :param min_interval_s: smallest time between two saves :meth:`take_due` allows (s).
    """

    def __init__(self, path: str | os.PathLike[str], min_interval_s: float = 1.0) -> None:
        if not min_interval_s >= 0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s!r}")
        self.path = Path(path)
        self.min_interval_s = float(min_interval_s)
        self._last_attempt_s: float | None = None
        self._cleaned = False
        self._lock_fd: int | None = None

    # -- ownership --------------------------------------------------------------------------

    @property
    def lock_path(self) -> Path:
        """The lock file beside the state file (``.<name>.lock``)."""
        return self.path.with_name(f".{self.path.name}{_LOCK_SUFFIX}")

    def claim(self) -> str | None:
        """Take the state file for this process until :meth:`release`: an exclusive
        ``flock`` on :attr:`lock_path` (created if need be, the pid written into it), and
        a check that the file, if there is one, is a state file of this program.

        Returns why no lock could be taken when that is not another holder (the directory
        does not exist yet, a read-only one): the caller may go on, and saves report
        their own errors. :raises StateFileLocked: another process holds it (its pid named
        if it wrote one). :raises StateFileForeign: the file is something else."""
        if self._lock_fd is None:
            flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC
            try:
                fd = os.open(self.lock_path, flags, 0o600)
            except OSError as exc:
                return f"lock file {self.lock_path} cannot be opened: {exc.strerror or exc}"
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode("ascii", "replace").strip()
                os.close(fd)
                who = f"pid {holder}" if holder.isdigit() else "pid unknown"
                raise StateFileLocked(
                    self.path, f"is in use by another process ({who}; lock {self.lock_path}):"
                    " refused, two daemons on one state file would overwrite each other"
                ) from None
            except OSError as exc:
                os.close(fd)
                return f"lock file {self.lock_path} cannot be locked: {exc.strerror or exc}"
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode("ascii"))
            self._lock_fd = fd
        problem = self._foreign()
        if problem is not None:
            self.release()
            raise StateFileForeign(self.path, problem)
        return None

    def release(self) -> None:
        """Give up the lock of :meth:`claim` (closing the lock file; it stays on disk)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def _foreign(self) -> str | None:
        """Why the file at :attr:`path` must not be replaced: it exists and is not empty,
        and its first bytes are not a state document's (None: absent, empty or ours;
        what is not a regular file is :func:`check_path`'s to refuse)."""
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError:
            return None
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                return None
            head = os.read(fd, _MAGIC_BYTES)
        except OSError:
            return None
        finally:
            os.close(fd)
        if not head or _MAGIC.match(head):
            return None
        start = head[:40].decode("utf-8", "replace")
        return (f"holds something else (starting {start!r}), not a {FORMAT} file: refused, "
                "it is never overwritten; point state_file at a path of its own")

    # -- load -------------------------------------------------------------------------------

    def load(self) -> dict[str, Any]:
        """Return the saved payload, or raise a :class:`StateFileError` subclass saying why not."""
        return self.read().payload

    def read(self) -> SavedState:
        """Like :meth:`load`, also returning the time the state was saved."""
        raw = self._read_bytes()
        if not raw:
            raise StateFileTruncated(self.path, "is empty (0 bytes), not a state document")
        try:
            document = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
        except UnicodeDecodeError as exc:
            raise StateFileTruncated(
                self.path, f"is not valid UTF-8 JSON (byte {exc.start}): corrupt or not ours"
            ) from None
        except ValueError as exc:  # json.JSONDecodeError is a ValueError
            raise StateFileTruncated(
                self.path, f"is truncated or not valid JSON ({len(raw)} bytes): {exc}"
            ) from None
        return self._check(document)

    def _read_bytes(self) -> bytes:
        if not self.path.parent.is_dir():
            raise StateFileMissing(
                self.path, f"does not exist (directory {self.path.parent} does not exist)"
            )
        # O_NOFOLLOW: a symlink fails (ELOOP) instead of being read through; O_NONBLOCK: a
        # FIFO opens at once instead of waiting for a writer (and is then refused by fstat)
        flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(self.path, flags)
        except FileNotFoundError:
            raise StateFileMissing(self.path, "does not exist") from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise StateFileUnreadable(
                    self.path, "is a symbolic link (refused: never followed)") from None
            if exc.errno == errno.EISDIR:
                raise StateFileUnreadable(self.path, "is a directory, not a file") from None
            raise StateFileUnreadable(self.path, f"cannot be read: {exc.strerror}") from None
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise StateFileUnreadable(
                    self.path, f"is {_kind(st.st_mode)}, not a regular file (refused)")
            if st.st_size > MAX_FILE_BYTES:
                raise StateFileUnreadable(
                    self.path, f"is {st.st_size} bytes, larger than the {MAX_FILE_BYTES} allowed"
                )
            chunks, total = [], 0
            while total <= MAX_FILE_BYTES:  # bounded even if the size changes under us
                chunk = os.read(fd, min(1 << 20, MAX_FILE_BYTES + 1 - total))
                if not chunk:
                    break
                chunks.append(chunk)
                total += len(chunk)
            if total > MAX_FILE_BYTES:
                raise StateFileUnreadable(
                    self.path, f"grew past the {MAX_FILE_BYTES} bytes allowed while read")
            return b"".join(chunks)
        except OSError as exc:
            raise StateFileUnreadable(self.path, f"cannot be read: {exc.strerror}") from None
        finally:
            os.close(fd)

    def _check(self, document: Any) -> SavedState:
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            found = document.get("format") if isinstance(document, dict) else type(document)
            raise StateFileIncompatible(
                self.path, f"is not a {FORMAT!r} document (format field: {found!r})"
            )
        version = document.get("version")
        if version != VERSION or isinstance(version, bool):
            raise StateFileIncompatible(
                self.path,
                f"has format version {version!r}; this bms-node reads version {VERSION} only",
            )
        missing = [k for k in ("saved_at_unix_s", "sha256", "payload") if k not in document]
        if missing:
            raise StateFileIncompatible(self.path, f"lacks field(s) {', '.join(missing)}")
        payload, saved_at, stored = (
            document["payload"], document["saved_at_unix_s"], document["sha256"]
        )
        actual = _checksum(_dumps(payload), _dumps(saved_at))
        if stored != actual:
            raise StateFileCorrupt(
                self.path, f"checksum mismatch (stored sha256 {str(stored)[:16]}…, "
                f"content hashes to {actual[:16]}…): the file is corrupt",
            )
        if not isinstance(payload, dict):
            raise StatePayloadError(
                self.path, f"payload is a JSON {type(payload).__name__}, expected an object"
            )
        if not isinstance(saved_at, int | float) or isinstance(saved_at, bool):
            raise StatePayloadError(
                self.path, f"saved_at_unix_s is {saved_at!r}, expected a number"
            )
        return SavedState(payload, float(saved_at))

    # -- save -------------------------------------------------------------------------------

    def save(self, snapshot: Mapping[str, Any], saved_at_unix_s: float | None = None) -> None:
        """Write ``snapshot`` atomically (temp file, fsync, rename, fsync of the directory).

        :param snapshot: JSON object with string keys; finite numbers only.
        :param saved_at_unix_s: wall-clock time recorded in the file (s since the Unix
            epoch); defaults to ``time.time()``. It is information for the reader only.
        :raises StatePayloadError: the snapshot is not JSON-serializable (nothing written).
        :raises StateWriteError: the file could not be written; the old file is intact.
        """
        if not isinstance(snapshot, Mapping):
            raise StatePayloadError(
                self.path, f"snapshot is a {type(snapshot).__name__}, expected a mapping"
            )
        saved_at = time.time() if saved_at_unix_s is None else float(saved_at_unix_s)
        if not math.isfinite(saved_at):
            raise StatePayloadError(self.path, f"saved_at_unix_s is {saved_at!r}")
        try:
            payload_json = _dumps(dict(snapshot))
        except (TypeError, ValueError) as exc:
            raise StatePayloadError(self.path, f"snapshot cannot be saved as JSON: {exc}") from None
        saved_at_json = _dumps(saved_at)
        text = (
            f'{{"format":{json.dumps(FORMAT)},"version":{VERSION},'
            f'"saved_at_unix_s":{saved_at_json},'
            f'"sha256":"{_checksum(payload_json, saved_at_json)}",'
            f'"payload":{payload_json}}}\n'
        )
        self._write_atomically(text.encode("ascii"))

    def _write_atomically(self, data: bytes) -> None:
        directory = self.path.parent
        if not directory.is_dir():
            raise StateWriteError(
                self.path, f"cannot be written: directory {directory} does not exist"
            )
        problem = check_path(self.path) or self._foreign()
        if problem is not None:
            raise StateWriteError(self.path, f"not written: {problem}")
        if not self._cleaned:
            self.remove_stale_temp_files()
            self._cleaned = True
        tmp_name: str | None = None
        try:
            fd, tmp_name = tempfile.mkstemp(
                dir=directory, prefix=f".{self.path.name}.", suffix=_TEMP_SUFFIX
            )
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            problem = check_path(self.path) or self._foreign()  # again: it may have been
            if problem is not None:                             # swapped meanwhile
                raise StateWriteError(self.path, f"not written: {problem}")
            os.replace(tmp_name, self.path)
            tmp_name = None
            dir_fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
            try:
                os.fsync(dir_fd)
            except OSError as exc:  # some file systems cannot fsync a directory
                if exc.errno not in (errno.EINVAL, errno.ENOTSUP):
                    raise
            finally:
                os.close(dir_fd)
        except OSError as exc:
            raise StateWriteError(
                self.path, f"cannot be written: {exc.strerror or exc}"
            ) from None
        finally:
            if tmp_name is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp_name)

    def remove_stale_temp_files(self) -> list[Path]:
        """Delete temporary files a crashed :meth:`save` left next to the state file.

        Only ``.<name>.*.tmp`` files are touched. Returns the paths removed.
        """
        removed = []
        for stale in self.path.parent.glob(f".{self.path.name}.*{_TEMP_SUFFIX}"):
            with contextlib.suppress(OSError):
                stale.unlink()
                removed.append(stale)
        return removed

    # -- throttling -------------------------------------------------------------------------

    def due(self, now_s: float) -> bool:
        """Whether a save is due at ``now_s`` (any monotonic clock, s; a clock that went
        backwards: due)."""
        last = self._last_attempt_s
        return last is None or now_s - last >= self.min_interval_s or now_s < last

    def take_due(self, now_s: float) -> bool:
        """If a save is due at ``now_s``, count ``now_s`` as the latest attempt; say whether.
        A failed save counts as an attempt, so a full disk gives one error per interval."""
        if not self.due(now_s):
            return False
        self._last_attempt_s = now_s
        return True


class BackgroundSaver:
    """Writes a :class:`StateStore`'s snapshots on a worker thread, off the caller's cycle.

    A save costs about 1.6 ms of CPU, but its wall time is set by the two fsyncs and can
    reach tens of ms on a busy or slow disk; here it does not delay the caller. Only the
    newest snapshot matters: one submitted while an older one still waits replaces it.

    Failed saves are reported, not repeated: ``on_error`` gets the first failure at once,
    then at most one per ``error_interval_s`` (a :class:`StateFileError` then says how many
    more failed meanwhile); :meth:`close` logs the exact totals if any save failed, so an
    unwritable directory gives a handful of lines, not one ERROR per save.

    :param store: where to write.
    :param on_error: called on the worker thread with each reported exception a save raises
        (normally a :class:`StateFileError`); it must not raise.
    :param error_interval_s: smallest time between two reported failures (s).
    :param clock: monotonic seconds (injectable for tests).
    """

    def __init__(self, store: StateStore, on_error: Callable[[Exception], None],
                 error_interval_s: float = SAVE_ERROR_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.store = store
        self._on_error = on_error
        self._wake = threading.Condition()
        self._pending: tuple[Mapping[str, Any], float | None] | None = None
        self._closing = False
        self.error_interval_s = error_interval_s
        self._clock = clock
        self.saves = 0  # attempted
        self.failures = 0
        self._reported_at: float | None = None
        self._unreported = 0
        self._last_error: Exception | None = None
        self._thread = threading.Thread(
            target=self._run, name=f"state-saver:{store.path.name}", daemon=True
        )
        self._thread.start()

    def submit(self, snapshot: Mapping[str, Any], saved_at_unix_s: float | None = None) -> None:
        """Queue ``snapshot`` (a fresh object the caller no longer changes); never blocks."""
        with self._wake:
            if self._closing:
                raise RuntimeError(f"{self.store.path}: BackgroundSaver is closed")
            self._pending = (snapshot, saved_at_unix_s)
            self._wake.notify()

    def close(self, timeout_s: float | None = 10.0) -> bool:
        """Write the pending snapshot, stop the worker; return whether it finished in time."""
        with self._wake:
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout_s)
        done = not self._thread.is_alive()
        if self.failures:
            log.error("state file %s: %d of %d saves failed (last: %s)", self.store.path,
                      self.failures, self.saves, self._last_error)
        return done

    def _run(self) -> None:
        while True:
            with self._wake:
                while self._pending is None and not self._closing:
                    self._wake.wait()
                job, self._pending = self._pending, None
            if job is None:
                return
            self.saves += 1
            try:
                self.store.save(*job)
            except Exception as exc:  # the worker must outlive any one failed save
                self.failures += 1
                self._last_error = exc
                self._report(exc)

    def _report(self, exc: Exception) -> None:
        now = self._clock()
        last = self._reported_at
        if last is not None and 0 <= now - last < self.error_interval_s:
            self._unreported += 1
            return
        if self._unreported and isinstance(exc, StateFileError):
            assert last is not None  # saves go unreported only after one was reported
            exc = type(exc)(exc.path, f"{exc.detail} ({self._unreported} more failed "
                            f"saves in the last {now - last:.0f} s)")
        self._reported_at, self._unreported = now, 0
        self._on_error(exc)
