"""evaluate's state-of-power score (bms_node.evaluation.power): limits applied to the
simulated plant; a simulated input gets it in evaluate --json, a recorded one does not."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bms_node import resources
from bms_node.estimation import power
from bms_node.evaluation import power as score
from bms_node.evaluation.source import simulated_plant
from bms_node.model.cell import load_cell

# the repository's sim package, not tests/sim (a directory without __init__.py that the
# tests' own sys.path entry would otherwise make a namespace package of)
ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="module")
def plant() -> score.Plant:
    found = simulated_plant("profile:udds", 0.5, 0)
    assert found is not None
    return found


def limits_of(charge_a: float, discharge_a: float, by_current: bool) -> power.PowerLimits:
    """One cell's 10 s limits as given."""
    one = np.array([[by_current]])
    return power.PowerLimits(
        horizons_s=(10.0,), confidence=0.975, charge_current_a=np.array([[charge_a]]),
        discharge_current_a=np.array([[discharge_a]]), charge_by_current=one,
        discharge_by_current=one, pack_charge_current_a=np.array([charge_a]),
        pack_discharge_current_a=np.array([discharge_a]), charge_cell=np.array([0]),
        discharge_cell=np.array([0]), charge_power_w=np.array([3.4 * charge_a]),
        discharge_power_w=np.array([3.2 * discharge_a]))


def test_score_sees_a_crossing_and_a_timid_limit(plant: score.Plant) -> None:
    cell = load_cell(resources.cell_path("lfp-8ah"))
    wide = replace(cell, limits=replace(cell.limits, current_min_a=-300.0,
                                        current_max_a=300.0))
    k = 100  # 10 s into the drive: SOC 50 %
    [crossing] = score.score(wide, plant, [(k, limits_of(290.0, -290.0, False))])
    assert crossing["crossed_pct"] == 100.0 and crossing["trials"] == 2
    assert crossing["end_margin_mv_mean"] is None  # crossed: no margin to report
    assert crossing["limit_over_true_min"] > 1.0
    [timid] = score.score(wide, plant, [(k, limits_of(5.0, -5.0, False))])
    assert timid["crossed_pct"] == 0.0 and timid["voltage_limited"] == 2
    assert timid["limit_over_true_min"] < 0.3  # the plant takes > 16 A both ways for 10 s
    assert timid["end_margin_mv_mean"] > 100.0
    [capped] = score.score(cell, plant, [(k, limits_of(cell.limits.current_max_a,
                                                       cell.limits.current_min_a, True))])
    assert capped["limit_over_true_min"] == pytest.approx(1.0)  # the cap is the true limit
    assert capped["voltage_limited"] == 0


def test_evaluate_json_has_sop_for_simulated_inputs_only(tmp_path) -> None:
    cmd = [sys.executable, "-m", "bms_node", "evaluate", "--config", "ekf-dpr", "--json"]
    out = subprocess.run([*cmd, "--profile", "udds", "--soc0-true", "0.9"],
                         capture_output=True, text=True, timeout=300, check=True)
    [result] = json.loads(out.stdout)["results"]
    rows = result["sop"]
    assert [r["horizon_s"] for r in rows] == [2.0, 10.0, 30.0]
    probes = 4  # UDDS, 1369 s: one every 300 s from 300 s on
    assert all(r["trials"] == 2 * probes for r in rows)
    assert all(r["crossed_pct"] == 0.0 for r in rows), rows
    csv = tmp_path / "rec.csv"
    subprocess.run([sys.executable, "-m", "sim.export", "udds", str(csv), "--soc0", "0.9"],
                   check=True, capture_output=True, timeout=120)
    out = subprocess.run([*cmd, "--csv", str(csv)], capture_output=True, text=True,
                         timeout=300, check=True)
    assert json.loads(out.stdout)["results"][0]["sop"] is None
