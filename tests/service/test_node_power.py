"""The node's state of power (bms_node.service.sop) with the real kernel: BMS_PowerLimits/W
go out with every cycle once a result exists, are recomputed from a snapshot once a second,
are never older than ``timing.power_max_age_s``, and a slow computation on the worker never
holds the cycle; a pack's frames name its limiting cell."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bms_node.can import power as power_frames
from bms_node.can.codec import BmsCodec, Measurement
from bms_node.can.pack_codec import PACK_LIMITS, PackCodec
from bms_node.estimation import load_config as load_estimator
from bms_node.estimation import power
from bms_node.estimation.kernel import PackEstimator
from bms_node.model.cell import load_cell
from bms_node.service import sop
from bms_node.service.config import ConfigError, from_dict, load_config
from bms_node.service.node import Node
from sim import pack as sim_pack
from sim.cell import load_params
from sim.node import SeriesPackNode

ROOT = Path(__file__).resolve().parents[2]
NODE_YAML = ROOT / "config" / "node.yaml"
LIMITS_ID, WATTS_ID = 0x32C, 0x32D
WAIT_S = 30.0  # bound on waiting for one computation (about 10 ms here)
POWER_CODEC = BmsCodec(messages=power_frames.MESSAGES)  # decodes the frames of any node


def kernel(cells: int = 1) -> PackEstimator:
    cfg = load_config(NODE_YAML)
    return PackEstimator(load_estimator("ekf-dpr"), load_cell(cfg.cell), cells, seed=1)


def node_of(est: PackEstimator, source: sop.Snapshot | None, max_age_s: float = 2.0,
            codec: BmsCodec | None = None) -> Node:
    cfg = load_config(NODE_YAML)
    cfg = dataclasses.replace(cfg, initial_soc=None, pack=None,
                              timing=dataclasses.replace(cfg.timing, power_max_age_s=max_age_s))
    return Node(est, codec or BmsCodec(), cfg, start_s=0.0, power_source=source)


def meas(codec: BmsCodec, k: int):
    """Sample ``k`` of a charge near full at 1C, the voltage rising 2 mV a sample: the 30 s
    charge limit is the voltage limit's and moves."""
    return codec.encode_measurement(Measurement(k % 15, 8.0, 3.40 + 0.002 * k))


def power_of(frames) -> dict[float, dict[str, float]]:
    """The BMS_PowerLimits and BMS_PowerLimitsW signals of one cycle, by horizon."""
    out: dict[float, dict[str, float]] = {}
    for f in frames:
        if f.arbitration_id in (LIMITS_ID, WATTS_ID):
            _, signals = POWER_CODEC.decode(f)
            horizon = signals.get("PowLim_Horizon", signals.get("PowLimW_Horizon"))
            out.setdefault(horizon, {}).update(signals)
    return out


def floored(limits: power.PowerLimits) -> dict[float, tuple[float, float, float, float]]:
    """What the frames carry of ``limits``: per horizon charge/discharge A and W."""
    return {h: (power_frames.floored(limits.pack_charge_current_a[k], 0.1),
                power_frames.floored(limits.pack_discharge_current_a[k], 0.1),
                power_frames.floored(limits.charge_power_w[k], 1.0),
                power_frames.floored(limits.discharge_power_w[k], 1.0))
            for k, h in enumerate(limits.horizons_s)}


def carried(cycle: dict[float, dict[str, float]]) -> dict[float, tuple[float, ...]]:
    return {h: (s["ChargeCurrentLimit"], s["DischargeCurrentLimit"], s["ChargePowerLimit"],
                s["DischargePowerLimit"]) for h, s in cycle.items()}


