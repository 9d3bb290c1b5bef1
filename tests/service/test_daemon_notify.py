"""The daemon's sd_notify traffic over a real Unix datagram socket: READY once serving,
WATCHDOG from its cycle only, none while the loop is stalled, STOPPING at exit."""

import contextlib
import dataclasses
import itertools
import socket
import threading
import time
import uuid
from pathlib import Path

import can
from kernels import kernel

from bms_node import systemd
from bms_node.can.codec import BmsCodec, Measurement
from bms_node.model.cell import load_cell
from bms_node.service.config import load_config, with_overrides
from bms_node.service.daemon import Daemon

NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"


class SlowOnce:
    """The real estimator, whose step at ``stall_at`` blocks the loop for ``stall_s``."""

    def __init__(self, est, stall_at: int, stall_s: float) -> None:
        self.est, self.stall_at, self.stall_s, self.steps = est, stall_at, stall_s, 0

    def __getattr__(self, name):
        return getattr(self.est, name)

    def step(self, *args):
        self.steps += 1
        if self.steps == self.stall_at:
            time.sleep(self.stall_s)
        return self.est.step(*args)


def test_ready_watchdog_from_the_cycle_and_silence_while_stalled(monkeypatch, tmp_path):
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(tmp_path / "notify"))
    listener.settimeout(0.05)
    monkeypatch.setattr(systemd, "_warned", False)
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify"))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # feed every 0.1 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    channel = f"bms-notify-{uuid.uuid4().hex[:8]}"
    cfg = dataclasses.replace(with_overrides(load_config(NODE_YAML), interface="virtual",
                                             channel=channel, estimator="ekf-dpr",
                                             initial_soc=0.5), log_level="warning")
    cell = load_cell(cfg.cell)
    slow = SlowOnce(kernel("ekf-dpr", cell, soc0=0.5), stall_at=3, stall_s=1.0)
    daemon = Daemon(cfg, lambda: slow)
    pack = can.Bus(interface="virtual", channel=channel)
    thread = threading.Thread(target=daemon.run)
    received: list[tuple[float, bytes]] = []

    def read_for(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                received.append((time.monotonic(), listener.recv(4096)))

    thread.start()
    try:
        read_for(1.0)
        codec = BmsCodec()
        for k in range(3):  # the third sample's step stalls the loop for 1 s
            pack.send(codec.encode_measurement(Measurement(k, -1.0, 3.3)))
            time.sleep(0.1)
        stall_from = time.monotonic()
        read_for(2.0)
    finally:
        daemon.stop()
        thread.join(10)
        pack.shutdown()
    read_for(0.2)
    listener.close()
    assert not thread.is_alive()
    messages = [m for _, m in received]
    assert messages[0].startswith(b"READY=1\nSTATUS=")
    assert messages[-1] == b"STOPPING=1"
    feeds = [t for t, m in received if m == b"WATCHDOG=1"]
    assert len([t for t in feeds if t < stall_from - 0.3]) >= 5
    gaps = [b - a for a, b in itertools.pairwise(feeds) if a > stall_from - 0.3]
    assert max(gaps) >= 0.8, "the watchdog was fed while the loop was stalled"  # 1 s stall
    assert len([t for t in feeds if t > stall_from + 1.2]) >= 3  # fed again after the stall
    assert any(m.startswith(b"STATUS=") for m in messages[1:])
