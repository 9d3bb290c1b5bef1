"""Node logic for one cell with a recording test double in place of the kernel (the real
kernel runs in tests/service/test_daemon.py and the pack tests)."""

import dataclasses
from pathlib import Path

import can
import numpy as np
import pytest

from bms_node.calibration import CurrentSensor
from bms_node.can.codec import BmsCodec, Measurement, Status
from bms_node.estimation.kernel import PackEstimate, PackEstimator
from bms_node.model.cell import load_cell
from bms_node.service.config import load_config
from bms_node.service.node import SHED_SPAN_MAX_S, Node

NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"


def estimate(soc, std, innovation_v, mismatch_v=0.0):
    """The kernel's output for one cell."""
    one = np.ones(1)
    return PackEstimate(soc=soc * one, soc_std=std * one, up_v=0.001 * one,
                        innovation_v=innovation_v * one, model_mismatch_v=mismatch_v * one,
                        wp=0.2, rp_ohm=0.003 * one, voltage_pred_v=3.3 * one, rb_scale=one)


class RecordingEstimator:
    """Coulomb counter for one cell that records its calls (the kernel's interface);
    fails on demand."""

    cell = load_cell(load_config(NODE_YAML).cell)
    cells = 1
    capacity_ah = np.array([cell.capacity_ah])

    def __init__(self, soc=0.5):
        self.soc, self.calls, self.fail_next = soc, [], None
        self.mismatch_v = 0.0

    def init_from_voltage(self, voltages_v):
        self.calls.append(("init", float(voltages_v[0])))
        self.soc = float(voltages_v[0]) - 3.0

    def widen_soc(self, extra_std):
        self.calls.append(("widen", extra_std))

    def step(self, current_a, voltages_v, dt_s):
        self.calls.append(("step", current_a, float(voltages_v[0]), dt_s))
        if self.fail_next == "raise":
            self.fail_next = None
            raise ValueError("boom")
        self.soc += current_a * dt_s / 28800.0
        std = float("nan") if self.fail_next == "nan" else 0.01
        self.fail_next = None
        return estimate(self.soc, std, 0.0005, self.mismatch_v)

    def predict_only(self, current_a, dt_s):
        self.calls.append(("predict", current_a, dt_s))
        self.soc += current_a * dt_s / 28800.0
        return estimate(self.soc, 0.01, float("nan"))

    def snapshot(self):
        return {"soc": self.soc}

    def restore(self, snapshot):
        if not isinstance(snapshot.get("soc"), float):
            raise ValueError("estimator snapshot: malformed")
        self.soc = snapshot["soc"]


@pytest.fixture
def codec():
    return BmsCodec()


def make(codec, initial_soc=None):
    cfg = dataclasses.replace(load_config(NODE_YAML), initial_soc=initial_soc)
    est = RecordingEstimator()
    return Node(est, codec, cfg, start_s=0.0), est


def meas(codec, counter, current_a=8.0, voltage_v=3.3):
    return codec.encode_measurement(Measurement(counter, current_a, voltage_v))


def decoded(codec, frames):
    return {name: sig for name, sig in map(codec.decode, frames)}


def test_each_accepted_sample_steps_once_and_publishes_four_frames(codec):
    node, est = make(codec)
    out = node.on_frame(meas(codec, 0), 0.05)
    assert [f.arbitration_id for f in out] == [0x320, 0x321, 0x322, 0x323]
    out = node.on_frame(meas(codec, 1), 0.15)
    d = decoded(codec, out)
    assert est.calls[0] == ("init", pytest.approx(3.3))
    assert [c[0] for c in est.calls] == ["init", "step", "step"]
    assert d["BMS_SOC"]["SOC"] == pytest.approx(100 * est.soc, abs=0.006)
    assert d["BMS_SOC"]["Status"] == Status.TRACKING  # std 0.01 <= 0.02
    assert d["BMS_Diag"]["RxAccepted"] == 2 and d["BMS_SOC"]["SOC_Counter"] == 1


def test_dt_comes_from_the_counter_not_the_clock(codec):
    node, est = make(codec, initial_soc=0.5)
    for counter, now in ((0, 0.0), (1, 0.001), (3, 0.002), (4, 50.0)):
        node.on_frame(meas(codec, counter), now)
    assert [c[3] for c in est.calls] == pytest.approx([0.1, 0.1, 0.2, 0.1])
    t = np.arange(6) * 0.1  # a recording's time_s: Δt are exactly its differences
    assert [c[3] for c in est.calls] == [0.1, t[1] - t[0], t[3] - t[1], t[4] - t[3]]
    assert not any(c[0] == "init" for c in est.calls)
    assert node.diag.missed_cycles == 1


