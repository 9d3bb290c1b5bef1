"""The daemon in-process on python-can's ``virtual`` bus with the real estimator: bus SOC
is what ``bms-node evaluate``'s runner computes on the same samples, to the last bit that
the frame carries."""

import contextlib
import dataclasses
import gc
import threading
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import can
import cantools
import numpy as np
import pytest
from kernels import kernel

from bms_node.can.codec import BmsCodec, Status
from bms_node.can.cycles import CycleAssembler
from bms_node.estimation import make_estimator
from bms_node.evaluation.run import run as run_offline
from bms_node.model.cell import load_cell
from bms_node.service.collector import IdleCollector
from bms_node.service.config import load_config, with_overrides
from bms_node.service.daemon import Daemon
from sim.node import PackNode
from sim.scenario import make_recording

NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"
SAMPLES = 150


@pytest.fixture
def channel():
    return f"bms-test-{uuid.uuid4().hex[:8]}"


def collect(bus, cycles, asm, until, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until():
        frame = bus.recv(0.05)
        if frame is not None and (c := asm.add(frame)) is not None:
            cycles.append(c)


@contextlib.contextmanager
def virtual_daemon(channel: str, estimator: str = "ekf-dpr", **overrides):
    """The daemon on python-can's virtual bus in a thread (the estimator from 50 %, seed 3),
    with a monitor bus and a pack bus on the channel; stopped and joined on exit."""
    cfg = with_overrides(load_config(NODE_YAML), interface="virtual", channel=channel,
                         estimator=estimator, initial_soc=0.5, seed=3, **overrides)
    cfg = dataclasses.replace(cfg, log_level="warning")
    cell = load_cell(cfg.cell)
    daemon = Daemon(cfg, lambda: kernel(estimator, cell, soc0=0.5, seed=3))
    monitor = can.Bus(interface="virtual", channel=channel)
    pack = can.Bus(interface="virtual", channel=channel)
    thread = threading.Thread(target=daemon.run)
    thread.start()
    try:
        yield SimpleNamespace(daemon=daemon, monitor=monitor, pack=pack, cell=cell,
                              thread=thread)
    finally:
        daemon.stop()
        thread.join(10.0)
        monitor.shutdown()
        pack.shutdown()


@pytest.mark.parametrize("estimator", ["ekf-dpr", "ekpf-dpr"])
def test_bus_soc_equals_offline_run(channel, estimator):
    codec, cycles = BmsCodec(), []
    asm = CycleAssembler(codec)
    with virtual_daemon(channel, estimator) as v:
        collect(v.monitor, cycles, asm, lambda: cycles, 5.0)
        assert cycles and cycles[0].status is Status.INITIALIZING
        rec = make_recording("udds", seed=1).slice(0, SAMPLES)
        PackNode(v.pack, codec, rec, time_scale=20).play()
        collect(v.monitor, cycles, asm, lambda: cycles[-1].rx_accepted == SAMPLES, 10.0)
    assert not v.thread.is_alive()
    cell = v.cell
    fresh = [c for c in cycles if c.rx_accepted > 0]
    assert [c.rx_accepted for c in fresh] == list(range(1, SAMPLES + 1))
    assert asm.bad_frames == 0 and asm.broken_cycles == 0
    assert all(c.missed_cycles == 0 and not any(c.rejected.values()) for c in fresh)
    trace = run_offline(make_estimator(estimator, cell, soc0=0.5, seed=3), rec)
    bus_soc = np.array([c.soc for c in fresh])
    np.testing.assert_array_equal(np.round(bus_soc * 1e4), np.round(trace.soc * 1e4))  # 0.01 %
    np.testing.assert_array_equal(np.round([c.wp * 1e3 for c in fresh]), np.round(trace.wp * 1e3))
    assert {c.status for c in fresh} <= {Status.CONVERGING, Status.TRACKING}


class CountingCollector(IdleCollector):
    def __init__(self) -> None:
        super().__init__()
        self.enabled_while_running: list[bool] = []

    def collect(self) -> int:
        self.enabled_while_running.append(gc.isenabled())
        return super().collect()


def test_collector_owns_gc_while_the_daemon_runs(channel):
    """Without samples the cycle collects once a second; automatic collection is off
    meanwhile and back on after exit."""
    cfg = with_overrides(load_config(NODE_YAML), interface="virtual", channel=channel)
    cfg = dataclasses.replace(cfg, log_level="warning")
    cell = load_cell(cfg.cell)
    collector = CountingCollector()
    daemon = Daemon(cfg, lambda: kernel("ekf-dpr", cell, soc0=0.5, seed=3), collector)
    thread = threading.Thread(target=daemon.run)
    thread.start()
    time.sleep(2.5)
    daemon.stop()
    thread.join(10.0)
    assert not thread.is_alive()
    assert 2 <= collector.collections <= 3
    assert collector.enabled_while_running == [False] * collector.collections
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_a_backlog_from_a_stalled_loop_is_stepped_at_its_arrival_times(channel):
    """The CI failure of 8dddbf9: a 14x replay (7 ms per 0.1 s sample) while the daemon's
    loop is busy for 0.5 s: 70 frames (7 s of measurement time, beyond the 1 s pace burst)
    wait in the bus. Timed by their receive timestamps they arrive at 14x, under the 25x
    pace: every sample is stepped, none shed, no input conflict."""
    codec, cycles = BmsCodec(), []
    asm = CycleAssembler(codec)
    with virtual_daemon(channel) as v:
        daemon = v.daemon
        collect(v.monitor, cycles, asm, lambda: cycles, 5.0)
        rec = make_recording("udds", seed=1).slice(0, SAMPLES)
        player = threading.Thread(target=PackNode(v.pack, codec, rec,
                                                  time_scale=1 / 0.07).play)
        player.start()
        time.sleep(0.15)
        assert daemon._loop is not None
        daemon._loop.call_soon_threadsafe(time.sleep, 0.5)  # the loop is busy for 0.5 s
        player.join(10.0)
        collect(v.monitor, cycles, asm, lambda: cycles[-1].rx_accepted == SAMPLES, 10.0)
    assert daemon.node is not None
    assert daemon.node.diag.rx_accepted == SAMPLES
    assert daemon.node.diag.shed == 0 and daemon.node.diag.missed_cycles == 0
    fresh = [c for c in cycles if c.rx_accepted > 0]
    assert Status.INPUT_CONFLICT not in {c.status for c in fresh}


FOREIGN_DBC = """VERSION ""

BU_: BATT

BO_ 1300 BATT_Pack: 8 BATT
 SG_ PackCurrent : 0|32@1- (1,0) [-2147483648|2147483647] "mA" Vector__XXX
 SG_ PackVoltage : 32|16@1+ (0.001,0) [0|65.535] "V" Vector__XXX
"""


def test_daemon_on_a_signal_map_reads_the_vehicles_frames(channel, tmp_path):
    """The vehicle's own 4s2p, discharge-positive frames in, the offline run's SOC out."""
    (tmp_path / "vehicle.dbc").write_text(FOREIGN_DBC)
    (tmp_path / "map.yaml").write_text(
        "dbc: vehicle.dbc\nmessage: BATT_Pack\ncurrent: PackCurrent\ncurrent_sign: "
        "discharge-positive\npack_voltage: PackVoltage\nseries: 4\nparallel: 2\n"
        "sample_period_s: 0.1\n")
    codec, cycles = BmsCodec(), []
    asm = CycleAssembler(codec)
    rec = make_recording("udds", seed=1).slice(0, SAMPLES)
    msg = cantools.database.load_file(str(tmp_path / "vehicle.dbc")).get_message_by_name(
        "BATT_Pack")
    with virtual_daemon(channel, signal_map=str(tmp_path / "map.yaml")) as d:
        collect(d.monitor, cycles, asm, lambda: cycles, 5.0)
        for i, v in zip(rec.current_a.tolist(), rec.voltage_v.tolist(), strict=True):
            d.pack.send(can.Message(arbitration_id=msg.frame_id, is_extended_id=False,
                                    data=msg.encode({"PackCurrent": round(-2000 * i),
                                                     "PackVoltage": 4 * v})))
            time.sleep(0.005)  # 20x real time, inside timing.max_pace
        collect(d.monitor, cycles, asm, lambda: cycles[-1].rx_accepted == SAMPLES, 10.0)
    cell = d.cell
    fresh = [c for c in cycles if c.rx_accepted > 0]
    assert [c.rx_accepted for c in fresh] == list(range(1, SAMPLES + 1))
    assert all(c.missed_cycles == 0 and not any(c.rejected.values()) for c in fresh)
    trace = run_offline(make_estimator("ekf-dpr", cell, soc0=0.5, seed=3), rec)
    np.testing.assert_array_equal(np.round([c.soc * 1e4 for c in fresh]),
                                  np.round(trace.soc * 1e4))