class Gated:
    """A slow source: each computation (the real one, on the snapshot taken at its
    start) waits for :attr:`gate` on the worker; records each snapshot's state."""

    def __init__(self, est: PackEstimator) -> None:
        self.take = sop.kernel_snapshot(est)
        self.est = est
        self.gate = threading.Event()
        self.expected: list[power.PowerLimits] = []  # power.of at each snapshot

    def __call__(self) -> sop.Computation:
        job = self.take()
        self.expected.append(power.of(self.est))

        def run() -> power.PowerLimits:
            if not self.gate.wait(WAIT_S):
                raise TimeoutError("gate never opened")
            return job()
        return run


def test_limits_go_out_every_cycle_once_computed_and_are_recomputed_once_a_second():
    est = kernel()
    source = Gated(est)
    source.gate.set()
    node = node_of(est, source)
    codec = BmsCodec()
    cycles = []
    for k in range(25):  # 2.5 s of samples at 10 Hz, each computation finished before the next
        now = 0.05 + 0.1 * k
        cycles.append(power_of(node.on_frame(meas(codec, k), now)))
        node.on_idle(now)
        assert node.power is not None and node.power.wait(WAIT_S)
    node.close()
    assert len(source.expected) == 3  # at 0.05 s, one second later and another
    assert cycles[0] == {}  # the first cycle goes out before its computation
    horizons = est.config.power.horizons_s
    assert all(sorted(c) == sorted(horizons) for c in cycles[1:])  # a pair per horizon
    # each cycle carries the newest computation's limits, of the state at its snapshot
    changes = [k for k in range(2, 25) if carried(cycles[k]) != carried(cycles[k - 1])]
    assert len(changes) == 2 and changes[1] - changes[0] in (10, 11), changes  # 1 s apart
    for first, last, expected in zip([1, *changes], [*changes, 25], source.expected,
                                     strict=True):
        assert all(carried(c) == floored(expected) for c in cycles[first:last])
    lim = cycles[-1]
    assert 0.0 < lim[30.0]["ChargeCurrentLimit"] < lim[2.0]["ChargeCurrentLimit"]
    assert lim[2.0]["ChargeCurrentLimit"] <= est.cell.limits.current_max_a
    assert 0.0 < lim[10.0]["DischargeCurrentLimit"] <= -est.cell.limits.current_min_a
    assert lim[10.0]["DischargePowerLimit"] > 0.0 and lim[10.0]["ChargeLimitCell"] == 1


def test_a_slow_computation_never_holds_the_cycle_and_old_limits_are_not_sent():
    est = kernel()
    source = Gated(est)
    max_age_s = 1.5
    node = node_of(est, source, max_age_s=max_age_s)
    codec = BmsCodec()
    assert node.power is not None
    source.gate.set()  # the first computation finishes at once
    node.on_frame(meas(codec, 0), 0.05)
    node.on_idle(0.05)
    assert node.power.wait(WAIT_S)
    source.gate.clear()  # the next ones wait on the worker until the gate opens
    sent, held = {}, []
    for k in range(1, 30):
        now = 0.05 + 0.1 * k
        start = time.monotonic()
        frames = node.on_frame(meas(codec, k), now)
        node.on_idle(now)
        held.append(time.monotonic() - start)
        assert frames[0].arbitration_id == 0x320  # BMS_SOC every cycle
        sent[round(now, 2)] = bool(power_of(frames))
    # the second computation started at 1.05 s and is still waiting: the 0.05 s limits go
    # out up to their age bound, then none
    assert len(source.expected) == 2 and not node.power.wait(0.0)
    assert all(sent[t] == (t - 0.05 <= max_age_s + 1e-9) for t in sent), sent
    assert max(held) < 1.0  # the cycle never waited for the gate (30 s)
    source.gate.set()
    assert node.power.wait(WAIT_S)
    now = 0.05 + 0.1 * 30  # 1.95 s after the second snapshot: older than the bound too
    assert power_of(node.on_frame(meas(codec, 30), now)) == {}
    node.on_idle(now)  # a third, fresh one
    assert node.power.wait(WAIT_S)
    back = power_of(node.on_frame(meas(codec, 31), now + 0.1))
    node.close()
    assert len(source.expected) == 3 and carried(back) == floored(source.expected[2])


