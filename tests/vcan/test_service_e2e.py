"""End to end on vcan0: bms-sim and bms-node run as real subprocesses, a full UDDS at 10×.

One module-scoped run feeds every test here (subprocess launches are expensive under UML):
can-utils' ``candump -L`` logs the bus to a file (the frames the tests check are read back
from it with python-can's ``CanutilsLogReader``), and
``candump -L vcan0 | cantools decode dbc/bms.dbc`` runs alongside. The log is then replayed
with ``canplayer`` into a fresh daemon.
"""

from __future__ import annotations

import json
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
from bms_node.can import power as power_frames
from bms_node.can.codec import DIAG, MEASUREMENT, OUTPUTS, BmsCodec, DbcError, Status
from bms_node.can.cycles import Cycle, CycleAssembler
from bms_node.model import load_cell

from processes import ProcessGroup, wait_for

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
# bms-node evaluate uses one seed for the sensor noise and the particle filter: so do we
PROFILE, SEED, TRUE_SOC0, INITIAL_SOC, ESTIMATOR = "udds", 1, 0.9, 0.5, "ekpf-dpr"
TIME_SCALE = 10.0
REPLAY_PERIOD_S = 0.007
STALL_S = 1.2  # the replayed daemon is stopped this long mid-replay
DECODED_FRAMES = 1000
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


class Progress(can.Listener):
    """Follows the daemon's BMS_Diag frames only (a kernel filter keeps the rest of the
    traffic out of this process: the whole bus is recorded by ``candump``, in C, because a
    Python receiver of every frame took a share of the sandbox's one CPU from the daemon)."""

    def __init__(self, codec: BmsCodec) -> None:
        self.codec = codec
        self.last_diag: can.Message | None = None

    def on_message_received(self, msg: can.Message) -> None:
        self.last_diag = msg

    def rx_accepted(self) -> int | None:
        """RxAccepted of the latest BMS_Diag frame (None before the first one)."""
        if self.last_diag is None:
            return None
        return int(self.codec.decode(self.last_diag)[1]["RxAccepted"])


def cycles_of(frames: list[can.Message]) -> list[Cycle]:
    asm = CycleAssembler(BmsCodec())
    return [c for c in map(asm.add, frames) if c is not None]


def stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, err


def replay_config(folder: Path) -> Path:
    """node.yaml for a time-scaled feed: ``timing.pace_burst_s`` 5 s instead of 1 s. A pack
    node or canplayer descheduled for a moment sends the samples it is late with at once
    (at 10x, a 0.1 s stall is 10 samples: beyond the default burst they are shed, as CI
    saw with canplayer); the pace limit itself is tested in test_robust_service.py."""
    config = folder / "replay-node.yaml"
    config.write_text((ROOT / "config" / "node.yaml").read_text().replace(
        "pace_burst_s: 1.0 ", "pace_burst_s: 5.0 "))
    assert "pace_burst_s: 5.0" in config.read_text()
    return config


