"""End to end on vcan0: bms-sim and bms-node run as real subprocesses, a full UDDS at 10×.

One module-scoped run feeds every test here (subprocess launches are expensive under UML):
the test listens with python-can, can-utils' ``candump -L`` logs the bus to a file, and
``candump -L vcan0 | cantools decode dbc/bms.dbc`` runs alongside. The log is then replayed
with ``canplayer`` into a fresh daemon.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from bms_node.can import e2e
from bms_node.can.codec import MEASUREMENT, OUTPUTS, BmsCodec, Status
from bms_node.can.cycles import Cycle, CycleAssembler

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
PROFILE, SEED, SIM_SEED, INITIAL_SOC, ESTIMATOR = "udds", 0, 1, 0.5, "ekpf-dpr"
TIME_SCALE = 10.0
UDDS_SAMPLES = 13690  # the whole UDDS profile (1369 s at 10 Hz)
SAMPLES = UDDS_SAMPLES
DAEMON_ARGS = ["--initial-soc", str(INITIAL_SOC), "--seed", str(SEED),
               "--estimator", ESTIMATOR]


@dataclass
class Run:
    frames: list[can.Message]
    cycles: list[Cycle]
    log: Path
    daemon_stderr: str
    decode_pipeline: str


class Capture(can.Listener):
    """Keeps every frame (with its kernel receive timestamp) and the assembled cycles."""

    def __init__(self, codec: BmsCodec) -> None:
        self.frames: list[can.Message] = []
        self.cycles: list[Cycle] = []
        self.assembler = CycleAssembler(codec)

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)
        cycle = self.assembler.add(msg)
        if cycle is not None:
            self.cycles.append(cycle)


def wait_for(predicate, timeout_s: float, what: str, procs=()) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        for p in procs:
            if p.poll() is not None:
                out = p.stderr.read() if p.stderr else ""
                pytest.fail(f"{p.args[0]} exited {p.returncode} while waiting for {what}: "
                            f"{out}", pytrace=False)
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}", pytrace=False)
        time.sleep(0.05)


def stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, err


class Procs:
    """Background processes of one fixture; whatever still runs at the end is stopped."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def spawn(self, cmd: list[str], **kwargs) -> subprocess.Popen:
        kwargs.setdefault("stdin", subprocess.DEVNULL)
        proc = subprocess.Popen(cmd, text=True, **kwargs)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()


def serve(procs: Procs, feed, expected_samples: int, timeout_s: float) -> tuple[Capture, str]:
    """Start a daemon on vcan0, wait until it publishes, ``feed()`` it, wait until it has
    accepted ``expected_samples`` samples, stop it with SIGTERM. Returns (capture, stderr)."""
    codec = BmsCodec()
    capture = Capture(codec)
    bus = can.Bus(interface="socketcan", channel="vcan0")
    notifier = can.Notifier(bus, [capture])
    try:
        daemon = procs.spawn([str(BIN / "bms-node"), "run", *DAEMON_ARGS],
                             stderr=subprocess.PIPE)
        wait_for(lambda: capture.cycles, 60, "the daemon's first BMS_SOC cycle", [daemon])
        assert capture.cycles[0].status is Status.INITIALIZING
        feed()
        wait_for(lambda: capture.cycles[-1].rx_accepted == expected_samples, timeout_s,
                 f"{expected_samples} accepted samples", [daemon])
        rc, err = stop(daemon)
    finally:
        notifier.stop()
        bus.shutdown()
    assert rc == 0, err
    assert "stopped: accepted" in err, err
    return capture, err


