"""Open a python-can bus that only lets the given input IDs through; send and receive on it.

On ``socketcan`` the filters are installed in the kernel (``CAN_RAW_FILTER``), so foreign
traffic never reaches Python; other interfaces (``virtual``, ``udp_multicast``) apply the
same filters in python-can.

:func:`send` and :func:`receive_nowait` take one system call per frame on socketcan, using
python-can's own frame packing (``build_can_frame``, ``dissect_can_frame``).
``SocketcanBus.send`` adds a ``time.time()`` and a ``select()`` to every frame and
``recv`` a ``select()`` before its ``recvmsg``; measured in the User-Mode Linux sandbox,
where each system call costs 60-80 µs: 348 → 90 µs per frame sent, 160 → 72 µs per frame
received. Natively the saving is small but real. Received frames keep the kernel's receive
timestamp (``SO_TIMESTAMPNS``, which python-can enables on the socket). Other interfaces go
through python-can's ``send``/``recv``.
"""

from __future__ import annotations

import errno
import logging
import socket
import struct
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can
from can.interfaces.socketcan import constants
from can.interfaces.socketcan.socketcan import (
    SocketcanBus,
    build_can_frame,
    dissect_can_frame,
)

STANDARD_ID_MASK = 0x7FF
_TIMESPEC = struct.Struct("@ll")  # struct timespec: seconds, nanoseconds
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)
IFF_UP = 0x1
#: errno values of opening a bus that a restart will not fix: no such interface, no CAN in
#: this kernel, an interface that is not CAN (a configuration problem, exit 78). Everything
#: else (ENETDOWN, ENOBUFS, a busy adapter, ...) may pass: exit 1 and let systemd restart.
CONFIG_ERRNOS = frozenset({errno.ENODEV, errno.ENXIO, errno.EAFNOSUPPORT,
                           errno.EPROTONOSUPPORT})


class BusConfigError(can.CanError):
    """The bus cannot be opened as configured and retrying will not help: an unknown or
    unavailable python-can interface (driver library missing), a channel it refuses, a
    SocketCAN interface that does not exist."""