def test_rejected_frames_are_counted_and_publish_nothing(codec):
    node, est = make(codec)
    bad = meas(codec, 0)
    bad = can.Message(arbitration_id=0x120, is_extended_id=False,
                      data=bytes([bad.data[0] ^ 0xFF]) + bytes(bad.data[1:]))
    assert node.on_frame(bad, 0.0) == []
    assert node.on_frame(meas(codec, 0, voltage_v=9.0), 0.0) == []
    assert not est.calls
    node.on_frame(meas(codec, 1), 0.1)
    rx = decoded(codec, node.on_frame(meas(codec, 2), 0.2))["BMS_DiagRx"]
    assert (rx["RejCrc"], rx["RejRange"], rx["RejDlc"], rx["RejCounter"]) == (1, 1, 0, 0)


def test_error_frames_are_bus_errors_not_rejected_input(codec, caplog):
    node, est = make(codec)
    bus_off = can.Message(arbitration_id=0x040, is_error_frame=True, dlc=8, data=bytes(8))
    passive = can.Message(arbitration_id=0x004, is_error_frame=True, dlc=8,
                          data=bytes([0, 0x30, 0, 0, 0, 0, 0, 0]))
    with caplog.at_level("WARNING"):
        assert node.on_frame(bus_off, 0.0) == [] and node.on_frame(passive, 0.1) == []
    assert node.diag.bus_errors == 2 and not any(node.diag.rejected.values())
    assert not est.calls
    assert "CAN error frame: bus-off" in caplog.text  # the second is rate-limited
    assert "bus error frames 2" in node.summary()
    assert node.on_frame(meas(codec, 0), 0.2)  # input still accepted


def test_model_mismatch_is_the_status_and_logged_once(codec, caplog):
    node, est = make(codec, initial_soc=0.5)
    node.on_frame(meas(codec, 0), 0.0)
    est.mismatch_v = 0.08
    with caplog.at_level("WARNING"):
        statuses = [decoded(codec, node.on_frame(meas(codec, k), 0.1 * k))["BMS_SOC"]["Status"]
                    for k in (1, 2)]
    assert statuses == [Status.MODEL_MISMATCH] * 2
    assert caplog.text.count("model mismatch: the voltage is 80 mV") == 1
    est.mismatch_v = 0.0
    assert decoded(codec, node.on_frame(meas(codec, 3), 0.3))["BMS_SOC"]["Status"] \
        == Status.TRACKING


def test_error_frame_words():
    from bms_node.can.bus import describe_error_frame
    passive = can.Message(arbitration_id=0x004 | 0x200, is_error_frame=True, dlc=8,
                          data=bytes([0, 0x30, 0, 0, 0, 0, 0x80, 0x80]))
    assert describe_error_frame(passive) == (
        "controller problem (RX error passive, TX error passive), error counters")
    assert describe_error_frame(can.Message(arbitration_id=0x040, is_error_frame=True)) \
        == "bus-off"
    assert describe_error_frame(can.Message(arbitration_id=0x800, is_error_frame=True)) \
        == "error class 0x800"


def test_watchdog_initializing_then_stale_then_recovery(codec):
    node, _ = make(codec)
    # no samples yet: every tick publishes
    assert decoded(codec, node.on_tick(0.1))["BMS_SOC"]["Status"] == Status.INITIALIZING
    assert decoded(codec, node.on_tick(0.2))["BMS_SOC"]["Status"] == Status.INITIALIZING
    assert decoded(codec, node.on_tick(0.4))["BMS_SOC"]["Status"] == Status.INPUT_STALE
    node.on_frame(meas(codec, 0), 0.45)
    assert node.on_tick(0.5) == []  # samples are publishing
    assert decoded(codec, node.on_tick(0.65))["BMS_SOC"]["Status"] == Status.TRACKING
    assert node.on_tick(0.7) == []  # published at 0.65
    d = decoded(codec, node.on_tick(0.8))  # 0.35 s since the last sample
    assert d["BMS_SOC"]["Status"] == Status.INPUT_STALE
    assert d["BMS_Diag"]["MissedCycles"] == node.diag.missed_cycles == 1  # not before 1st sample
    assert decoded(codec, node.on_tick(0.9))["BMS_SOC"]["Status"] == Status.INPUT_STALE
    assert decoded(codec, node.on_frame(meas(codec, 9), 1.0))["BMS_SOC"]["Status"] == (
        Status.TRACKING)  # counter resynchronised after the stale period


