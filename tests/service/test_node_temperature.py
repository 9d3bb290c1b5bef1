"""The node's temperature input, with the real kernel and frames from the thermal simulated
pack: decoded, checked (a stopped or −40 °C sensor gets its status within a second and a
substitute, and the SOC does not jump), passed to the kernel where the cell file has a
temperature axis, BMS_Temperature published; a cell file without an axis is unaffected."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest

from bms_node.can.pack_codec import CELL_VOLTAGE, PackCodec
from bms_node.can.temperature import (
    BMS_TEMPERATURE,
    CELL_TEMPERATURE,
    PACK_TEMPERATURE,
    TemperatureCodec,
)
from bms_node.estimation import load_config as load_estimator
from bms_node.estimation.kernel import PackEstimator
from bms_node.estimation.temperature_input import (
    MISSING,
    OK,
    RANGE,
    STALE,
    TemperatureRules,
)
from bms_node.model.cell import load_cell
from bms_node.model.temperature import TemperatureAxis
from bms_node.service.config import load_config
from bms_node.service.node import Node
from sim import node as sim_node
from sim import pack as sim_pack
from sim.thermal import ThermalParams, arrhenius

ROOT = Path(__file__).resolve().parents[2]
CELLS = 6
SAMPLES = 600  # 60 s


def axis_cell():
    """The shipped cell file with the simulated cell's own Arrhenius laws as its axis."""
    cell = load_cell(ROOT / "config" / "cells" / "lfp-8ah.yaml")
    t, points = ThermalParams(), np.array([-20.0, 0.0, 25.0, 45.0])
    rb = arrhenius(points, t.ohmic_activation_j_per_mol, 25.0)
    rp = arrhenius(points, t.branch_activation_j_per_mol, 25.0)
    rows = np.asarray(cell.rpc_ohm).shape[0]
    axis = TemperatureAxis(points, 25.0, rb, rp, np.ones(4), np.repeat(rp[:, None], rows, 1))
    return dataclasses.replace(cell, temperature=axis)


@pytest.fixture(scope="module")
def cold_pack():
    cells = sim_pack.draw_cells(CELLS, 0.6, seed=2)
    return cells, sim_pack.simulate_pack("udds", cells, seed=2, samples=SAMPLES, ambient_c=0.0)


class NoBus:
    def send(self, *_):
        raise AssertionError("no bus here")


def run(pack, cell=None, fault: str | None = None, temperatures: bool = True,
        rules: TemperatureRules | None = None):
    """Play the pack into a node (``rules``: other plausibility rules); per sample: (time,
    cell SOCs in %, BMS_Temperature or None)."""
    cells, rec = pack
    cfg = dataclasses.replace(load_config(ROOT / "config" / "node.yaml"), pack=None,
                              initial_soc=0.6)
    codec, tcodec = PackCodec(CELLS), TemperatureCodec(CELLS)
    cell = cell or load_cell(cfg.cell)
    node = Node(PackEstimator(load_estimator("ekpf-dpr"), cell, CELLS, seed=1), codec, cfg, 0.0)
    if rules is not None:
        assert node.temperatures is not None
        node.temperatures.rules = rules
    sender = sim_node.SeriesPackNode(NoBus(), codec, rec, 8.0 * cells.capacity_factor)
    sender.temperature_codec = tcodec if temperatures else None
    sender.sensor_fault = None if fault is None else sim_node.parse_sensor_fault(fault, CELLS)
    inputs = {codec.input_frame_id, codec.frame_id(CELL_VOLTAGE),
              tcodec.frame_id(PACK_TEMPERATURE), tcodec.frame_id(CELL_TEMPERATURE)}
    out = []
    for k in range(SAMPLES):
        published = []
        for frame in sender.frames(k):
            if frame.arbitration_id in inputs:
                published += node.on_frame(frame, 0.1 * k)
        socs = 100.0 * node.estimate.soc  # % as BMS_CellSOC
        used = [tcodec.decode_temperature_used(f) for f in published
                if f.arbitration_id == tcodec.frame_id(BMS_TEMPERATURE)]
        out.append((0.1 * k, socs, used[0] if used else None))
    return node, out