def serve(procs: ProcessGroup, feed, expected_samples: int, timeout_s: float,
          log: Path, daemon_args: list[str] = DAEMON_ARGS) -> tuple[list[can.Message], str]:
    """Record the bus with ``candump -L`` into ``log``, start a daemon on vcan0 (with
    ``daemon_args``; without a ``--config`` there, the shipped node.yaml with a 5 s pace
    burst, :func:`replay_config`), wait until it publishes, ``feed()`` it, wait until it
    has accepted ``expected_samples`` samples, stop it with SIGTERM.
    Returns (every frame of the log, the daemon's stderr)."""
    if "--config" not in daemon_args:
        daemon_args = [*daemon_args, "--config", str(replay_config(log.parent))]
    codec = BmsCodec()
    progress = Progress(codec)
    bus = can.Bus(interface="socketcan", channel="vcan0",
                  can_filters=[{"can_id": codec.frame_id(DIAG), "can_mask": 0x7FF}])
    notifier = can.Notifier(bus, [progress])
    try:
        with log.open("w") as fh:
            candump = procs.spawn(["candump", "-L", "-r", str(1 << 24), "vcan0"], stdout=fh,
                                  stderr=subprocess.PIPE)
        time.sleep(0.2)
        daemon = procs.spawn([str(BIN / "bms-node"), "run", *daemon_args],
                             stderr=subprocess.PIPE)
        wait_for(lambda: progress.rx_accepted() is not None, 60,
                 "the daemon's first BMS_Diag frame", [daemon])
        feed()
        deadline = time.monotonic() + timeout_s
        while progress.rx_accepted() != expected_samples and time.monotonic() < deadline:
            time.sleep(0.05)
        rc, err = stop(daemon)
        assert progress.rx_accepted() == expected_samples, (
            f"daemon accepted {progress.rx_accepted()} of {expected_samples} samples: {err}")
        time.sleep(0.2)
        stop(candump)
    finally:
        notifier.stop()
        bus.shutdown()
    assert rc == 0, err
    assert "stopped: accepted" in err, err
    frames = list(can.CanutilsLogReader(log))
    assert cycles_of(frames)[0].status is Status.INITIALIZING
    return frames, err