def test_rejections_during_silence_mean_input_invalid(codec):
    node, _ = make(codec)
    node.on_frame(meas(codec, 0), 0.0)
    node.on_frame(meas(codec, 1, voltage_v=0.5), 0.2)
    assert decoded(codec, node.on_tick(0.4))["BMS_SOC"]["Status"] == Status.INPUT_INVALID


@pytest.mark.parametrize("failure", ["raise", "nan"])
def test_failed_step_is_fault_then_reinitialises(codec, failure):
    node, est = make(codec, initial_soc=0.5)
    node.on_frame(meas(codec, 0), 0.0)
    est.fail_next = failure
    out = decoded(codec, node.on_frame(meas(codec, 1), 0.1))
    assert out["BMS_SOC"]["Status"] == Status.FAULT
    out = decoded(codec, node.on_frame(meas(codec, 2, voltage_v=3.4), 0.2))
    assert out["BMS_SOC"]["Status"] == Status.TRACKING
    assert est.calls[-2] == ("init", pytest.approx(3.4))


def test_snapshot_restore_resumes_and_publishes_the_saved_estimate(codec):
    node, _ = make(codec)
    node.on_frame(meas(codec, 0, voltage_v=3.6), 0.0)
    saved = node.snapshot()
    fresh, est = make(codec)
    fresh.restore(saved, off_s=0.0)
    assert est.soc == node.estimator.soc
    out = decoded(codec, fresh.publish_now(0.0))["BMS_SOC"]
    assert out["SOC"] == pytest.approx(100 * node.estimate.soc, abs=0.01)
    assert out["Status"] == Status.TRACKING  # σ 0.01 ≤ 0.02
    fresh.on_frame(meas(codec, 5, voltage_v=3.6), 0.1)
    assert ("init", 3.6) not in est.calls  # resumed: no OCV initialisation


@pytest.mark.parametrize("payload", [
    {}, {"estimate": {"soc": 0.5}}, {"estimator": {"soc": 0.5},
                                     "estimate": dict(soc=1.5, soc_std=0.1, wp=0.0,
                                                      up_v=0.0, rp_ohm=0.0)},
    {"estimator": {"soc": "x"}, "estimate": dict(soc=0.5, soc_std=0.1, wp=0.0, up_v=0.0,
                                                 rp_ohm=0.0)},
])
def test_bad_snapshot_raises_and_leaves_the_node_fresh(codec, payload):
    node, est = make(codec)
    with pytest.raises(ValueError):
        node.restore(payload, off_s=0.0)
    assert not node.initialized and est.soc == 0.5


def test_stale_ticks_hold_the_estimate_and_publish_every_tick(codec):
    node, est = make(codec, initial_soc=0.5)
    node.on_frame(meas(codec, 0), 0.0)
    held = decoded(codec, node.on_tick(0.2))["BMS_SOC"]
    calls = len(est.calls)
    for k in range(4, 10):
        out = decoded(codec, node.on_tick(k / 10))["BMS_SOC"]
        assert out["Status"] == Status.INPUT_STALE
        assert (out["SOC"], out["SOC_Std"]) == (held["SOC"], held["SOC_Std"])
    assert len(est.calls) == calls  # no estimator call while stale: hold
    assert node.on_tick(1.0, publish=False) == []


def test_the_estimator_gets_the_calibrated_current(codec):
    """current_sensor: (reading − offset) / gain goes to the estimator; the range check and
    nothing else sees the raw reading."""
    cfg = load_config(NODE_YAML)
    cfg = dataclasses.replace(cfg, initial_soc=0.5,
                              current_sensor=CurrentSensor(offset_a=0.25, gain=1.02))
    est = RecordingEstimator()
    node = Node(est, codec, cfg, start_s=0.0)
    for k, reading in enumerate((10.25, -20.15, 0.25)):  # the voltage follows (10 mΩ)
        node.on_frame(meas(codec, k, current_a=reading, voltage_v=3.3 + 0.01 * reading),
                      0.05 + 0.1 * k)
    steps = [c[1] for c in est.calls if c[0] == "step"]
    assert steps == pytest.approx([10.0 / 1.02, -20.4 / 1.02, 0.0], abs=1e-9)


