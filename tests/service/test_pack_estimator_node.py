"""The pack node with the real batched estimator, frames from the simulated pack node:
samples assembled per counter, a missing frame makes its cells missing (never mixed), bad
cells and a wrong pack sum are counted, the outputs decode; the pack configuration."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cantools
import numpy as np
import pytest

from bms_node.can.codec import Measurement, Status
from bms_node.can.pack_codec import CELL_SOC, CELL_VOLTAGE, PACK_LIMITS, PACK_SOC, PackCodec
from bms_node.estimation import load_config as load_estimator
from bms_node.estimation.kernel import PackEstimator
from bms_node.estimation.rest import NARROW, RESTART
from bms_node.model.cell import load_cell
from bms_node.service.config import ConfigError, from_dict, load_config
from bms_node.service.pack_node import PackEstimatorNode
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
    return PackEstimatorNode(est, codec, cfg, 0.0), codec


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
    assert node.incomplete_samples == 0 and node.pack_sum_mismatch == 0
    limits = db.decode_message(out[1].arbitration_id, out[1].data)
    assert limits["MinCell"] == 4  # 1-based: the weak cell
    truth = pack[1].soc_true[2999]
    est = node.last_estimate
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
            est = node.last_estimate
            assert np.isnan(est.innovation_v[3:6]).all()
            assert not np.isnan(est.innovation_v[np.r_[0:3, 6]]).any()
        for frame in frames[1:]:
            node.on_frame(frame, 0.1 * k)
    assert node.incomplete_samples == 1 and node.diag.rx_accepted == 200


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
    assert node.diag.rejected["range"] == 1 and node.pack_sum_mismatch == 1
    orphan = codec.encode_cell_voltages(3, pack[1].voltage_v[20])[0]  # no measurement of 3
    assert node.on_frame(orphan, 2.0) == []
    assert node.diag.rejected["counter"] == 1
    # a later sample's measurement closes a sample whose cells never all came
    node.on_frame(codec.encode_measurement(Measurement(5, -5.0, 23.0)), 2.1)
    node.on_frame(codec.encode_measurement(Measurement(6, -5.0, 23.0)), 2.2)
    assert node.incomplete_samples == 1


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
    cfg = from_dict({**base(), "pack": {"cells": 3, "capacity_factors": [1.0, 0.9, 1.1]}},
                    "node.yaml")
    assert cfg.pack is not None and cfg.pack.capacity_factors == (1.0, 0.9, 1.1)
    with pytest.raises(ConfigError, match="'state_file': not supported with a pack"):
        from_dict({**base(), "pack": {"cells": 3}, "state_file": str(tmp_path / "s.json")},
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
            rest = node.last_estimate.rest
            if rest is not None:
                acted += int(np.count_nonzero(np.isin(rest.outcome, (RESTART, NARROW))))
    print(f"{acted} cell restarts/narrowings; end |e| "
          f"{np.round(100 * np.abs(node.last_estimate.soc - parked[1].soc_true[-1]), 1)} %, "
          f"σ {np.round(100 * node.last_estimate.soc_std, 1)} %")
    assert acted > 0
    assert "rest check after" in caplog.text and "s at rest: cells " in caplog.text
    est, truth = node.last_estimate, parked[1].soc_true[-1]
    assert np.all(np.abs(est.soc - truth) <= 2.0 * est.soc_std)