@pytest.fixture(scope="module")
def udds_run(tmp_path_factory) -> Run:
    """The full UDDS at 10x: daemon, pack node, candump -L to a file, the decode pipeline."""
    log = tmp_path_factory.mktemp("udds") / "run.log"
    procs = ProcessGroup()
    pipeline: list[subprocess.Popen] = []

    def feed() -> None:
        # the decode pipeline starts (and its Python loads) before the pack node does; it
        # takes the first DECODED_FRAMES of PACK_Measurement, BMS_SOC and SIM_Truth, so the
        # idle daemon's 10 BMS_SOC frames/s until the pack node is up leave room for a
        # slow start
        ids = "vcan0," + ",".join(f"{i:03X}:7FF" for i in (0x120, 0x320, 0x7A0))
        pipeline.append(procs.spawn(
            ["sh", "-c", f"candump -L -n {DECODED_FRAMES} {ids} | "
             f"{BIN}/cantools decode {ROOT}/dbc/bms.dbc"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        sim = procs.spawn([str(BIN / "bms-sim"), "--profile", PROFILE, "--seed", str(SEED),
                           "--soc0", str(TRUE_SOC0),
                           "--time-scale", str(TIME_SCALE), "--duration", str(SAMPLES / 10)],
                          stderr=subprocess.PIPE)
        _, err = sim.communicate(timeout=SAMPLES * 0.1 / TIME_SCALE + 120)
        assert sim.returncode == 0, err
        assert f"done after {SAMPLES} samples" in err, err

    try:
        frames, err = serve(procs, feed, SAMPLES, 30, log)
        decoded, _ = pipeline[0].communicate(timeout=60)
    finally:
        procs.close()
    return Run(frames, cycles_of(frames), log, err, decoded)


def published(dbc: Path | None = None) -> tuple[str, ...]:
    """The messages the daemon sends on ``dbc`` (default: the shipped one, the daemon's
    here): the estimate's, and the state of power's where the DBC has them."""
    try:
        BmsCodec(dbc, power_frames.MESSAGES)
    except DbcError:
        return OUTPUTS
    return (*OUTPUTS, *power_frames.MESSAGES)


def sample_cycles(cycles: list[Cycle]) -> list[Cycle]:
    """The first cycle published for each accepted sample (rx_accepted 1, 2, ...)."""
    seen: dict[int, Cycle] = {}
    for c in cycles:
        if c.rx_accepted > 0:
            seen.setdefault(c.rx_accepted, c)
    return [seen[k] for k in sorted(seen)]


def test_soc_period_is_the_measurement_period_in_bus_time(udds_run):
    meas = np.array([f.timestamp for f in udds_run.frames if f.arbitration_id == 0x120])
    cycles = sample_cycles(udds_run.cycles)  # the SOC frame published for each sample
    soc = np.array([c.timestamp for c in cycles])
    assert len(meas) == len(soc) == SAMPLES
    meas_period = (meas[-1] - meas[0]) / (len(meas) - 1)
    soc_period = (soc[-1] - soc[0]) / (len(soc) - 1)
    d_meas, d_soc = np.diff(meas), np.diff(soc)
    latency = soc - meas
    step = np.array([c.step_time_s for c in cycles])
    print(f"\nmeasurement period {1e3 * meas_period:.3f} ms (sd {1e3 * d_meas.std():.3f}); "
          f"SOC period {1e3 * soc_period:.3f} ms (sd {1e3 * d_soc.std():.3f}, median "
          f"{1e3 * np.median(d_soc):.3f}, p1/p99 {1e3 * np.percentile(d_soc, 1):.3f}/"
          f"{1e3 * np.percentile(d_soc, 99):.3f}); measurement->SOC latency median "
          f"{1e3 * np.median(latency):.2f} ms, p99 {1e3 * np.percentile(latency, 99):.2f}, "
          f"max {1e3 * latency.max():.2f}; step time median {1e3 * np.median(step):.2f} ms, "
          f"p99 {1e3 * np.percentile(step, 99):.2f}")
    assert meas_period == pytest.approx(0.1 / TIME_SCALE, rel=0.05)
    assert soc_period == pytest.approx(meas_period, rel=0.10)
    assert (latency > 0).all()  # each SOC frame follows its own measurement


def test_every_frame_decodes_counters_step_and_crcs_check(udds_run):
    outputs = published()
    codec = BmsCodec(messages=outputs[len(OUTPUTS):])
    by_id: dict[int, list[can.Message]] = {}
    for f in udds_run.frames:
        by_id.setdefault(f.arbitration_id, []).append(f)
    names = {codec.frame_id(n): n for n in (*outputs, MEASUREMENT, "SIM_Truth")}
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


def test_the_state_of_power_goes_out_with_the_cycles_where_the_dbc_has_it(udds_run):
    codec = BmsCodec(messages=published()[len(OUTPUTS):])
    if power_frames.POWER_LIMITS not in published():
        assert not [f for f in udds_run.frames if f.arbitration_id in (0x32C, 0x32D)]
        return
    limits_id = codec.frame_id(power_frames.POWER_LIMITS)
    soc_id = codec.frame_id(OUTPUTS[0])
    limits = [codec.decode(f)[1] for f in udds_run.frames if f.arbitration_id == limits_id]
    cycles = sum(f.arbitration_id == soc_id for f in udds_run.frames)
    horizons = {s["PowLim_Horizon"] for s in limits}
    print(f"{len(limits)} BMS_PowerLimits frames for {cycles} cycles, horizons {horizons}")
    # one per horizon with every cycle once the first computation is done (within a second
    # of wall time: 100 samples at 10x), none before the first sample
    assert SAMPLES - 100 <= len(limits) / len(horizons) <= cycles
    cell = load_cell(ROOT / "config" / "cells" / "lfp-8ah.yaml")
    assert all(0 < s["DischargeCurrentLimit"] <= -cell.limits.current_min_a
               and 0 <= s["ChargeCurrentLimit"] <= cell.limits.current_max_a for s in limits)


def test_every_sample_is_estimated_and_published(udds_run):
    cycles = sample_cycles(udds_run.cycles)
    assert [c.rx_accepted for c in cycles] == list(range(1, SAMPLES + 1))
    last = cycles[-1]  # after it the input is stale: the pack node has finished
    stale = [x for x in udds_run.daemon_stderr.splitlines() if "input" in x]
    assert last.missed_cycles == 0 and not any(last.rejected.values()), stale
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


def test_canplayer_replay_into_a_fresh_daemon_reproduces_the_soc_trace(udds_run, tmp_path):
    # The run's measurement frames only (its BMS frames would mix with the fresh daemon's),
    # re-timed to one per REPLAY_PERIOD_S: faster than recorded (10 ms), which changes nothing
    # because the daemon's time base is the alive counter, not the arrival time. Mid-replay
    # the daemon is stopped (SIGSTOP) for STALL_S: ~170 frames (17 s of measurement time)
    # wait in its socket; their receive timestamps say they came at ~14x, under the 25x
    # pace limit, so none is shed (timed from the wake-up they were: CI on 8dddbf9 lost 2
    # samples to a 0.12 s stall). A replay whose sender may itself stall sends a burst when
    # it catches up (canplayer sends late frames at once: 23 shed in a busy CI run), so
    # serve's daemon allows a 5 s burst (replay_config: timing.pace_burst_s, for replays).
    lines = [x for x in udds_run.log.read_text().splitlines() if " 120#" in x]
    assert len(lines) == SAMPLES
    replay = tmp_path / "measurements.log"
    replay.write_text("".join(f"({1e9 + k * REPLAY_PERIOD_S:.6f}) {x.split(') ', 1)[1]}\n"
                              for k, x in enumerate(lines)))
    procs = ProcessGroup()

    def feed() -> None:
        player = procs.spawn(["canplayer", "-I", str(replay)], stderr=subprocess.PIPE)
        time.sleep(5.0)
        daemon = next(p for p in procs.procs if p.args[1:2] == ["run"])
        daemon.send_signal(signal.SIGSTOP)
        time.sleep(STALL_S)
        daemon.send_signal(signal.SIGCONT)
        _, err = player.communicate(timeout=SAMPLES * REPLAY_PERIOD_S * 2 + 60)
        assert player.returncode == 0, err

    try:
        frames, err = serve(procs, feed, SAMPLES, 30, tmp_path / "replayed.log")
    finally:
        procs.close()
    original = sample_cycles(udds_run.cycles)
    replayed = sample_cycles(cycles_of(frames))
    assert "shed beyond the pace 0)" in err, err
    assert [c.rx_accepted for c in replayed] == list(range(1, SAMPLES + 1))
    assert [c.soc for c in replayed] == [c.soc for c in original]  # bit for bit
    assert [c.wp for c in replayed] == [c.wp for c in original]
    assert [c.up_v for c in replayed] == [c.up_v for c in original]


def evaluate_json(*source: str) -> dict:
    """``bms-node evaluate --json`` with this module's estimator, start SOC and seed."""
    proc = subprocess.run(
        [str(BIN / "bms-node"), "evaluate", *source, "--config", ESTIMATOR,
         "--soc0-est", str(INITIAL_SOC), "--soc0-true", str(TRUE_SOC0), "--seed", str(SEED),
         "--json"], capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    (result,) = json.loads(proc.stdout)["results"]
    return result


@pytest.fixture(scope="module")
def profile_evaluation() -> dict:
    """``bms-node evaluate --profile udds`` (the CLI, a subprocess)."""
    return evaluate_json("--profile", PROFILE)


def test_bus_soc_matches_evaluate_at_every_cycle(udds_run, profile_evaluation):
    from bms_node.evaluation import metrics
    from bms_node.evaluation.evaluate import evaluate
    from bms_node.evaluation.inputs import PROFILE_PREFIX, load_recording

    # the traces evaluate computes (the CLI prints only their summary) ...
    recording = load_recording(PROFILE_PREFIX + PROFILE, soc0_true=TRUE_SOC0, seed=SEED)
    recording = recording.slice(0, SAMPLES)
    cell = load_cell(ROOT / "config" / "cells" / "lfp-8ah.yaml")
    (result,) = evaluate([ESTIMATOR], cell, recording, INITIAL_SOC, seed=SEED)
    bus = np.array([c.soc for c in sample_cycles(udds_run.cycles)])
    error = np.abs(bus - result.trace.soc)
    print(f"\nmax |bus SOC - evaluate SOC| = {100 * error.max():.4f} % SOC over {len(bus)} "
          f"cycles (mean {100 * error.mean():.5f} %)")
    assert error.max() <= 0.002  # 0.2 % SOC at every cycle
    # ... and the figures the CLI prints, scored on the bus trace instead
    if SAMPLES == UDDS_SAMPLES:
        assert bus[-1] == pytest.approx(profile_evaluation["final_soc"], abs=0.002)
        std = np.array([c.soc_std for c in sample_cycles(udds_run.cycles)])
        scored = metrics.compute(recording.time_s, bus, recording.soc_true, std).to_dict()
        print(f"bus: {scored}\nevaluate: {profile_evaluation['metrics']}")
        for key, value in profile_evaluation["metrics"].items():
            assert scored[key] == (None if value is None else pytest.approx(value, abs=0.2)), key


def test_evaluate_on_the_candump_log_prints_the_same_numbers(udds_run, profile_evaluation):
    from_log = evaluate_json("--csv", str(udds_run.log))
    bus_final = sample_cycles(udds_run.cycles)[-1].soc
    assert from_log["final_soc"] == pytest.approx(bus_final, abs=0.5e-4 + 1e-9)
    if SAMPLES == UDDS_SAMPLES:
        for key in ("final_soc", "final_soc_std"):  # same samples, same time base
            assert from_log[key] == pytest.approx(profile_evaluation[key], abs=1e-9), key
        # soc_true from the truth frames is rounded to 0.001 %: metrics agree to that
        for key, value in profile_evaluation["metrics"].items():
            expected = None if value is None else pytest.approx(value, abs=2e-3)
            assert from_log["metrics"][key] == expected, key


def test_daemon_started_first_without_a_soc_is_honest_and_within_3_points_by_1800_s(
        tmp_path):
    """The design card's scenario (issue 10): ``bms-node run`` is up before the pack node, no
    initial SOC, no state file, so it starts from the first voltage, taken under load in a
    UDDS from 90 % (``bms-sim --profile udds --time-scale 20``, which parks the pack at 0 A
    for 600 s after the drive). On the sandbox's vcan0 the published SOC stays within 2σ of
    the simulator's SIM_Truth on every sample (it used to start at 39.5 % ± 6.6), and by
    1800 s of profile time (430 s into the park: the rest checks have the rested voltage)
    it is within 3 points (after the drive alone, 1369 s, it is about −15 ± 13 %: the
    plateau under load does not say more)."""
    samples, time_scale = 18000, 20.0  # 1800 s of profile time
    procs = ProcessGroup()

    def feed() -> None:
        sim = procs.spawn([str(BIN / "bms-sim"), "--profile", "udds", "--seed", str(SEED),
                           "--soc0", str(TRUE_SOC0), "--time-scale", str(time_scale),
                           "--duration", str(samples / 10)], stderr=subprocess.PIPE)
        _, err = sim.communicate(timeout=samples * 0.1 / time_scale + 120)
        assert sim.returncode == 0, err
        assert f"done after {samples} samples" in err, err

    try:
        frames, _ = serve(procs, feed, samples, 30, tmp_path / "first.log",
                            ["--seed", str(SEED), "--estimator", ESTIMATOR])
    finally:
        procs.close()
    asm = CycleAssembler(BmsCodec())
    soc, std, truth = [], [], []
    seen = set()
    for f in frames:
        cycle = asm.add(f)
        if cycle is None or cycle.rx_accepted == 0 or cycle.rx_accepted in seen:
            continue
        seen.add(cycle.rx_accepted)
        assert asm.truth is not None
        soc.append(cycle.soc)
        std.append(cycle.soc_std)
        truth.append(asm.truth[0])
    soc, std, truth = np.array(soc), np.array(std), np.array(truth)
    assert len(soc) == samples
    error = np.abs(soc - truth)
    drive_end = UDDS_SAMPLES - 1
    print(f"daemon first, UDDS from 90 % then parked: |e| first {100 * error[0]:.1f} ± "
          f"{100 * std[0]:.1f}, end of the drive {100 * error[drive_end]:.1f} ± "
          f"{100 * std[drive_end]:.1f}, at 1800 s {100 * error[-1]:.1f} ± {100 * std[-1]:.1f} "
          f"%, max |e|/σ {np.max(error / std):.2f}")
    assert np.all(error <= 2.0 * std)
    assert std[-1] < std[0]
    assert error[-1] <= 0.03
