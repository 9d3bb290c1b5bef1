"""Logging to stderr in a journald-friendly form.

Under systemd (stderr is the journal stream named by ``$JOURNAL_STREAM``) each line starts
with a ``<N>`` syslog priority prefix, which journald turns into the entry's priority;
elsewhere lines read ``LEVEL name: message``. No timestamps: journald adds its own.
"""

from __future__ import annotations

import logging
import os
import sys
import time

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
             logging.CRITICAL: 2}


def _stderr_is_journal() -> bool:
    stream = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError):
        return False
    return stream == f"{st.st_dev}:{st.st_ino}"


class JournalFormatter(logging.Formatter):
    """``<N>name: message`` with N the syslog priority of the record's level."""

    def format(self, record: logging.LogRecord) -> str:
        prio = _PRIORITY.get(record.levelno, 6)
        return f"<{prio}>{record.name}: {super().format(record)}"


def setup_logging(level: str = "info", journal: bool | None = None) -> None:
    """Send the ``bms_node`` loggers to stderr at ``level``.

    :param journal: force (True) or suppress (False) the ``<N>`` prefixes; default: detect.
    """
    handler = logging.StreamHandler(sys.stderr)
    if journal if journal is not None else _stderr_is_journal():
        handler.setFormatter(JournalFormatter("%(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("bms_node")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


class RateLimitedLog:
    """Logs the first event of each kind at once, then at most one summary per ``interval_s``.

    :param clock: monotonic seconds (injectable for tests).
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0,
                 clock=time.monotonic) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self.clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, kind: str, message: str, now_s: float | None = None) -> None:
        """Log ``message`` unless a ``kind`` event was logged less than ``interval_s`` ago.

        :param now_s: the caller's monotonic time, if it has it (saves a clock read).
        """
        now = self.clock() if now_s is None else now_s
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        more = self._suppressed.pop(kind, 0)
        # more > 0 only for a kind logged before, so last is set (the test says so to mypy)
        suffix = (f" ({more} more {kind} events in the last {now - last:.0f} s)"
                  if more and last is not None else "")
        self._last[kind] = now
        self.logger.warning("%s%s", message, suffix)