def model_time(est):
    return sum(c[3] for c in est.calls if c[0] == "step")


@pytest.mark.parametrize("offset", range(15))
def test_two_interleaved_senders_are_reported_and_keep_real_time(codec, caplog, offset):
    """Two pack nodes on 0x120, 10 Hz each, counters offset: reported (status and one log
    line) within 1 s, and the estimator's time stays within 5 % of wall time (it was 3x)."""
    node, est = make(codec, initial_soc=0.5)
    reported_at, statuses = None, []
    with caplog.at_level("WARNING"):
        for k in range(300):  # 30 s
            for c, t in ((k, 0.1 * k), (k + offset, 0.1 * k + 0.05)):
                out = node.on_frame(meas(codec, c % 15), 1.0 + t)
                if out:
                    statuses.append(decoded(codec, out)["BMS_SOC"]["Status"])
                    if statuses[-1] == Status.INPUT_CONFLICT and reported_at is None:
                        reported_at = t
    assert reported_at is not None and reported_at <= 1.0
    assert set(statuses[12:]) == {Status.INPUT_CONFLICT}
    assert abs(model_time(est) - 30.0) <= 0.05 * 30.0
    assert caplog.text.count("look like a second sender") == 1
    assert node.diag.second_sender_frames >= 290


@pytest.mark.parametrize("offset", [2, 3, 12, 13])
def test_two_senders_that_stall_and_catch_up_keep_the_model_clock_at_real_time(codec, offset):
    """Two senders, counters ``offset`` apart (inside or just outside the lost-sample window
    of 3), each descheduled now and then and sending its late frames at once (as in the
    sandbox on a loaded host, where measurement time ran 21.1 s over 19.9 s of samples):
    once they are reported the switches between their sequences count no offset as lost
    samples and measurement time runs at most at real time: never more than 0.5 s ahead of
    wall time (without: 4.9-8.4 s ahead by the end of the 30 s)."""
    node, est = make(codec, initial_soc=0.5)
    frames = []
    for k in range(300):  # 30 s; A stalls 0.4 s every 3 s, B 0.3 s every 2.2 s
        t_a, t_b = 0.1 * k, 0.1 * k + 0.05
        if k % 30 in range(10, 14):
            t_a = 0.1 * (k - k % 30 + 14)
        if k % 22 in range(5, 8):
            t_b = 0.1 * (k - k % 22 + 8) + 0.05
        frames += [(t_a, k), (t_b, k + offset)]
    ahead = []
    for t, c in sorted(frames, key=lambda f: f[0]):
        node.on_frame(meas(codec, c % 15), 1.0 + t)
        ahead.append((t, model_time(est) - t))
    assert node.status == Status.INPUT_CONFLICT
    # before the report (~0.2 s) an in-window offset counts as lost samples, up to twice;
    # after it measurement time runs no faster than wall time
    bound = 0.1 + 2 * 0.1 * (node.cfg.timing.max_counter_jump - 1)
    assert max(a for _, a in ahead) <= bound + 1e-9
    assert abs(model_time(est) - 30.0) <= bound + 1e-9


def test_one_sender_with_replays_and_jumps_now_and_then_is_no_conflict(codec):
    node, _ = make(codec, initial_soc=0.5)
    for k in range(100):
        node.on_frame(meas(codec, k % 15), 0.1 * k)
        if k % 20 == 5:  # a replayed frame every 2 s
            node.on_frame(meas(codec, k % 15), 0.1 * k + 0.01)
        if k % 20 == 10:  # a stray jumped counter
            node.on_frame(meas(codec, (k + 7) % 15), 0.1 * k + 0.01)
        assert node.status != Status.INPUT_CONFLICT


def predicted_time(est):
    return sum(c[2] for c in est.calls if c[0] == "predict")


