"""The node on a pack, with the real kernel, frames from the simulated pack node: samples
assembled per counter, a missing frame makes its cells missing (never mixed), the pack
input checks (bad, repeated, conflicting or undecodable groups, cell steps, a wrong pack
sum, a dead cell sensor) count and report, the outputs decode; state, second senders and
shedding as for one cell; the pack configuration."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bms_node.can import e2e
from bms_node.can.codec import Measurement, Status
from bms_node.can.pack_codec import CELL_SOC, CELL_VOLTAGE, PACK_LIMITS, PACK_SOC, PackCodec
from bms_node.estimation import load_config as load_estimator
from bms_node.estimation.kernel import PackEstimator
from bms_node.estimation.rest import NARROW, RESTART
from bms_node.model.cell import load_cell
from bms_node.service.config import ConfigError, from_dict, load_config
from bms_node.service.node import DEAD_CELL_S, Node
from sim import pack as sim_pack
from sim import profiles
from sim.cell import load_params
from sim.node import SeriesPackNode

ROOT = Path(__file__).resolve().parents[2]
NODE_YAML = ROOT / "config" / "node.yaml"
CELLS = 7  # three voltage frames, the last one partly used


class NoBus:
    def send(self, *_):
        raise AssertionError("no bus here")


@pytest.fixture(scope="module")
def pack():
    cells = sim_pack.draw_cells(CELLS, 0.6, seed=2, spread=sim_pack.PackSpread(weak_cell=3))
    return cells, sim_pack.simulate_pack("udds", cells, seed=2)


def make_node(cells: int = CELLS):
    cfg = dataclasses.replace(load_config(NODE_YAML), pack=None)
    codec = PackCodec(cells)
    est = PackEstimator(load_estimator("ekpf-dpr"), load_cell(cfg.cell), cells, seed=1)
    return Node(est, codec, cfg, 0.0), codec


def sender(pack, codec):
    """The frames of sample k the daemon receives (its kernel filter passes the inputs:
    PACK_Measurement and PACK_CellVoltage; the truth frames are for tests and the demo)."""
    cells, rec = pack
    node = SeriesPackNode(NoBus(), codec, rec, load_params().capacity_ah * cells.capacity_factor)
    inputs = {codec.input_frame_id, codec.frame_id(CELL_VOLTAGE)}
    return lambda k: [f for f in node.frames(k) if f.arbitration_id in inputs]


def test_every_sample_is_stepped_and_published_and_the_weak_cell_is_the_minimum(pack):
    node, codec = make_node()
    frames_of = sender(pack, codec)
    db = cantools.database.load_file(str(ROOT / "dbc" / "bms.dbc"))
    published = 0
    for k in range(3000):
        out = []
        for frame in frames_of(k):
            out += node.on_frame(frame, 0.1 * k)
        if out:
            published += 1
            names = [db.get_message_by_frame_id(f.arbitration_id).name for f in out]
            assert names == [PACK_SOC, PACK_LIMITS, CELL_SOC, CELL_SOC, CELL_SOC, CELL_SOC,
                             "BMS_Diag", "BMS_DiagRx"]
    assert published == 3000 and node.diag.rx_accepted == 3000
    assert node.diag.incomplete_samples == 0 and not any(node.diag.rejected.values())
    limits = db.decode_message(out[1].arbitration_id, out[1].data)
    assert limits["MinCell"] == 4  # 1-based: the weak cell
    truth = pack[1].soc_true[2999]
    est = node.estimate
    assert np.all(np.abs(est.soc - truth) <= 2.0 * est.soc_std)
    assert node.status in (Status.CONVERGING, Status.TRACKING)


def test_a_missing_cell_frame_leaves_its_cells_predicted_only(pack):
    node, codec = make_node()
    frames_of = sender(pack, codec)
    for k in range(200):
        frames = frames_of(k)
        if k == 150:
            del frames[2]  # the second PACK_CellVoltage frame: cells 4-6
        node.on_frame(frames[0], 0.1 * k)
        if k == 151:  # sample 151's measurement closed sample 150 without its cells 4-6
            est = node.estimate
            assert np.isnan(est.innovation_v[3:6]).all()
            assert not np.isnan(est.innovation_v[np.r_[0:3, 6]]).any()
        for frame in frames[1:]:
            node.on_frame(frame, 0.1 * k)
    assert node.diag.incomplete_samples == 1 and node.diag.rx_accepted == 200


def test_bad_cells_wrong_sums_and_orphans_are_counted(pack):
    node, codec = make_node()
    frames_of = sender(pack, codec)
    for k in range(20):
        node.on_frame(frames_of(k)[0], 0.1 * k)
        volts = pack[1].voltage_v[k].copy()
        if k == 5:
            volts[6] = 1.0  # below input_limits.voltage_min_v
        if k == 8:
            volts[0] += 0.3  # the pack voltage no longer sums up
        for frame in codec.encode_cell_voltages(k % 15, volts):
            node.on_frame(frame, 0.1 * k)
    assert node.diag.rejected["range"] == 2  # cell 7 in sample 5, the sum of sample 8
    assert node.diag.incomplete_samples == 2 and node.status == Status.INPUT_INVALID
    orphan = codec.encode_cell_voltages(3, pack[1].voltage_v[20])[0]  # no measurement of 3
    assert node.on_frame(orphan, 2.0) == []
    assert node.diag.rejected["counter"] == 1
    # a later sample's measurement closes a sample whose cells never all came
    node.on_frame(codec.encode_measurement(Measurement(5, -5.0, 23.0)), 2.1)
    node.on_frame(codec.encode_measurement(Measurement(6, -5.0, 23.0)), 2.2)
    assert node.diag.incomplete_samples == 3


def test_watchdog_publishes_stale_after_the_samples_stop(pack):
    node, codec = make_node()
    frames_of = sender(pack, codec)
    for k in range(10):
        for frame in frames_of(k):
            node.on_frame(frame, 0.1 * k)
    out = node.on_tick(2.0)
    db = cantools.database.load_file(str(ROOT / "dbc" / "bms.dbc"))
    assert db.decode_message(out[0].arbitration_id, out[0].data,
                             decode_choices=False)["PackStatus"] == Status.INPUT_STALE


def base():
    return {"cell": "lfp-8ah", "dbc": "bms", "estimator": "ekpf-dpr"}


@pytest.mark.parametrize(("pack_section", "message"), [
    ({"cells": 0}, r"'pack\.cells': must be in 1\.\.200, got 0"),
    ({}, r"'pack\.cells': missing"),
    ({"cells": 2, "capacity_factors": [1.0]}, r"'pack\.capacity_factors': expected a list of 2"),
    ({"cells": 2, "resistance_factors": [1.0, 9.0]},
     r"'pack\.resistance_factors\[1\]': must be in \[0\.2, 5\]"),
    ({"cells": 2, "weak": 1}, r"'pack\.weak': unknown key"),
])
def test_bad_pack_sections_name_the_key(pack_section, message):
    with pytest.raises(ConfigError, match=message):
        from_dict({**base(), "pack": pack_section}, "node.yaml")


def test_pack_section_and_what_it_does_not_support_yet(tmp_path):
    cfg = from_dict({**base(), "pack": {"cells": 3, "capacity_factors": [1.0, 0.9, 1.1]},
                     "state_file": str(tmp_path / "s.json")}, "node.yaml")
    assert cfg.pack is not None and cfg.pack.capacity_factors == (1.0, 0.9, 1.1)
    assert cfg.state_file == tmp_path / "s.json"
    with pytest.raises(ConfigError, match="'signal_map': not supported with a pack"):
        from_dict({**base(), "pack": {"cells": 3}, "signal_map": str(NODE_YAML)},
                  "node.yaml")


def test_a_parked_pack_is_rest_checked_cell_by_cell_and_logged(caplog):
    """7 cells from 60 % (weak cell 4), 60 s of 1C discharge, then 10 min parked: the rest
    checks act on the cells (logged naming them, 1-based) and leave every cell's estimate
    within 2σ of its truth."""
    cells = sim_pack.draw_cells(CELLS, 0.6, seed=2, spread=sim_pack.PackSpread(weak_cell=3))
    profile = profiles.concatenate([profiles.constant(-8.0, 60.0, "d8"),
                                    profiles.rest(600.0)])
    parked = (cells, sim_pack.simulate_pack(profile, cells, seed=2))
    node, codec = make_node()
    frames_of = sender(parked, codec)
    acted = 0
    with caplog.at_level("INFO"):
        for k in range(len(parked[1].soc_true)):
            for frame in frames_of(k):
                node.on_frame(frame, 0.1 * k)
            rest = node.estimate.rest
            if rest is not None:
                acted += int(np.count_nonzero(np.isin(rest.outcome, (RESTART, NARROW))))
    print(f"{acted} cell restarts/narrowings; end |e| "
          f"{np.round(100 * np.abs(node.estimate.soc - parked[1].soc_true[-1]), 1)} %, "
          f"σ {np.round(100 * node.estimate.soc_std, 1)} %")
    assert acted > 0
    assert "rest check after" in caplog.text or "rested voltage" in caplog.text
    assert " of cell " in caplog.text or "s at rest: cells " in caplog.text
    est, truth = node.estimate, parked[1].soc_true[-1]
    assert np.all(np.abs(est.soc - truth) <= 2.0 * est.soc_std)


def forged(codec: PackCodec, counter: int, group: int, volts=None) -> can.Message:
    """A CRC-valid PACK_CellVoltage frame of ``group`` (any multiplexer value 0..255) with
    ``volts`` (V, three cells; default 3.3 V each): what a faulty or hostile sender can put
    on the bus."""
    frame = codec.encode_cell_voltages(counter, [3.3] * codec.cells)[0]
    data = bytearray(frame.data)
    if volts is not None:
        data = bytearray(codec.encode_cell_voltages(
            counter, list(volts) + [3.3] * (codec.cells - 3))[0].data)
    data[1] = (data[1] & 0x0F) | ((group & 0x0F) << 4)
    data[2] = (data[2] & 0xF0) | (group >> 4)
    msg = cantools.database.load_file(str(codec.path)).get_message_by_name(CELL_VOLTAGE)
    e2e.protect(data, int(msg.dbc.attributes["E2EDataID"].value), counter)
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=False,
                       data=bytes(data))


def run(node, frames_of, ks, extra=None, now=lambda k: 0.1 * k):
    """Feed samples ``ks``; ``extra(k, frames)`` may change a sample's frames. Returns the
    pack SOC after each sample."""
    socs = []
    for k in ks:
        frames = frames_of(k)
        if extra is not None:
            frames = extra(k, frames)
        for frame in frames:
            node.on_frame(frame, now(k))
        socs.append(node.last_pack.soc)
    return np.array(socs)


@pytest.mark.parametrize("where", ["before", "after"])
def test_a_conflicting_group_in_a_sample_is_not_used_and_counted(pack, where):
    """A CRC-valid PACK_CellVoltage group 0 at 2.9 V with the sample's counter, before or
    after the real one (main bbd2446: pack SOC 54.9 -> 19.7 %): the group's cells are
    missing in that sample, counted in DiagRx (counter), status input invalid; an identical
    repeat is counted and harmless."""
    node, codec = make_node()
    frames_of = sender(pack, codec)
    clean, _ = make_node()
    base = run(clean, sender(pack, codec), range(300))

    def forge(k, frames):
        if k in (200, 250):
            fake = forged(codec, k % 15, 0, [2.9] * 3)
            return ([frames[0], fake, *frames[1:]] if where == "before"
                    else [*frames[:2], fake, *frames[2:]])
        if k == 220:
            return [*frames[:2], frames[1], *frames[2:]]  # the same group 0 frame again
        return frames

    socs = run(node, frames_of, range(251), forge)
    assert node.status == Status.INPUT_INVALID
    socs = np.r_[socs, run(node, frames_of, range(251, 300), forge)]
    assert np.max(np.abs(socs - base)) < 0.01
    assert node.diag.rejected["counter"] == 3 and node.diag.second_sender_frames == 3
    assert node.diag.incomplete_samples == 2


def test_a_cell_step_beyond_the_bound_rejects_that_cell(pack, caplog):
    """Cell 2 reads 0.4 V low for one sample, the pack voltage with it (within the range
    and the pack's step bound): that cell is not used in the sample (DiagRx range, its
    number logged), the others are."""
    node, codec = make_node()
    frames_of = sender(pack, codec)
    clean, _ = make_node()
    base = run(clean, sender(pack, codec), range(120))

    def step(k, frames):
        if k == 100:
            volts = pack[1].voltage_v[k].copy()
            volts[1] -= 0.4
            m = codec.decode_measurement(frames[0])
            return [codec.encode_measurement(Measurement(m.counter, m.current_a,
                                                         m.voltage_v - 0.4)),
                    *codec.encode_cell_voltages(k % 15, volts)]
        return frames

    with caplog.at_level("WARNING"):
        socs = run(node, frames_of, range(120), step)
    assert node.diag.rejected["range"] == 1 and node.diag.incomplete_samples == 1
    assert "implausible cell voltage step (cells 2:" in caplog.text
    assert np.max(np.abs(socs - base)) < 0.005


def test_a_pack_sum_mismatch_rejects_the_samples_voltages(pack, caplog):
    """From sample 100 the pack voltage reads 0.5 V high (within the pack's step bound,
    beyond the sum tolerance): no cell voltage of those samples is used (DiagRx range,
    status input invalid, logged), their charge still counts."""
    node, codec = make_node()
    frames_of = sender(pack, codec)

    def off(k, frames):
        if k >= 100:
            m = codec.decode_measurement(frames[0])
            frames[0] = codec.encode_measurement(Measurement(m.counter, m.current_a,
                                                             m.voltage_v + 0.5))
        return frames

    with caplog.at_level("WARNING"):
        run(node, frames_of, range(100), off)
        before = node.last_pack.soc
        run(node, frames_of, range(100, 130), off)
    assert node.diag.rejected["range"] >= 29 and node.status == Status.INPUT_INVALID
    assert not node.dead_cells  # their frames come
    assert "its cells sum to" in caplog.text
    assert np.isnan(node.estimate.innovation_v).all()
    assert abs(node.last_pack.soc - before) < 0.01


@pytest.mark.parametrize("group", [3, 67, 255])
def test_an_undecodable_or_foreign_group_is_counted_and_dropped(pack, group):
    node, codec = make_node()
    frames_of = sender(pack, codec)
    run(node, frames_of, range(50), lambda k, f: [*f[:2], forged(codec, k % 15, group),
                                                   *f[2:]] if k >= 20 else f)
    assert node.diag.rejected["range"] == 30 and node.diag.rx_accepted == 50
    assert node.diag.incomplete_samples == 0


def test_a_dead_cell_sensor_is_reported_cheap_and_the_others_go_on(pack, caplog):
    """From sample 100 the frame of cells 4-6 never comes: every sample is still stepped
    and published when its measurement and live groups are in (10 Hz), the missing cells
    are reported by number within DEAD_CELL_S + a period, status input invalid, and a step
    costs at most 2x a normal one (main bbd2446: 60-100x, the quadrature update)."""
    node, codec = make_node()
    frames_of = sender(pack, codec)
    times, published, reported = [], [], None
    with caplog.at_level("WARNING"):
        for k in range(300):
            frames = frames_of(k)
            if k >= 100:
                del frames[2]
            out = []
            for frame in frames:
                out += node.on_frame(frame, 0.1 * k)
            published.append(bool(out))
            times.append(node.diag.step_time_s)
            if reported is None and node.dead_cells:
                reported = 0.1 * (k - 100)
    assert all(published[102:])  # after two samples the dead group is not waited for
    assert reported is not None and reported <= DEAD_CELL_S + 0.1 + 1e-9
    assert node.dead_cells == [4, 5, 6] and node.status == Status.INPUT_INVALID
    assert "no voltage from cells 4, 5, 6" in caplog.text
    normal, dead = np.median(times[20:100]), np.median(times[120:300])
    print(f"step {1e3 * normal:.2f} ms with every cell, {1e3 * dead:.2f} ms with 3 dead")
    assert dead <= 2.0 * normal


def test_a_pack_state_resumes_every_cell_and_refuses_another_pack(pack):
    node, codec = make_node()
    run(node, sender(pack, codec), range(600))
    saved = node.snapshot()
    fresh, _ = make_node()
    fresh.restore(saved, off_s=0.0)
    np.testing.assert_array_equal(fresh.estimate.soc, node.estimate.soc)
    assert fresh.last_pack.soc == node.last_pack.soc and fresh.initialized
    other, _ = make_node(CELLS + 1)
    with pytest.raises(ValueError, match=f"made for {CELLS} cells, this node has {CELLS + 1}"):
        other.restore(saved, off_s=0.0)
    assert not other.initialized


def test_a_second_pack_sender_is_an_input_conflict(pack):
    """A second pack node on the same IDs, its counters offset by 5: input conflict
    within 1 s and measurement time held at real time."""
    node, codec = make_node()
    frames_of = sender(pack, codec)
    other = sender((pack[0], sim_pack.simulate_pack("udds", pack[0], seed=7)), PackCodec(CELLS))
    statuses = []
    for k in range(100):
        for frame in frames_of(k):
            node.on_frame(frame, 0.1 * k)
        for frame in other(k + 5):
            node.on_frame(frame, 0.1 * k + 0.05)
        statuses.append(node.status)
    assert Status.INPUT_CONFLICT in statuses[:10] and statuses[-1] == Status.INPUT_CONFLICT
    assert node.sample_time_s <= 0.1 * 100 + 0.3 + 1e-9


def test_a_cell_frame_flood_is_shed_and_measurement_time_stays_within_the_burst(pack):
    """1000 samples per wall second for 3 s (a replay far beyond max_pace): measurement
    time corrected with voltages stays within max_pace × wall time + pace_burst_s, the rest
    is shed with its charge kept."""
    node, codec = make_node()
    timing = node.cfg.timing
    frames_of = sender(pack, codec)
    ahead = []
    for k in range(3000):
        for frame in frames_of(k):
            node.on_frame(frame, 1.0 + k / 1000)
        stepped = (node.diag.rx_accepted - node.diag.shed) * timing.sample_period_s
        ahead.append(stepped - timing.max_pace * (k / 1000))
    assert max(ahead) <= timing.pace_burst_s + 1e-9
    assert node.diag.shed >= 3000 - (timing.max_pace * 3 + timing.pace_burst_s) / 0.1
    node.on_tick(4.0)
    assert node.sample_time_s == pytest.approx(2999 * 0.1)


def test_a_pack_state_of_another_cell_file_is_refused(pack):
    node, codec = make_node()
    run(node, sender(pack, codec), range(50))
    saved = node.snapshot()
    cfg = dataclasses.replace(load_config(NODE_YAML), pack=None)
    cell = load_cell(cfg.cell)
    other_cell = dataclasses.replace(cell, capacity_ah=cell.capacity_ah * 1.1)
    other = Node(PackEstimator(load_estimator("ekpf-dpr"), other_cell, CELLS, seed=1), codec,
                 cfg, 0.0)
    with pytest.raises(ValueError, match="made for another cell"):
        other.restore(saved, off_s=0.0)
    assert not other.initialized


def test_evaluate_cells_on_a_log_with_undecodable_groups(pack, tmp_path):
    """``bms-node evaluate --cells`` reads a log holding CRC-valid groups 67-255 (main
    bbd2446: a cantools DecodeError traceback): they are dropped, every sample scored."""
    cells, rec = pack
    codec = PackCodec(CELLS)
    node = SeriesPackNode(NoBus(), codec, rec, load_params().capacity_ah * cells.capacity_factor)
    path = tmp_path / "pack.log"
    with can.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for k in range(300):
            frames = node.frames(k)
            frames.insert(2, forged(codec, k % 15, 67 + k % 189))
            for j, frame in enumerate(frames):
                frame.timestamp = 1e9 + 0.1 * k + 1e-5 * j
                frame.channel = "vcan0"
                writer.on_message_received(frame)
    done = subprocess.run([str(Path(sys.executable).parent / "bms-node"), "evaluate",
                           "--cells", str(CELLS), str(path)], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    assert f"{CELLS} cells" in done.stdout and "300 samples" in done.stdout, done.stdout