def socketcan_problem(channel: str) -> str | None:
    """Why SocketCAN ``channel`` is unusable here, or None if a raw CAN socket binds to it
    and the interface is up."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except OSError as exc:
        return f"cannot bind an AF_CAN raw socket to {channel}: {exc}"
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
    except (OSError, ValueError) as exc:
        return f"cannot read {channel}'s interface flags: {exc}"
    if not flags & IFF_UP:
        return f"{channel} exists but is down"
    return None


def input_filters(frame_ids: Iterable[int]) -> list[can.typechecking.CanFilter]:
    """Exact-match filters for 11-bit ``frame_ids`` (extended frames excluded)."""
    return [{"can_id": i, "can_mask": STANDARD_ID_MASK, "extended": False}
            for i in sorted(set(frame_ids))]


def open_bus(interface: str, channel: str, receive_ids: Iterable[int] | None = None,
             **kwargs: Any) -> can.BusABC:
    """Open ``channel`` on python-can ``interface``.

    :param receive_ids: the only IDs to receive; ``None`` receives everything (monitors).
    :param kwargs: passed to :class:`can.Bus` (e.g. ``receive_own_messages``).
    :raises BusConfigError: the configuration cannot work (see :data:`CONFIG_ERRNOS`).
    :raises can.CanError, OSError: the interface or channel cannot be opened now.
    """
    filters = input_filters(receive_ids) if receive_ids is not None else None
    # python-can logs why a driver is unavailable ("Kvaser canlib is unavailable.") while it
    # imports it: keep those records, and put them into the one error line if it fails
    said = _Collect()
    can_log = logging.getLogger("can")
    can_log.addHandler(said)
    propagate, can_log.propagate = can_log.propagate, False
    try:
        bus = can.Bus(interface=interface, channel=channel, can_filters=filters, **kwargs)
    except can.CanInterfaceNotImplementedError as exc:
        raise BusConfigError(f"interface {interface!r} unavailable: "
                             f"{' '.join(str(exc).split())}{said.text()}") from None
    except can.CanError:
        raise
    except OSError as exc:
        if exc.errno in CONFIG_ERRNOS:
            raise BusConfigError(f"{interface} channel {channel!r}: "
                                 f"{exc.strerror or exc}") from None
        raise
    except Exception as exc:  # a driver refusing the channel, or crashing without its library
        what = "" if isinstance(exc, ValueError | TypeError) else f"{type(exc).__name__}: "
        raise BusConfigError(f"interface {interface!r} channel {channel!r}: {what}"
                             f"{' '.join(str(exc).split())}{said.text()}") from None
    finally:
        can_log.removeHandler(said)
        can_log.propagate = propagate
    for record in said.records:  # it opened: pass python-can's messages on as usual
        can_log.handle(record)
    return bus


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def text(self) -> str:
        said = "; ".join(" ".join(r.getMessage().split()) for r in self.records)
        return f" (python-can: {said})" if said else ""


def send(bus: can.BusABC, frame: can.Message, timeout_s: float = 0.0) -> None:
    """Send ``frame``; if the socket's send buffer is full, wait up to ``timeout_s``.

    :raises can.CanError: the frame could not be sent (link down, queue full, ...).
    """
    if isinstance(bus, SocketcanBus) and frame.channel is None:
        raw = build_can_frame(frame)
        try:
            if bus.socket.send(raw) == len(raw):
                return
        except BlockingIOError:
            pass  # send buffer full: python-can's send waits for it (select) below
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}",
                                        exc.errno) from exc
    bus.send(frame, timeout=timeout_s)


def receive_nowait(bus: can.BusABC) -> can.Message | None:
    """The next frame already received on ``bus``, or None; never blocks.

    On socketcan the socket must be non-blocking; the frame's ``timestamp`` is the kernel's
    receive time (s, the realtime clock), 0.0 if the socket does not report one.

    :raises can.CanError: a receive error (e.g. the interface went down).
    """
    if not isinstance(bus, SocketcanBus):
        return bus.recv(0)
    try:
        raw, ancillary, _, _ = bus.socket.recvmsg(constants.CANFD_MTU, _ANCILLARY_BYTES)
    except BlockingIOError:
        return None
    except OSError as exc:
        raise can.CanOperationError(f"Error receiving: {exc.strerror}", exc.errno) from exc
    timestamp = 0.0
    for level, kind, value in ancillary:
        if level == socket.SOL_SOCKET and kind == constants.SO_TIMESTAMPNS:
            seconds, nanoseconds = _TIMESPEC.unpack_from(value)
            timestamp = seconds + 1e-9 * nanoseconds
    can_id, dlc, flags, data = dissect_can_frame(raw)
    extended = bool(can_id & constants.CAN_EFF_FLAG)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id & (0x1FFFFFFF if extended else STANDARD_ID_MASK),
        is_extended_id=extended, is_remote_frame=bool(can_id & constants.CAN_RTR_FLAG),
        is_error_frame=bool(can_id & constants.CAN_ERR_FLAG),
        is_fd=len(raw) == constants.CANFD_MTU, bitrate_switch=bool(flags & constants.CANFD_BRS),
        error_state_indicator=bool(flags & constants.CANFD_ESI), dlc=dlc, data=data,
        check=False)


# error classes (can_id bits) and controller states (data[1]) of linux/can/error.h
CAN_ERR_CRTL = 0x004
_ERROR_CLASSES = ((0x001, "TX timeout"), (0x002, "lost arbitration"),
                  (CAN_ERR_CRTL, "controller problem"), (0x008, "protocol violation"),
                  (0x010, "transceiver status"), (0x020, "no ACK on transmission"),
                  (0x040, "bus-off"), (0x080, "bus error"), (0x100, "controller restarted"),
                  (0x200, "error counters"))
_CONTROLLER_STATES = ((0x01, "RX buffer overflow"), (0x02, "TX buffer overflow"),
                      (0x04, "RX error warning"), (0x08, "TX error warning"),
                      (0x10, "RX error passive"), (0x20, "TX error passive"),
                      (0x40, "back to error active"))


def describe_error_frame(frame: can.Message) -> str:
    """The error classes of a SocketCAN error frame in words (linux/can/error.h), e.g.
    ``"controller problem (RX error passive)"`` or ``"bus-off"``."""
    classes = frame.arbitration_id
    words = []
    for bit, text in _ERROR_CLASSES:
        if classes & bit:
            if bit == CAN_ERR_CRTL and len(frame.data) > 1:
                states = [s for b, s in _CONTROLLER_STATES if frame.data[1] & b]
                text += f" ({', '.join(states)})" if states else ""
            words.append(text)
    return ", ".join(words) or f"error class 0x{classes:X}"
