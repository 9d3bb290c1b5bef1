"""Real SocketCAN on vcan0: python-can's socketcan bus, kernel filters, can-utils, and the
project's one-system-call frame path next to python-can's own."""

from __future__ import annotations

import contextlib
import re
import shutil
import socket
import struct
import subprocess
import time
from pathlib import Path

import can
import pytest

from bms_node.can.bus import receive_nowait, send

pytestmark = pytest.mark.vcan

RECV_TIMEOUT_S = 10.0  # generous: the UML sandbox runs on one slow CPU
CAN_EFF_FLAG = 0x80000000
CAN_EFF_MASK = 0x1FFFFFFF


def can_utils(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found: install can-utils (apt-get install can-utils)",
                    pytrace=False)
    return path


def socketcan_bus(channel: str, **kwargs) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=channel, **kwargs)


def kernel_filters(bus: can.BusABC) -> list[tuple[int, int]]:
    """(can_id, can_mask) pairs installed on the bus's raw socket (CAN_RAW_FILTER)."""
    raw = bus.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 64 * 8)
    return list(struct.iter_unpack("=II", raw))


def test_kernel_filter_drops_non_matching_id(vcan_channel: str) -> None:
    wanted = {"can_id": 0x123, "can_mask": 0x7FF, "extended": False}
    with socketcan_bus(vcan_channel, can_filters=[wanted]) as filtered, \
            socketcan_bus(vcan_channel) as unfiltered, socketcan_bus(vcan_channel) as tx:
        (can_id, can_mask), = kernel_filters(filtered)
        assert can_id & CAN_EFF_MASK == 0x123
        assert can_mask & 0x7FF == 0x7FF

        tx.send(can.Message(arbitration_id=0x124, data=b"\x01", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x123, data=b"\x02", is_extended_id=False))

        seen_all = [unfiltered.recv(RECV_TIMEOUT_S) for _ in range(2)]
        assert [m.arbitration_id for m in seen_all if m is not None] == [0x124, 0x123]

        first = filtered.recv(RECV_TIMEOUT_S)
        assert first is not None, "the matching frame 0x123 never arrived"
        assert (first.arbitration_id, bytes(first.data)) == (0x123, b"\x02")
        assert filtered.recv(0.5) is None, "a frame passed the kernel filter that should not"


def test_python_can_frame_seen_by_candump(vcan_channel: str, spawn_process,
                                          tmp_path: Path) -> None:
    candump = spawn_process(
        [can_utils("candump"), "-L", "-n", "1", f"{vcan_channel},321:7FF"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    frame = can.Message(arbitration_id=0x321, data=bytes.fromhex("0102030405060708"),
                        is_extended_id=False)
    deadline = time.monotonic() + 3 * RECV_TIMEOUT_S
    with socketcan_bus(vcan_channel) as tx:
        # candump may still be opening its socket: repeat the frame until it has seen one.
        while candump.poll() is None:
            assert time.monotonic() < deadline, "candump saw no frame"
            tx.send(frame)
            with contextlib.suppress(subprocess.TimeoutExpired):
                candump.wait(timeout=0.2)
    out, err = candump.communicate()
    assert candump.returncode == 0, err

    line = out.strip()
    assert re.fullmatch(rf"\(\d+\.\d{{6}}\) {vcan_channel} 321#0102030405060708", line), line

    log = tmp_path / "candump.log"
    log.write_text(line + "\n")
    (logged,) = list(can.CanutilsLogReader(log))
    assert logged.channel == vcan_channel
    assert logged.equals(frame, timestamp_delta=None, check_channel=False)


def test_cansend_frame_received_by_python_can(vcan_channel: str, run_process) -> None:
    wanted = {"can_id": 0x1ABCDE, "can_mask": CAN_EFF_MASK, "extended": True}
    with socketcan_bus(vcan_channel, can_filters=[wanted]) as rx:
        run_process([can_utils("cansend"), vcan_channel, "001ABCDE#CAFE"], timeout_s=30.0)
        msg = rx.recv(RECV_TIMEOUT_S)
    assert msg is not None, "the frame from cansend never arrived"
    assert msg.arbitration_id == 0x1ABCDE
    assert msg.is_extended_id
    assert not msg.is_remote_frame and not msg.is_error_frame
    assert bytes(msg.data) == b"\xca\xfe"
    assert msg.dlc == 2
    assert msg.channel == vcan_channel


def test_one_syscall_send_and_receive_match_python_can(vcan_channel: str, run_process) -> None:
    """bms_node.can.bus.send/receive_nowait (the daemon's and pack node's frame path) see
    the same frames as python-can's own recv, for frames from cansend and from send()."""
    cansend_frames = ["123#DEADBEEF", "123#", "123#R", "123#R3", "12345678#0102030405060708"]
    ours = [can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDEF, data=bytes(8), is_extended_id=True),
            can.Message(arbitration_id=0x120, is_remote_frame=True, dlc=8,
                        is_extended_id=False)]
    with socketcan_bus(vcan_channel) as reference, socketcan_bus(vcan_channel) as fast, \
            socketcan_bus(vcan_channel) as tx:
        fast.socket.setblocking(False)
        assert receive_nowait(fast) is None  # nothing queued: None, no blocking
        for spec in cansend_frames:
            run_process([can_utils("cansend"), vcan_channel, spec], timeout_s=30.0)
        for msg in ours:
            send(tx, msg)
        expected = [reference.recv(RECV_TIMEOUT_S) for _ in range(len(cansend_frames)
                                                                   + len(ours))]
        got = [receive_nowait(fast) for _ in expected]
        assert receive_nowait(fast) is None
    assert None not in expected
    for want, have in zip(expected, got, strict=True):
        assert have is not None
        assert have.equals(want, timestamp_delta=None, check_channel=False,
                           check_direction=False), (want, have)
    assert [bytes(m.data) for m in got[len(cansend_frames):]] == [b"\x01\x02", bytes(8), b""]