@pytest.mark.parametrize("max_pace", [25.0, 1.0])
@pytest.mark.parametrize("batch", [1, 16])
def test_a_flood_is_shed_reported_and_keeps_its_charge(codec, caplog, batch, max_pace):
    """1000 valid frames/s for 5 s: the voltage corrects at most pace_burst_s (1 s) of
    measurement time beyond max_pace × wall time (shipped 25, for replays; 1: real time),
    the rest is shed, but every sample's time and charge count (issue 23: a shed sample
    advanced nothing, its charge was lost); the status says input conflict within 1 s;
    a backlog after the flood is not stepped sample by sample; once the flood ends, the
    node is back to one cycle per sample in real time at once."""
    node, est = make(codec, initial_soc=0.5)
    node.cfg = dataclasses.replace(node.cfg, timing=dataclasses.replace(node.cfg.timing,
                                                                        max_pace=max_pace))
    timing = node.cfg.timing
    ahead = []
    orig_step = est.step

    def step(current_a, voltage_v, dt_s):  # record how far ahead each corrected step is
        ahead.append(model_time(est) + dt_s - timing.max_pace * (now[0] - 1.0))
        return orig_step(current_a, voltage_v, dt_s)

    now = [1.0]
    est.step = step
    node.on_tick(1.0)
    with caplog.at_level("WARNING"):
        pub, n = [], 5000
        for start in range(0, n, batch):
            ks = range(start, min(n, start + batch))
            now[0] = 1.0 + (ks[-1] + 1) / 1000
            for k in ks:
                out = node.on_frame(meas(codec, k % 15, -5.0, 3.3), now[0],
                                    newest=k == ks[-1])
                if out:
                    pub.append((now[0], decoded(codec, out)["BMS_SOC"]["Status"]))
    assert max(ahead) <= timing.pace_burst_s + 1e-9
    assert model_time(est) <= timing.max_pace * 5.0 + timing.pace_burst_s + 1e-9
    assert node.diag.shed >= n - (timing.max_pace * 5.0 + timing.pace_burst_s) / 0.1
    node.on_tick(now[0])  # integrates what is still pending
    # every sample's time and charge: the counter's 500 s, -5 A throughout
    assert model_time(est) + predicted_time(est) == pytest.approx(n * 0.1, abs=1e-9)
    assert est.soc == pytest.approx(0.5 - 5.0 * n * 0.1 / 28800.0, abs=1e-12)
    assert max(c[2] for c in est.calls if c[0] == "predict") <= SHED_SPAN_MAX_S + 1e-9
    first_conflict = next(t for t, s in pub if s == Status.INPUT_CONFLICT)
    assert first_conflict - 1.0 <= 1.0
    assert f"faster than {max_pace:g} x real time" in caplog.text
    # the flood ends; a backlog of 300 frames is read in batches of 64 right after it
    steps = model_time(est)
    t_end = now[0]
    after = []
    for start in range(0, 300, 64):
        ks = range(n + start, n + min(300, start + 64))
        for k in ks:
            after += node.on_frame(meas(codec, k % 15, -5.0, 3.3), t_end + 0.001,
                                   newest=k == ks[-1])
    assert len(after) <= 4 * 5  # at most one cycle per batch, not 4 frames per frame
    assert model_time(est) - steps <= 5 * 0.1 + 1e-9
    # then the pack at 10 Hz: one cycle per sample, conflict over after CONFLICT_HOLD_S (at
    # pace 1 the credit refills only as fast as real time spends it: the first sample, 99 ms
    # after the backlog, is shed)
    statuses, shed = [], 0
    for j in range(40):
        out = node.on_frame(meas(codec, (n + 300 + j) % 15, -5.0, 3.3), t_end + 0.1 * (j + 1))
        if not out:
            shed += 1
            continue
        assert len(out) == 4
        statuses.append(decoded(codec, out)["BMS_SOC"]["Status"])
    assert shed <= (0 if max_pace > 1.0 else 1)
    assert statuses[-1] == Status.TRACKING and Status.INPUT_CONFLICT in statuses
    assert model_time(est) + predicted_time(est) == pytest.approx((n + 340) * 0.1, abs=1e-9)
    assert est.soc == pytest.approx(0.5 - 5.0 * (n + 340) * 0.1 / 28800.0, abs=1e-12)


@pytest.mark.parametrize(("period_s", "stall_every", "stall_s"),
                         [(0.005, 0, 0), (0.007, 50, 0.05), (0.01, 100, 0.08)])
