"""Shed samples keep their charge (issue 23), with the real estimator through Node:
a simulated UDDS delivered in bursts at 50x real time against ``timing.max_pace: 60`` (the
soak of the issue: 12 % shed, SOC 17-25 points off with σ 5 %), then smoothly at 50x in
batches of two frames (the daemon's receive batches)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from kernels import kernel

from bms_node.can.codec import BmsCodec, Measurement
from bms_node.model.cell import load_cell
from bms_node.service.config import load_config
from bms_node.service.node import Node
from sim.scenario import make_recording

NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"
BURST = 25  # frames per burst, one burst every 0.05 s: 50x real time on average
PACE = 60.0


@dataclasses.dataclass
class Run:
    soc: np.ndarray  # published SOC after each sample (NaN where nothing was published)
    soc_std: np.ndarray
    shed_at_s: list[float]  # arrival time of each shed sample
    flood_end_s: float
    final_soc: float
    final_std: float
    shed: int


def _run(bursts: bool) -> Run:
    """ekf-dpr (tight σ: charge lost would show; ekpf-dpr's σ of 13 % at the end of this
    drive hid main's 13-point error there) from the true start SOC; ``bursts``: the first half in
    bursts of BURST frames (each burst's last frame the newest), the second at 50x in
    pairs; else every sample at real time."""
    cfg = load_config(NODE_YAML)
    cfg = dataclasses.replace(cfg, initial_soc=0.9,
                              timing=dataclasses.replace(cfg.timing, max_pace=PACE))
    codec = BmsCodec()
    rec = make_recording("udds", seed=1)
    n, half = len(rec.time_s), len(rec.time_s) // 2
    node = Node(kernel("ekf-dpr", load_cell(cfg.cell), soc0=0.9, seed=0),
                         codec, cfg, 0.0)
    soc, std = np.full(n, np.nan), np.full(n, np.nan)
    shed_at, flood_end = [], 1.0 + 0.05 * (half // BURST)
    for k in range(n):
        if not bursts:
            now, newest = 1.0 + 0.1 * k, True
        elif k < half:
            now, newest = 1.0 + 0.05 * (k // BURST), k % BURST == BURST - 1 or k == half - 1
        else:
            now, newest = flood_end + 0.004 * ((k - half) // 2 + 1), (k - half) % 2 == 1
        shed = node.diag.shed
        frame = codec.encode_measurement(Measurement(k % 15, float(rec.current_a[k]),
                                                     float(rec.voltage_v[k])))
        if node.on_frame(frame, now, newest):
            soc[k], std[k] = node.estimate.soc[0], node.estimate.soc_std[0]
        if node.diag.shed != shed:
            shed_at.append(now)
    node.on_tick(now)
    return Run(soc, std, shed_at, flood_end, node.estimate.soc[0], node.estimate.soc_std[0],
               node.diag.shed)


@pytest.fixture(scope="module")
def runs() -> tuple[Run, Run, np.ndarray]:
    return _run(False), _run(True), make_recording("udds", seed=1).soc_true


def test_a_shed_drive_ends_where_the_unshed_one_does_within_2_sigma(runs):
    steady, shed, truth = runs
    n = len(truth)
    assert steady.shed == 0
    assert shed.shed >= 0.1 * n  # measured: 4105 of 13690 (30 %; main bbd2446: 9985)
    assert abs(shed.final_soc - steady.final_soc) <= 0.01  # measured 0.63 % (main: 29.2 %)
    assert abs(shed.final_soc - truth[-1]) <= 2 * shed.final_std  # 0.34σ (main: 9.3σ)
    after = slice(n // 2, n)  # every published sample after the flood
    published = ~np.isnan(shed.soc[after])
    assert published.all()
    assert np.all(np.abs(shed.soc[after] - truth[after]) <= 2 * shed.soc_std[after])


def test_shedding_ends_within_one_pace_budget_after_the_flood(runs):
    _, shed, _ = runs
    assert shed.shed_at_s and min(shed.shed_at_s) < shed.flood_end_s
    budget_s = load_config(NODE_YAML).timing.pace_burst_s / PACE  # refills the burst
    assert max(shed.shed_at_s) <= shed.flood_end_s + budget_s  # main: shed to the end