def test_readings_are_used_published_and_a_cell_file_without_axis_is_unaffected(cold_pack,
                                                                                 caplog):
    caplog.set_level(logging.INFO, logger="bms_node.service.temperatures")
    _, out = run(cold_pack)
    _, rec = cold_pack
    used = [u for _, _, u in out]
    # sample 0 steps on its cell voltages, before its temperature frames: from then on
    assert used[0] is None and all(u is not None for u in used[1:])  # every cycle
    last = used[-1]
    assert last.status == OK and last.substituted == 0
    assert last.min_c == pytest.approx(rec.temperature_c[-1].min(), abs=0.06)
    assert last.max_c == pytest.approx(rec.temperature_c[-1].max(), abs=0.06)
    axis_lines = [r for r in caplog.records if "no temperature axis" in r.getMessage()]
    assert len(axis_lines) == 1
    _, blind = run(cold_pack, temperatures=False)
    assert all(u is None for _, _, u in blind)  # nothing to report: no BMS_Temperature
    np.testing.assert_array_equal(np.stack([s for _, s, _ in out]),
                                  np.stack([s for _, s, _ in blind]))


def test_a_cell_file_with_an_axis_looks_parameters_up_at_the_readings(cold_pack):
    node, out = run(cold_pack, axis_cell())
    t = node.estimator.temperature_c
    assert t is not None
    np.testing.assert_allclose(t, cold_pack[1].temperature_c[-1], atol=0.06)
    _, blind = run(cold_pack, axis_cell(), temperatures=False)  # at the reference 25 °C
    assert np.max(np.abs(out[-1][1] - blind[-1][1])) > 0.0


@pytest.mark.parametrize(("fault", "status", "substituted"),
                         [("5:stop:20", STALE, 2), ("5:open:20", RANGE, 1)])
def test_a_broken_sensor_gets_its_status_within_a_second_and_the_soc_does_not_jump(
        cold_pack, fault, status, substituted):
    _, ref = run(cold_pack, axis_cell())
    _, broken = run(cold_pack, axis_cell(), fault)
    flagged = [t for t, _, u in broken if u is not None and u.status == status]
    assert flagged and 20.0 < flagged[0] <= 21.0
    assert broken[0][2].status == MISSING  # sample 0: before its temperature frames
    assert all(u.status == OK for t, _, u in broken if 0.0 < t < 20.0)
    after = [u for t, _, u in broken if t >= flagged[0]]
    assert all(u.status == status and u.substituted == substituted for u in after)
    assert all(u.min_c > -5.0 for u in after)  # the −40 °C reading is never used
    soc_ref = np.stack([s for _, s, _ in ref])
    soc_broken = np.stack([s for _, s, _ in broken])
    # no jump: no SOC step (%) around the fault larger than the steps of the 10 s before
    steps = np.abs(np.diff(soc_broken, axis=0))
    assert np.max(steps[199:215]) <= np.max(steps[99:199])
    assert np.array_equal(soc_broken[:, :4], soc_ref[:, :4])  # cells with their sensor


def test_without_the_range_check_the_minus_40_reading_would_jump_the_soc(cold_pack):
    _, ref = run(cold_pack, axis_cell())
    _, unchecked = run(cold_pack, axis_cell(), "5:open:20", rules=TemperatureRules(
        min_c=-100.0, stale_s=0.5))
    soc_ref = np.stack([s for _, s, _ in ref])
    soc = np.stack([s for _, s, _ in unchecked])
    steps = np.abs(np.diff(soc[:, 4]))
    print(f"-40 degC used: cell 5 SOC step up to {np.max(steps[199:215]):.2f} % after, "
          f"{np.max(steps[99:199]):.3f} % before; {soc[-1, 4] - soc_ref[-1, 4]:+.1f} points "
          "off the unbroken run at the end")
    assert np.max(steps[199:215]) > 2.0 * np.max(steps[99:199])


def test_a_corrupt_temperature_frame_is_counted_and_dropped(cold_pack):
    _, rec = cold_pack
    cfg = dataclasses.replace(load_config(ROOT / "config" / "node.yaml"), pack=None)
    codec, tcodec = PackCodec(CELLS), TemperatureCodec(CELLS)
    node = Node(PackEstimator(load_estimator("ekpf-dpr"), axis_cell(), CELLS, seed=1), codec,
                cfg, 0.0)
    frame = tcodec.encode_cell_temperatures(0, rec.temperature_c[0])[0]
    frame.data = bytearray(frame.data)
    frame.data[3] ^= 0x10  # the CRC no longer matches
    assert node.on_frame(frame, 0.0) == []
    assert node.diag.rejected["crc"] == 1
    assert node.temperatures is not None and node.temperatures.choice is None
