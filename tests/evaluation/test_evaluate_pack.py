"""``bms-node evaluate --cells N LOG``: a pack's CAN log, scored cell by cell and as a pack,
with the daemon's own pack node (the same estimates as feeding it the frames)."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import numpy as np
import pytest

from bms_node import resources
from bms_node.can.pack_codec import PackCodec
from bms_node.estimation import load_config
from bms_node.evaluation.pack import evaluate_pack_log
from bms_node.model.cell import load_cell
from bms_node.service.config import load_config as load_node_config
from sim import pack as sim_pack
from sim.cell import load_params
from sim.node import SeriesPackNode

CELLS, SAMPLES = 5, 1500


class NoBus:
    def send(self, *_):
        raise AssertionError("no bus here")


@pytest.fixture(scope="module")
def pack_log(tmp_path_factory):
    """A candump -L log of bms-sim --cells 5 --weak-cell 2 (UDDS from 30 %), one sample per
    0.1 s: measurement, cell voltages, pack truth, cell truths."""
    cells = sim_pack.draw_cells(CELLS, 0.3, seed=4, spread=sim_pack.PackSpread(weak_cell=1))
    rec = sim_pack.simulate_pack("udds", cells, seed=4, samples=SAMPLES)
    node = SeriesPackNode(NoBus(), PackCodec(CELLS), rec,
                          load_params().capacity_ah * cells.capacity_factor)
    path = tmp_path_factory.mktemp("pack") / "pack.log"
    with can.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for k in range(SAMPLES):
            for j, frame in enumerate(node.frames(k)):
                frame.timestamp = 1e9 + 0.1 * k + 1e-5 * j
                frame.channel = "vcan0"
                writer.on_message_received(frame)
    return path, rec


def test_pack_log_scores_every_cell_and_the_pack(pack_log):
    path, rec = pack_log
    result = evaluate_pack_log(path, load_config("ekpf-dpr"),
                               load_cell(resources.cell_path()), CELLS,
                               load_node_config(resources.node_yaml_path()), soc0=0.5, seed=1)
    assert len(result.time_s) == SAMPLES
    np.testing.assert_allclose(result.soc_true, rec.soc_true, atol=1e-5)  # 0.001 % on the bus
    cells, pack = result.within_2sigma()
    assert len(result.cell_metrics()) == CELLS
    assert np.all(cells >= 0.9) and pack >= 0.9, (cells, pack)
    assert result.pack_metrics() is not None
    assert int(result.min_cell[-1]) == 1  # the weak cell
    assert np.all(np.abs(result.pack_soc - result.pack_soc_true) <= 2 * result.pack_soc_std
                  + 0.02)


@pytest.mark.parametrize("name", ["ekf-dpr", "ekf-thevenin"])
def test_the_ekf_configurations_score_a_pack_log(pack_log, name):
    """The shipped EKFs (online ohmic tracking and the innovation-fed bias, per cell) run a
    pack log as the EKPF does: every sample stepped, every cell's SOC and σ a number.
    (Scored only for running: 150 s from 50 % is not long enough for an EKF to converge.)"""
    path, _ = pack_log
    result = evaluate_pack_log(path, load_config(name), load_cell(resources.cell_path()),
                               CELLS, load_node_config(resources.node_yaml_path()), soc0=0.5)
    assert len(result.time_s) == SAMPLES and len(result.cell_metrics()) == CELLS
    assert np.all((result.soc >= 0.0) & (result.soc <= 1.0) & (result.soc_std > 0.0))


def test_the_cli_prints_a_row_per_cell_and_the_pack(pack_log):
    path, _ = pack_log
    done = subprocess.run([sys.executable, "-m", "bms_node", "evaluate", "--cells",
                           str(CELLS), str(path), "--json"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["samples"] == SAMPLES and len(out["cell_metrics"]) == CELLS
    assert out["final_min_cell"] == 2 and out["pack_metrics"] is not None
    table = subprocess.run([sys.executable, "-m", "bms_node", "evaluate", "--cells",
                            str(CELLS), str(path)], capture_output=True, text=True, timeout=300)
    assert table.returncode == 0 and "cell 5 " in table.stdout and "pack " in table.stdout


def test_bad_pack_arguments_are_usage_errors(pack_log, tmp_path):
    path, _ = pack_log
    for args, message in ((["--cells", "5"], "needs a CAN log"),
                          (["--cells", "0", str(path)], "--cells must be in 1..200"),
                          (["--cells", "6", str(path)], "cells [6] have no valid voltage")):
        done = subprocess.run([sys.executable, "-m", "bms_node", "evaluate", *args],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 2 and message in done.stderr, done.stderr