def test_time_scaled_replays_are_not_shed(codec, period_s, stall_every, stall_s):
    """20x (bms-sim --time-scale 20), canplayer at 7 ms (~14x) with a 50 ms stall of the
    daemon every 50 frames (the backlog is handled at once), 10x with 80 ms stalls:
    every sample is stepped with its own Δt."""
    node, est = make(codec, initial_soc=0.5)
    late = 0.0
    for k in range(3000):
        arrival = 1.0 + k * period_s
        if stall_every and k % stall_every == 0:
            late = arrival + stall_s  # the daemon is busy until then
        node.on_frame(meas(codec, k % 15), max(arrival, late))
    assert node.diag.shed == 0 and node.status == Status.TRACKING
    assert [c[3] for c in est.calls] == pytest.approx([0.1] * 3000, abs=1e-12)


@pytest.fixture(scope="module")
def udds_glitch_runs():
    """ekf-dpr (the estimator with online ohmic tracking) through the node on a noisy
    simulated UDDS: final SOC of the clean run, and a function running it with one current
    sample (−11.8 A, about a minute in) replaced by ``factor`` × the reading."""
    from bms_node.estimation import load_config as load_estimator
    from bms_node.model.cell import load_cell
    from sim import scenario
    codec = BmsCodec()
    base = load_config(NODE_YAML)
    cell = load_cell(base.cell)
    rec = scenario.make_recording("udds", soc0=0.9, seed=1)
    k_glitch = int(np.flatnonzero(np.abs(rec.current_a) > 10)[200])

    def run(factor, check=True):
        limits = (base.input_limits if check else
                  dataclasses.replace(base.input_limits, current_step_min_ohm=0.0))
        cfg = dataclasses.replace(base, initial_soc=0.5, estimator="ekf-dpr",
                                  input_limits=limits)
        node = Node(PackEstimator(load_estimator("ekf-dpr"), cell, soc0=0.5, seed=1), codec,
                    cfg, 0.0)
        for k, (i, u) in enumerate(zip(rec.current_a, rec.voltage_v, strict=True)):
            reading = i * factor if k == k_glitch else i
            node.on_frame(codec.encode_measurement(Measurement(k % 15, float(reading),
                                                               float(u))), 0.1 * k)
        return float(node.estimate.soc[0])

    return run(1.0), run


@pytest.mark.parametrize("factor", [0.0, 2.0])
def test_one_current_glitch_mid_udds_moves_the_final_soc_by_at_most_a_point(
        udds_glitch_runs, factor):
    clean, run = udds_glitch_runs
    moved = abs(run(factor) - clean)
    print(f"x{factor:g} current sample: final SOC moved {100 * moved:.3f} points")
    assert moved <= 0.01
    if factor == 0.0:  # the scenario matters: unchecked, the same sample moves it far
        assert abs(run(factor, check=False) - clean) > 0.05


def resumed(codec, soc, off_s):
    """A node resumed from a state at ``soc`` (σ 1 %) saved ``off_s`` wall seconds ago."""
    node, est = make(codec)
    payload = {"estimator": {"soc": soc},
               "estimate": dict(soc=soc, soc_std=0.01, wp=0.0, up_v=0.0, rp_ohm=0.0)}
    return node, est, node.restore(payload, off_s=off_s)


def test_resume_widens_sigma_by_what_the_time_off_could_have_done(codec):
    """Off 60 s with a cell of up to 32 A on 8 Ah: the SOC may have moved by up to 6.7 %
    (uniform), σ 1 % -> 4.0 %; published so (not tracking). A state so old that σ would
    reach 1/√12 (knowing nothing), or saved "in the future" (the clock went back), is not
    resumed."""
    cell = RecordingEstimator.cell
    current_a = max(-cell.limits.current_min_a, cell.limits.current_max_a)
    node, est, extra = resumed(codec, 0.4, 60.0)
    moved = current_a * 60.0 / cell.capacity_c
    assert extra == pytest.approx(moved / np.sqrt(3.0)) and est.calls == [("widen", extra)]
    assert node.estimate.soc_std == pytest.approx(np.hypot(0.01, extra))
    out = decoded(codec, node.publish_now(0.0))["BMS_SOC"]
    assert out["SOC_Std"] == pytest.approx(100 * np.hypot(0.01, extra), abs=0.01)
    assert out["Status"] == Status.CONVERGING
    for off_s, words in ((1000.0, "saved 1000 s ago; at up to 32 A"),
                         (-10.0, "saved 10 s in the future"), (float("nan"), "nan s")):
        with pytest.raises(ValueError, match=words):
            resumed(codec, 0.4, off_s)
    node, est, extra = resumed(codec, 0.4, 0.0)
    assert extra == 0.0 and est.calls == [] and node.estimate.soc_std == 0.01