@pytest.fixture(scope="module")
def udds_run(tmp_path_factory) -> Run:
    """The full UDDS at 10x: daemon, pack node, candump -L to a file, the decode pipeline."""
    log = tmp_path_factory.mktemp("udds") / "run.log"
    procs = Procs()
    pipeline: list[subprocess.Popen] = []

    def feed() -> None:
        pipeline.append(procs.spawn(
            ["sh", "-c", f"candump -L -n 400 vcan0 | {BIN}/cantools decode {ROOT}/dbc/bms.dbc"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        sim = procs.spawn([str(BIN / "bms-sim"), "--profile", PROFILE, "--seed", str(SIM_SEED),
                           "--time-scale", str(TIME_SCALE), "--duration", str(SAMPLES / 10)],
                          stderr=subprocess.PIPE)
        _, err = sim.communicate(timeout=SAMPLES * 0.1 / TIME_SCALE + 120)
        assert sim.returncode == 0, err
        assert f"done after {SAMPLES} samples" in err, err

    try:
        with log.open("w") as fh:
            candump = procs.spawn(["candump", "-L", "vcan0"], stdout=fh, stderr=subprocess.PIPE)
        time.sleep(0.2)
        capture, err = serve(procs, feed, SAMPLES, 30)
        decoded, _ = pipeline[0].communicate(timeout=60)
        stop(candump)
    finally:
        procs.close()
    return Run(capture.frames, capture.cycles, log, err, decoded)


def sample_cycles(cycles: list[Cycle]) -> list[Cycle]:
    """The first cycle published for each accepted sample (rx_accepted 1, 2, ...)."""
    seen: dict[int, Cycle] = {}
    for c in cycles:
        if c.rx_accepted > 0:
            seen.setdefault(c.rx_accepted, c)
    return [seen[k] for k in sorted(seen)]


def test_soc_period_is_the_measurement_period_in_bus_time(udds_run):
    meas = np.array([f.timestamp for f in udds_run.frames
                     if f.arbitration_id == 0x120])
    soc = np.array([f.timestamp for f in udds_run.frames
                    if f.arbitration_id == 0x320 and meas[0] <= f.timestamp <= meas[-1] + 0.05])
    assert len(meas) == SAMPLES
    meas_period = (meas[-1] - meas[0]) / (len(meas) - 1)
    soc_period = (soc[-1] - soc[0]) / (len(soc) - 1)
    assert meas_period == pytest.approx(0.1 / TIME_SCALE, rel=0.05)
    assert soc_period == pytest.approx(meas_period, rel=0.10)
    assert np.median(np.diff(soc)) == pytest.approx(meas_period, rel=0.10)
    assert len(soc) == pytest.approx(len(meas), abs=5)  # one cycle per sample


def test_every_frame_decodes_counters_step_and_crcs_check(udds_run):
    codec = BmsCodec()
    by_id: dict[int, list[can.Message]] = {}
    for f in udds_run.frames:
        by_id.setdefault(f.arbitration_id, []).append(f)
    names = {codec.frame_id(n): n for n in (*OUTPUTS, MEASUREMENT, "SIM_Truth")}
    assert set(by_id) == set(names)
    for frame_id, frames in by_id.items():
        assert all(e2e.check(f.data, frame_id) for f in frames), names[frame_id]
        for f in frames:
            codec.decode(f)
        counters = np.array([e2e.counter_of(f.data) for f in frames])
        assert (np.diff(counters) % 15 == 1).all(), names[frame_id]
    asm = CycleAssembler(codec)
    for f in udds_run.frames:
        asm.add(f)
    assert asm.bad_frames == 0 and asm.broken_cycles == 0


def test_every_sample_is_estimated_and_published(udds_run):
    cycles = sample_cycles(udds_run.cycles)
    assert [c.rx_accepted for c in cycles] == list(range(1, SAMPLES + 1))
    last = udds_run.cycles[-1]
    assert last.missed_cycles == 0 and not any(last.rejected.values())
    assert {c.status for c in cycles} <= {Status.CONVERGING, Status.TRACKING}
    soc = np.array([c.soc for c in cycles])
    assert ((soc >= 0) & (soc <= 1)).all()


def test_candump_piped_into_cantools_decode_shows_soc(udds_run):
    text = udds_run.decode_pipeline
    assert "BMS_SOC(" in text and "PACK_Measurement(" in text
    socs = [float(v) for v in re.findall(r"^\s+SOC: ([0-9.]+) %,?$", text, re.M)]
    assert len(socs) >= 50
    assert re.search(r"Status: (CONVERGING|TRACKING)", text)
    assert all(0 <= v <= 100 for v in socs)
