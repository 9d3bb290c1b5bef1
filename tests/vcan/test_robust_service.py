"""Robustness of the bms-node daemon on real vcan0: bad frames, stale input, the link going
down and up, kill -9 with a state file, foreign traffic. Real subprocesses (bms-node,
bms-sim, canplayer, tools/vcan_setup.py for the link; foreign traffic from the kernel's
broadcast manager); the test listens with python-can.

Each module-scoped scenario launches the daemon as few times as it can (a Python start
with numpy and cantools costs 2-3 s under UML); the tests assert on what it recorded.
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import pytest
import yaml

from bms_node import persistence, resources
from bms_node.can import e2e
from bms_node.can.codec import MEASUREMENT, OUTPUTS, SOC, BmsCodec, Measurement, Status
from bms_node.can.cycles import Cycle, CycleAssembler
from bms_node.estimation.gaussian import P00, P01, P02, P11, P12, P22
from bms_node.estimation.gaussian import SOC as SOC_ROW

from processes import ProcessGroup, stderr_of, wait_for

pytestmark = pytest.mark.vcan

BIN = Path(sys.executable).parent
NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"
# `ip link set dev vcan0 up|down` without iproute2 (the sandbox's own link tool)
LINK = [sys.executable, str(resources.sandbox_path().with_name("vcan_setup.py"))]
CODEC = BmsCodec()
MEAS_ID = CODEC.frame_id(MEASUREMENT)
SOC_ID = CODEC.frame_id(SOC)
FOREIGN_ID, FOREIGN_IDS = 0x7E0, 16
FOREIGN_S = 30.0  # ~290 SOC periods: enough for a 99th percentile that is not the maximum
STALE_TIMEOUT_S, CYCLE_S = 0.3, 0.1
ESTIMATING = (Status.CONVERGING, Status.TRACKING)
FUZZ_FRAMES = 100_000
SUMMARY = re.compile(r"stopped: accepted (\d+), rejected: dlc (\d+), crc (\d+), "
                     r"counter (\d+), range (\d+)")


class Capture(can.Listener):
    """The BMS output cycles (assembled as they arrive) and the measurement frames' kernel
    timestamps (kernel-filtered; foreign IDs never arrive); bus errors (link down) are
    recorded, not fatal."""

    def __init__(self) -> None:
        self.asm = CycleAssembler(CODEC)
        self.all_cycles: list[Cycle] = []
        self.soc_times: list[float] = []
        self.meas_times: list[float] = []
        self.errors: list[Exception] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            if msg.arbitration_id == MEAS_ID:
                self.meas_times.append(msg.timestamp)
                return
            if msg.arbitration_id == SOC_ID:
                self.soc_times.append(msg.timestamp)
            if (c := self.asm.add(msg)) is not None:
                self.all_cycles.append(c)

    def on_error(self, exc: Exception) -> None:
        self.errors.append(exc)

    def cycles(self, since: float = 0.0) -> list[Cycle]:
        with self.lock:
            return [c for c in self.all_cycles if c.timestamp >= since]

    def measurements(self) -> list[float]:
        with self.lock:
            return list(self.meas_times)


class Bench(ProcessGroup):
    """The listener and the background processes of one scenario."""

    def __init__(self, tmp: Path, measurements: bool = True) -> None:
        super().__init__()
        self.tmp = tmp
        self.capture = Capture()
        ids = [CODEC.frame_id(n) for n in OUTPUTS] + ([MEAS_ID] if measurements else [])
        self.bus = can.Bus(interface="socketcan", channel="vcan0",
                           can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in ids])
        self.notifier = can.Notifier(self.bus, [self.capture])

    def daemon(self, *args: str) -> subprocess.Popen:
        log = open(self.tmp / f"daemon{len(self.procs)}.log", "w+")  # noqa: SIM115
        proc = self.spawn([str(BIN / "bms-node"), "run", "--seed", "1", *args],
                          stderr=log)
        proc.log = log  # type: ignore[attr-defined]
        return proc

    def sim(self, *args: str) -> subprocess.Popen:
        return self.spawn([str(BIN / "bms-sim"), "--profile", "udds", "--seed", "1", *args],
                          stderr=subprocess.DEVNULL)

    def close(self) -> None:
        super().close()
        self.notifier.stop()
        self.bus.shutdown()


def terminate(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0, stderr_of(proc)
    return stderr_of(proc)


def cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` (s), from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def covariances_pd(payload: dict) -> tuple[bool, float, float]:
    """(every particle's 3x3 covariance is positive definite, min SOC, max SOC)."""
    state = np.array(payload["estimator"]["state"])
    p00, p01, p02, p11, p12, p22 = (state[i] for i in (P00, P01, P02, P11, P12, P22))
    cov = np.stack([np.stack([p00, p01, p02], -1), np.stack([p01, p11, p12], -1),
                    np.stack([p02, p12, p22], -1)], -2)
    try:
        np.linalg.cholesky(cov)
        pd = True
    except np.linalg.LinAlgError:
        pd = False
    return pd, float(state[SOC_ROW].min()), float(state[SOC_ROW].max())


# --- scenario 1: exact CRC/counter rejection, then 100 000 random frames -----------------
@dataclass
class FuzzRun:
    sent_phase1: dict[str, int]
    diag_phase1: Cycle
    expected: dict[str, int]
    totals: dict[str, int]
    last_cycle: Cycle
    cycles: list[Cycle]
    state_checks: list[tuple[bool, float, float]]
    stderr: str
    wall_s: float
    rc: int = 0
    extra: dict = field(default_factory=dict)


def valid(counter: int, k: int) -> can.Message:
    """A plausible measurement: small discharge, voltage near the LFP plateau, following the
    current through ~10 mΩ (a current step without one is rejected as a sensor glitch)."""
    current = -2.0 - (k % 7)
    return CODEC.encode_measurement(Measurement(counter % 15, current,
                                                3.33 + 0.01 * current - 1e-4 * (k % 5)))


def write_log(path: Path, frames: list[tuple[float, bytes]]) -> None:
    with path.open("w") as fh:
        for t, data in frames:
            fh.write(f"({t:.6f}) vcan0 {MEAS_ID:03X}#{data.hex().upper()}\n")


def phase1_frames(rng: random.Random) -> tuple[list[tuple[float, bytes]], dict[str, int]]:
    """300 valid samples, each followed at random by a CRC-corrupted copy (one bit flipped),
    a replay (counter repeated) or a counter jump of 4..12 with a valid CRC. A jump costs
    only itself: the next valid frame continues the sequence from before the jump."""
    out, t = [], 0.0
    sent = {"valid": 0, "crc": 0, "repeat": 0, "jump": 0}
    for counter in range(300):
        k = counter
        frame = bytes(valid(counter, k).data)
        out.append((t, frame))
        sent["valid"] += 1
        t += 0.01
        kind = rng.choice(["none", "crc", "repeat", "jump"])
        if kind == "crc":
            bad = bytearray(valid(counter + 1, k + 1).data)
            bit = rng.randrange(64)
            bad[bit // 8] ^= 1 << (bit % 8)
            out.append((t, bytes(bad)))
        elif kind == "repeat":
            out.append((t, frame))
        elif kind == "jump":
            out.append((t, bytes(valid(counter + rng.randint(4, 12), k + 1).data)))
        if kind != "none":
            sent[kind] += 1
            t += 0.01
    return out, sent


def fuzz_frames(rng: random.Random, start_t: float) -> tuple[list[tuple[float, bytes]],
                                                             dict[str, int]]:
    """FUZZ_FRAMES random frames at 1250/s in bursts of 250 (DLC 0..8, half of them 8;
    random payload, one in ten re-protected with a valid CRC), a valid sample every 0.2 s.
    (At 2500/s the one-CPU sandbox VM sometimes could not keep up and the kernel dropped
    frames: the counts then cannot add up.)
    Returns the frames and the exact dlc/crc rejects they must cause, and how many reach the
    counter check."""
    data_id = CODEC.data_id(CODEC.message(MEASUREMENT))
    out, expected = [], {"dlc": 0, "crc": 0, "checked": 0}
    counter, k, t = 0, 0, start_t
    for i in range(FUZZ_FRAMES):
        if i % 250 == 0:
            out.append((t, bytes(valid(counter, k).data)))
            counter, k = counter + 1, k + 1
            expected["checked"] += 1
        dlc = 8 if rng.random() < 0.5 else rng.randint(0, 8)
        data = bytearray(rng.randbytes(dlc))
        if dlc == 8 and rng.random() < 0.1:
            e2e.protect(data, data_id, data[1] & 0x0F if (data[1] & 0x0F) < 15 else 0)
        if dlc != 8:
            expected["dlc"] += 1
        elif not e2e.check(data, data_id) and not (
                e2e.counter_of(data) == 15 and e2e.crc_valid(data, data_id)):
            expected["crc"] += 1  # (a valid CRC over the invalid counter 15 is "counter")
        else:
            expected["checked"] += 1
        out.append((t, bytes(data)))
        if i % 250 == 249:  # bursts: one VM context switch per burst, not per frame
            t += 0.2
    return out, expected


@pytest.fixture(scope="module")
def fuzz_run(tmp_path_factory) -> FuzzRun:
    tmp = tmp_path_factory.mktemp("fuzz")
    bench = Bench(tmp, measurements=False)  # 100 000 frames: not into this process
    rng = random.Random(6)
    state = tmp / "state.json"
    try:
        daemon = bench.daemon("--state-file", str(state))
        wait_for(lambda: bench.capture.cycles(), 60, "the daemon's first cycle", [daemon])
        frames1, sent1 = phase1_frames(rng)
        write_log(tmp / "phase1.log", frames1)
        subprocess.run(["canplayer", "-I", str(tmp / "phase1.log")], check=True, timeout=60)
        n1 = len(frames1)
        diag1 = wait_for(lambda: next((c for c in reversed(bench.capture.cycles())
                                       if c.rx_accepted + sum(c.rejected.values()) == n1),
                                      None), 20, "phase 1 frames counted", [daemon])
        frames2, expected = fuzz_frames(rng, 1000.0)
        write_log(tmp / "fuzz.log", frames2)
        checks = []
        start = time.monotonic()
        player = subprocess.Popen(["canplayer", "-I", str(tmp / "fuzz.log")])
        while player.poll() is None:
            time.sleep(1.0)
            if state.exists():  # the daemon's state, as saved (at least twice a second)
                checks.append(covariances_pd(persistence.StateStore(state).load()))
        assert player.wait() == 0
        total = n1 + len(frames2)
        last = wait_for(lambda: next((c for c in reversed(bench.capture.cycles())
                                      if (c.rx_accepted + sum(c.rejected.values())) % 4096
                                      == total % 4096), None),
                        60, "all fuzz frames counted on the bus", [daemon])
        wall = time.monotonic() - start
        checks.append(covariances_pd(persistence.StateStore(state).load()))
        err = terminate(daemon)
        m = SUMMARY.search(err)
        assert m, err
        totals = dict(zip(("accepted", "dlc", "crc", "counter", "range"),
                          map(int, m.groups()), strict=True))
        return FuzzRun(sent1, diag1, expected, totals, last, bench.capture.cycles(), checks,
                       err, wall, extra={"phase1_frames": n1, "fuzz_frames": len(frames2)})
    finally:
        bench.close()


def test_every_crc_and_counter_corrupted_frame_is_rejected(fuzz_run):
    s, d = fuzz_run.sent_phase1, fuzz_run.diag_phase1
    print(f"phase 1 sent {s}; daemon: accepted {d.rx_accepted}, rejected {d.rejected}")
    assert d.rejected["crc"] == s["crc"]
    assert d.rejected["counter"] == s["repeat"] + s["jump"]
    assert d.rx_accepted == s["valid"]
    assert d.rejected["dlc"] == d.rejected["range"] == 0


def test_fuzz_rejects_add_up_and_the_daemon_stays_up(fuzz_run):
    f, e, t = fuzz_run, fuzz_run.expected, fuzz_run.totals
    n1 = f.extra["phase1_frames"]
    print(f"fuzz: {f.extra['fuzz_frames']} frames in {f.wall_s:.1f} s, expected {e}, "
          f"daemon totals {t} (incl. phase 1: {n1} frames)")
    p1 = f.diag_phase1
    assert t["dlc"] == e["dlc"]
    assert t["crc"] - p1.rejected["crc"] == e["crc"]
    checked = (t["accepted"] - p1.rx_accepted + t["counter"] - p1.rejected["counter"]
               + t["range"])
    assert checked == e["checked"]
    assert sum(t.values()) == n1 + f.extra["fuzz_frames"]
    bus = f.last_cycle  # the 12-bit bus counters agree with the totals mod 4096
    assert {r: v % 4096 for r, v in t.items() if r != "accepted"} == bus.rejected
    assert t["accepted"] % 65536 == bus.rx_accepted
    assert "Traceback" not in f.stderr and "unexpected error" not in f.stderr


def test_fuzz_soc_in_range_and_covariance_positive_definite(fuzz_run):
    cycles = fuzz_run.cycles
    assert len(cycles) > 100
    assert all(0.0 <= c.soc <= 1.0 for c in cycles)
    assert not [c for c in cycles if c.status is Status.FAULT]
    checks = fuzz_run.state_checks
    print(f"{len(checks)} state-file checks during the fuzz; SOC range of particles "
          f"{min(c[1] for c in checks):.4f}..{max(c[2] for c in checks):.4f}")
    assert len(checks) >= 5 and all(c[0] and 0.0 <= c[1] <= c[2] <= 1.0 for c in checks)


# --- scenario 2: pack node stopped and restarted, kill -9, a corrupted state file --------
@dataclass
class RestartRun:
    stale_latency_s: float
    held: tuple[float, float]
    recovery_s: float
    back: Cycle
    before_kill: Cycle
    after_restart: Cycle
    restart_stderr: str
    corrupt_stderr: str
    corrupt_cycles: list[Cycle]


def first(cycles: list[Cycle], pred) -> Cycle | None:
    return next((c for c in cycles if pred(c)), None)


@pytest.fixture(scope="module")
def restart_run(tmp_path_factory) -> RestartRun:
    tmp = tmp_path_factory.mktemp("restart")
    bench = Bench(tmp)
    cap = bench.capture
    state = tmp / "state.json"
    args = ("--state-file", str(state), "--initial-soc", "0.9")
    try:
        daemon = bench.daemon(*args)
        wait_for(cap.cycles, 60, "the daemon's first cycle", [daemon])
        sim = bench.sim()
        # estimating: converging or tracking (σ starts at 30 % and needs minutes of UDDS on
        # LFP's flat OCV to reach the 2 % tracking threshold)
        wait_for(lambda: first(cap.cycles(), lambda c: c.status in ESTIMATING
                               and c.rx_accepted >= 20), 60, "estimating", [daemon, sim])
        # 1. pack node stopped: input stale within the timeout + one cycle
        sim.send_signal(signal.SIGTERM)
        sim.wait(10)
        last_meas = cap.measurements()[-1]
        stale = wait_for(lambda: first(cap.cycles(last_meas),
                                       lambda c: c.status is Status.INPUT_STALE),
                         5, "input stale", [daemon])
        held_from = [c for c in cap.cycles() if c.timestamp < last_meas + 0.05][-1]
        assert held_from.status in ESTIMATING
        time.sleep(0.5)
        stale_cycles = cap.cycles(stale.timestamp)
        assert all(c.status is Status.INPUT_STALE for c in stale_cycles)
        held = (max(abs(c.soc - held_from.soc) for c in stale_cycles),
                max(abs(c.soc_std - held_from.soc_std) for c in stale_cycles))
        # 2. restarted: tracking again
        restart_s = time.time()
        sim = bench.sim()
        first_new = wait_for(lambda: next((m for m in cap.measurements() if m > restart_s),
                                          None), 30,
                             "the restarted pack node's first frame", [daemon, sim])
        back = wait_for(lambda: first(cap.cycles(first_new),
                                      lambda c: c.status is held_from.status),
                        10, "estimating again", [daemon, sim])
        # 3. kill -9 mid-run (pack node still sending), restart on the same state file
        time.sleep(2.0)
        daemon.kill()
        daemon.wait(10)
        killed_at = time.time()
        before_kill = [c for c in cap.cycles() if c.timestamp < killed_at][-1]
        daemon = bench.daemon(*args)
        after = wait_for(lambda: first(cap.cycles(killed_at), lambda c: True), 60,
                         "the restarted daemon's first cycle", [daemon])
        time.sleep(1.0)
        restart_err = terminate(daemon)
        # 4. corrupt the state file (one payload digit changed: checksum mismatch)
        text = state.read_text()
        i = text.index('"payload"') + 200
        j = next(k for k in range(i, len(text)) if text[k] in "123456789")
        state.write_text(text[:j] + ("1" if text[j] != "1" else "2") + text[j + 1:])
        corrupt_from = time.time()
        daemon = bench.daemon("--state-file", str(state))  # no initial SOC: OCV start
        wait_for(lambda: first(cap.cycles(corrupt_from), lambda c: c.rx_accepted >= 5), 60,
                 "estimating after a corrupted state file", [daemon])
        corrupt_err = terminate(daemon)
        return RestartRun(stale.timestamp - last_meas, held, back.timestamp - first_new, back,
                          before_kill, after, restart_err, corrupt_err,
                          cap.cycles(corrupt_from))
    finally:
        bench.close()


def test_pack_node_stopped_gives_input_stale_and_holds_the_estimate(restart_run):
    r = restart_run
    print(f"stale status {1000 * r.stale_latency_s:.0f} ms after the last measurement frame "
          f"(timeout {1000 * STALE_TIMEOUT_S:.0f} ms + one {1000 * CYCLE_S:.0f} ms cycle); "
          f"held SOC/σ moved by {r.held}")
    assert STALE_TIMEOUT_S <= r.stale_latency_s <= STALE_TIMEOUT_S + CYCLE_S + 0.03
    assert r.held == (0.0, 0.0)


def test_pack_node_restarted_estimates_again(restart_run):
    print(f"status back to {restart_run.back.status.name} "
          f"{1000 * restart_run.recovery_s:.0f} ms after the first new frame")
    assert restart_run.recovery_s <= 2 * CYCLE_S


def test_kill_9_restart_resumes_the_soc(restart_run):
    r = restart_run
    jump = abs(r.after_restart.soc - r.before_kill.soc)
    print(f"kill -9: last SOC {100 * r.before_kill.soc:.3f} %, first after restart "
          f"{100 * r.after_restart.soc:.3f} % (jump {100 * jump:.3f} % SOC)")
    assert "resumed from state file" in r.restart_stderr, r.restart_stderr
    assert r.after_restart.status is not Status.INITIALIZING
    assert jump <= 0.001


def test_corrupted_state_file_is_reported_and_start_is_from_ocv(restart_run):
    r = restart_run
    line = next((ln for ln in r.corrupt_stderr.splitlines() if "cannot resume" in ln), "")
    print(line)
    assert "state file" in line and "checksum" in line and "first voltage sample (OCV)" in line
    assert r.corrupt_cycles[0].status is Status.INITIALIZING
    estimating = [c for c in r.corrupt_cycles if c.rx_accepted >= 1]
    assert estimating and all(c.status in ESTIMATING for c in estimating)


# --- scenario 3: controller error frames; the interface goes down for 3 s and comes back --
# Under UML, CPU time is charged in whole 10 ms scheduler ticks to whichever task runs when a
# tick comes (its sched_clock counts jiffies), and a daemon waking every 100 ms = 10 ticks
# keeps one phase against them: a probe doing 2 ms of work per wake was charged 0 % or 10 %
# of the wall time, run by run. A cycle of 103.7 ms walks the phase across the tick (the same
# probe: 1.7-2.3 %), so the measured CPU time is the real one; natively it changes nothing.
PHASE_WALKING_PERIOD_S = 0.1037


def node_config(tmp: Path, **timing: float) -> Path:
    """config/node.yaml with ``timing`` keys overridden, written to ``tmp`` (its ``dbc`` and
    ``cell`` name shipped files, so the copy finds them from anywhere)."""
    cfg = yaml.safe_load(NODE_YAML.read_text())
    cfg["timing"].update(timing)
    path = tmp / "node.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_link_down_and_up(tmp_path, run_process):
    bench = Bench(tmp_path)
    cap = bench.capture
    try:
        config = node_config(tmp_path, watchdog_period_s=PHASE_WALKING_PERIOD_S)
        daemon = bench.daemon("--config", str(config))
        wait_for(lambda: len(cap.cycles()) >= 5, 60, "five cycles", [daemon])
        # what a CAN controller reports (linux/can/error.h): bus-off, then error passive
        for classes, state in ((0x040, 0), (0x004, 0x30)):
            bench.bus.send(can.Message(arbitration_id=classes, is_error_frame=True, dlc=8,
                                       data=bytes([0, state, 0, 0, 0, 0, 0, 0])))
        run_process([*LINK, "down", "vcan0"])
        cpu0, wall0 = cpu_s(daemon.pid), time.monotonic()
        time.sleep(3.0)
        cpu_pct = 100 * (cpu_s(daemon.pid) - cpu0) / (time.monotonic() - wall0)
        run_process([*LINK, "up", "vcan0"])
        up_at = time.time()
        back = wait_for(lambda: first(cap.cycles(up_at), lambda c: True), 5,
                        "a cycle after link up", [daemon])
        time.sleep(1.0)
        after = cap.cycles(up_at)
        err = terminate(daemon)
    finally:
        bench.close()
    periods = np.diff([c.timestamp for c in after])
    print(f"link down 3 s: daemon CPU {cpu_pct:.1f} % of wall; first cycle "
          f"{1000 * (back.timestamp - up_at):.0f} ms after link up; then {len(after)} cycles "
          f"in 1 s, max period {1000 * periods.max():.0f} ms")
    assert cpu_pct < 5.0
    assert back.timestamp - up_at <= 1.0
    assert len(after) >= 8 and periods.max() < 2 * CYCLE_S
    assert "Traceback" not in err
    # the socket stays bound while the interface is down: no reopening, back on the first send
    assert "link down" in err and "reopening" not in err and "back after" in err, err
    # error frames pass the kernel filter (python-can asks for them): logged as bus errors,
    # never counted as rejected input
    assert "CAN error frame: bus-off" in err, err
    assert "bus error frames 2;" in err, err
    m = SUMMARY.search(err)
    assert m and all(int(v) == 0 for v in m.groups()[1:]), err


# --- scenario 4: 10 000 foreign frames/s on the same bus --------------------------------
def test_soc_period_under_foreign_traffic(tmp_path, run_process):
    bench = Bench(tmp_path)
    cap = bench.capture
    try:
        daemon = bench.daemon()
        wait_for(cap.cycles, 60, "the daemon's first cycle", [daemon])
        sim = bench.sim()
        wait_for(lambda: first(cap.cycles(), lambda c: c.rx_accepted >= 10), 60,
                 "samples accepted", [daemon, sim])
        rx0 = int(Path("/sys/class/net/vcan0/statistics/rx_packets").read_text())
        # 16 foreign IDs, each every 1 ms, sent by the kernel's broadcast manager (python-can
        # send_periodic = CAN_BCM TX_SETUP): as on a gateway, the frames come from elsewhere,
        # not from a process on the daemon's CPU. (cangen, one system call per frame, tops
        # out near 8 000 frames/s in the one-CPU VM, where a system call costs 60-80 us.)
        tasks = [bench.bus.send_periodic(
            can.Message(arbitration_id=FOREIGN_ID + i, is_extended_id=False,
                        data=bytes(range(i, i + 8))), 0.001) for i in range(FOREIGN_IDS)]
        t0, since = time.monotonic(), time.time()
        time.sleep(FOREIGN_S)
        for task in tasks:
            task.stop()
        wall_s = time.monotonic() - t0
        bus_frames = int(Path("/sys/class/net/vcan0/statistics/rx_packets").read_text()) - rx0
        terminate(daemon)
    finally:
        bench.close()
    soc = [t for t in cap.soc_times if since + 0.5 < t < since + FOREIGN_S]
    meas = [t for t in cap.measurements() if since + 0.5 < t < since + FOREIGN_S]
    # the daemon's own share: each SOC frame's delay after the measurement that caused it
    delay = np.array([s - max(m for m in meas if m <= s) for s in soc if s > meas[0]])
    dev = np.abs(np.diff(soc) - CYCLE_S)
    mdev = np.abs(np.diff(meas) - CYCLE_S)
    own = 6 * len([t for t in cap.measurements() if since <= t <= since + wall_s])
    foreign_rate = (bus_frames - own) / wall_s  # the pack node and daemon send 6 per sample
    print(f"foreign traffic {foreign_rate:.0f} frames/s; SOC period |deviation| p99 "
          f"{1000 * np.percentile(dev, 99):.1f} ms, max {1000 * dev.max():.1f} ms over "
          f"{len(dev)} periods; the pack node's own measurement period p99 "
          f"{1000 * np.percentile(mdev, 99):.1f} ms; SOC frame after its sample: median "
          f"{1000 * np.median(delay):.1f} ms, p99 {1000 * np.percentile(delay, 99):.1f} ms")
    assert foreign_rate >= 10_000
    # the daemon's own share: it publishes within 10 ms of each sample and adds at most
    # 5 ms to the period jitter the pack node's own sending already has (CI: the pack node's
    # period p99 was 11.2 ms on a loaded machine, the SOC's 11.0 ms, the delay p99 3.9 ms)
    assert np.percentile(delay, 99) <= 0.010
    assert np.percentile(dev, 99) <= max(0.010, np.percentile(mdev, 99) + 0.005)


# --- scenario 5: a second pack node on the measurement ID ---------------------------------
MEASUREMENT_TIME = re.compile(r"measurement time ([0-9.]+) s")


class CounterCapture(Capture):
    """Also keeps each measurement frame's (kernel timestamp, alive counter)."""

    def __init__(self) -> None:
        super().__init__()
        self.meas: list[tuple[float, int]] = []

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == MEAS_ID:
            with self.lock:
                self.meas.append((msg.timestamp, e2e.counter_of(msg.data)))
        super().on_message_received(msg)


def test_second_sender_is_reported_and_the_model_clock_keeps_real_time(tmp_path):
    """Two bms-sim at real time on vcan0 (their counters at whatever offset their start
    times give): the status says input conflict within 1 s of the first interleaved frame,
    and the daemon's measurement time stays within 5 % of the wall time the samples took
    (it ran up to 3x: every sample of the other sender counted as 3 periods)."""
    bench = Bench(tmp_path)
    bench.capture = cap = CounterCapture()
    bench.notifier.stop()
    bench.notifier = can.Notifier(bench.bus, [cap])
    try:
        daemon = bench.daemon("--initial-soc", "0.9")
        wait_for(cap.cycles, 60, "the daemon's first cycle", [daemon])
        first_sim = bench.sim("--soc0", "0.9", "--duration", "20")
        wait_for(lambda: first(cap.cycles(), lambda c: c.status in ESTIMATING), 60,
                 "estimating from the first pack node", [daemon, first_sim])
        time.sleep(1.0)
        second = bench.sim("--soc0", "0.5", "--duration", "8")
        assert second.wait(timeout=60) == 0
        assert first_sim.wait(timeout=60) == 0
        time.sleep(0.5)
        err = terminate(daemon)
    finally:
        bench.close()
    meas = cap.meas
    # the first frame that does not continue the first sender's sequence
    k0 = next(i for i in range(20, len(meas))
              if meas[i][1] != (meas[i - 1][1] + 1) % 15)
    t_second = meas[k0][0]
    conflict = first(cap.cycles(t_second - 0.5), lambda c: c.status is Status.INPUT_CONFLICT)
    assert conflict is not None, err
    wall = meas[-1][0] - meas[0][0]
    model = float(MEASUREMENT_TIME.search(err).group(1))
    counters = sorted({(meas[i][1] - meas[i - 1][1]) % 15 for i in range(k0, k0 + 20)})
    print(f"second sender from {t_second - meas[0][0]:.1f} s (counter steps {counters}); "
          f"input conflict {1000 * (conflict.timestamp - t_second):.0f} ms after its first "
          f"frame; measurement time {model:.1f} s over {wall:.1f} s of samples")
    assert conflict.timestamp - t_second <= 1.0
    assert "look like a second sender" in err, err
    assert abs(model - wall) <= 0.05 * wall
    assert "Traceback" not in err
