"""systemd service notifications (``sd_notify``) and watchdog timing, without libsystemd.

The protocol (``man sd_notify``): one datagram of newline-separated ``KEY=VALUE`` lines sent
over an ``AF_UNIX``/``SOCK_DGRAM`` socket to the address in ``$NOTIFY_SOCKET``; an address
starting with ``@`` is in the abstract namespace. When ``$NOTIFY_SOCKET`` is unset (not run
by systemd with ``Type=notify``) every call is a no-op returning ``False``.

Sending never raises into the caller: a failure (socket gone, receive queue full) is logged
once as a warning, later ones at debug level, and the call returns ``False``. Sends are
non-blocking, so a stuck service manager cannot stall the estimator loop.

Watchdog: with ``WatchdogSec=`` systemd sets ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``);
:func:`watchdog_interval_s` gives the recommended feeding interval (half the period).
Feed it from the loop it guards (:class:`WatchdogFeeder`), so a stalled loop stops feeding
and systemd restarts the service.
"""

from __future__ import annotations

import logging
import os
import re
import socket
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

_KEY = re.compile(r"[A-Z][A-Z0-9_]*\Z")
_warned = False


def notify(**fields: object) -> bool:
    """Send ``KEY=VALUE`` fields to systemd, e.g. ``notify(READY=1, STATUS="tracking")``.

    Keys must be upper-case protocol names (``READY``, ``STATUS``, ``WATCHDOG``,
    ``STOPPING``, ``ERRNO``, ...); a newline in a value is replaced by a space.

    :return: whether a datagram was sent (``False`` when not run by systemd or on failure).
    :raises ValueError: a key is not an upper-case protocol name, or no field is given
        (programming errors, not runtime conditions).
    """
    if not fields:
        raise ValueError("notify() needs at least one KEY=VALUE field")
    for key in fields:
        if not _KEY.match(key):
            raise ValueError(f"sd_notify field name {key!r} is not an upper-case protocol name")
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return False
    message = "\n".join(
        f"{key}={str(value).replace(chr(10), ' ')}" for key, value in fields.items()
    )
    return _send(address, message.encode("utf-8"))


def ready(status: str | None = None) -> bool:
    """Tell systemd start-up is complete (``READY=1``), optionally with a status line."""
    if status is None:
        return notify(READY=1)
    return notify(READY=1, STATUS=status)


def watchdog() -> bool:
    """Feed the watchdog (``WATCHDOG=1``)."""
    return notify(WATCHDOG=1)


def status(text: str) -> bool:
    """Set the one-line status ``systemctl status`` shows (``STATUS=...``)."""
    return notify(STATUS=text)


def stopping() -> bool:
    """Tell systemd the service is shutting down (``STOPPING=1``)."""
    return notify(STOPPING=1)


def _send(address: str, data: bytes) -> bool:
    if address.startswith("@"):
        target = "\0" + address[1:]
    elif address.startswith("/"):
        target = address
    else:
        _warn_once("NOTIFY_SOCKET=%r is neither an absolute path nor @abstract; not sent", address)
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.setblocking(False)
            sock.sendto(data, target)
    except OSError as exc:
        _warn_once("sd_notify to %s failed: %s", address, exc)
        return False
    return True


def _warn_once(message: str, *args: object) -> None:
    global _warned
    log.log(logging.DEBUG if _warned else logging.WARNING, message, *args)
    _warned = True


def watchdog_interval_s(
    environ: Mapping[str, str] | None = None, pid: int | None = None
) -> float | None:
    """Recommended watchdog feeding interval (s): half of ``$WATCHDOG_USEC``.

    :param environ: the environment to read (default ``os.environ``).
    :param pid: this process's id (default ``os.getpid()``); when ``$WATCHDOG_PID`` is set
        and names another process, the watchdog is not ours.
    :return: ``None`` when the watchdog is not enabled for this process (unset, not ours,
        or a malformed value, which is logged).
    """
    env = os.environ if environ is None else environ
    usec_text = env.get("WATCHDOG_USEC")
    if not usec_text:
        return None
    pid_text = env.get("WATCHDOG_PID")
    if pid_text:
        own = os.getpid() if pid is None else pid
        if not pid_text.isdigit() or int(pid_text) != own:
            return None
    if not usec_text.isdigit() or int(usec_text) == 0:
        log.warning("ignoring WATCHDOG_USEC=%r: not a positive integer (µs)", usec_text)
        return None
    return int(usec_text) / 2e6


class WatchdogFeeder:
    """Feeds the watchdog at most every ``interval_s``, from the loop that must stay alive.

    Call :meth:`tick` once per loop cycle with the loop's monotonic time; if the loop
    stalls, feeding stops and systemd's ``WatchdogSec=`` fires.

    :param interval_s: feeding interval (s), usually :func:`watchdog_interval_s`; ``None``
        disables feeding.
    :param send: the feeding call (default :func:`watchdog`).
    """

    def __init__(
        self, interval_s: float | None, send: Callable[[], bool] = watchdog
    ) -> None:
        if interval_s is not None and not interval_s > 0:
            raise ValueError(f"interval_s must be > 0 or None, got {interval_s!r}")
        self.interval_s = interval_s
        self._send = send
        self._last_s: float | None = None

    def tick(self, now_s: float) -> bool:
        """Feed if due at ``now_s`` (s, monotonic); return whether it fed."""
        if self.interval_s is None:
            return False
        last = self._last_s
        if last is not None and 0 <= now_s - last < self.interval_s:
            return False
        self._last_s = now_s
        self._send()
        return True