def test_a_failed_step_drops_the_limits(monkeypatch):
    est = kernel()
    node = node_of(est, sop.kernel_snapshot(est))
    codec = BmsCodec()
    assert node.power is not None
    node.on_frame(meas(codec, 0), 0.05)
    node.on_idle(0.05)
    assert node.power.wait(WAIT_S)
    assert power_of(node.on_frame(meas(codec, 1), 0.15))

    def fail(*_):
        raise FloatingPointError("boom")

    monkeypatch.setattr(est, "step", fail)
    assert power_of(node.on_frame(meas(codec, 2), 0.25)) == {}
    monkeypatch.undo()
    assert power_of(node.on_frame(meas(codec, 3), 0.35)) == {}  # re-initialized: none yet
    node.on_idle(0.35)
    assert node.power.wait(WAIT_S)
    assert power_of(node.on_frame(meas(codec, 4), 0.45))
    node.close()


def test_without_a_source_no_limits_are_sent():
    est = kernel()
    node = node_of(est, None)
    frames = node.on_frame(meas(BmsCodec(), 0), 0.05)
    node.on_idle(0.05)
    assert node.power is None and power_of(frames) == {} and len(frames) == 4


def test_the_snapshot_is_a_copy_the_kernel_does_not_change():
    est = kernel()
    est.step(-8.0, np.array([3.25]), 0.1)
    job = sop.kernel_snapshot(est)()
    before = power.of(est)
    for _ in range(50):  # the kernel moves on (SOC, Up) while the computation waits
        est.step(-30.0, np.array([3.1]), 0.1)
    assert floored(job()) == floored(before) != floored(power.of(est))


def test_a_pack_names_its_limiting_cell():
    cells = 7
    spread = sim_pack.PackSpread(weak_cell=3)
    drawn = sim_pack.draw_cells(cells, 0.6, seed=2, spread=spread)
    rec = sim_pack.simulate_pack("udds", drawn, seed=2)
    codec = PackCodec(cells)
    est = PackEstimator(load_estimator("ekpf-dpr"), load_cell(load_config(NODE_YAML).cell),
                        cells, seed=1)
    node = node_of(est, sop.kernel_snapshot(est), codec=codec)

    class NoBus:
        def send(self, *_):
            raise AssertionError("no bus here")

    pack_node = SeriesPackNode(NoBus(), codec, rec,
                               load_params().capacity_ah * drawn.capacity_factor)
    inputs = {codec.input_frame_id, codec.frame_id("PACK_CellVoltage")}
    out = []
    for k in range(3000):
        now = 0.05 + 0.1 * k
        out = [f for frame in pack_node.frames(k) if frame.arbitration_id in inputs
               for f in node.on_frame(frame, now)]
        node.on_idle(now)
    assert node.power is not None and node.power.wait(WAIT_S)
    out = [f for frame in pack_node.frames(3000) if frame.arbitration_id in inputs
           for f in node.on_frame(frame, 300.05)]
    node.close()
    limits = dict(codec.decode(f) for f in out)[PACK_LIMITS]
    cycle = power_of(out)
    assert limits["MinCell"] == 4  # 1-based: the weak cell, the emptiest
    assert all(c["DischargeLimitCell"] == 4 for c in cycle.values()), cycle
    assert all(1 <= c["ChargeLimitCell"] <= cells for c in cycle.values())


@pytest.mark.parametrize("value", [1.0, 61.0, float("nan")])
def test_the_age_bound_is_checked(value):
    data = {"cell": "lfp-8ah", "estimator": "ekpf-dpr", "dbc": "bms",
            "timing": {"power_max_age_s": value}}
    with pytest.raises(ConfigError, match=r"timing\.power_max_age_s.*must be in \[1\.5, 60\]"):
        from_dict(data, "node.yaml")
