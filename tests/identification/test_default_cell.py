"""config/cells/lfp-8ah.yaml is what `bms-node identify` makes of the simulated cell's
Section 3.1 tests; on the Table 6 profile the identified DPR model beats Thevenin."""

from pathlib import Path

import numpy as np
import pytest

from bms_node.identification.pipeline import Options, identify, open_loop_error
from bms_node.model import load_cell
from sim.scenario import make_recording

DEFAULT_CELL = Path(__file__).parents[2] / "config" / "cells" / "lfp-8ah.yaml"
TABLES = ("soc_axis", "ocv_v", "rb_ohm", "rpt_ohm", "cp_f", "rpc_current_axis_a", "rpc_ohm")


@pytest.fixture(scope="module")
def regenerated():
    # the same recordings as the CSVs named in the file's header (seeds 1, 2, 3, and the
    # --check validation run, seed 4), in memory
    recs = [make_recording(name, seed=seed)
            for seed, name in enumerate(("ident-pulse", "ident-cc", "ident-ocv"), start=1)]
    return identify([recs[0]], [recs[1]], [recs[2]], Options(name="lfp-8ah", soc0=1.0),
                    check_recs=[make_recording("validation", seed=4)], report=False).cell


def test_committed_default_cell_matches_regeneration(regenerated):
    committed = load_cell(DEFAULT_CELL)
    assert committed.source.startswith("bms-node identify ")
    assert committed.capacity_ah == pytest.approx(regenerated.capacity_ah, rel=1e-9)
    for name in TABLES:  # CSV rounding of time stamps only
        np.testing.assert_allclose(getattr(committed, name), getattr(regenerated, name),
                                   rtol=1e-6, err_msg=name)
    np.testing.assert_allclose(committed.wp_law.rise_poly, regenerated.wp_law.rise_poly,
                               rtol=1e-4, atol=1e-9)
    assert committed.rb_step_ratio == pytest.approx(regenerated.rb_step_ratio, abs=1e-4)
    assert committed.slow_branch is not None and regenerated.slow_branch is not None
    assert committed.slow_branch.r_ohm == pytest.approx(regenerated.slow_branch.r_ohm, rel=1e-6)
    assert committed.slow_branch.tau_s == pytest.approx(regenerated.slow_branch.tau_s, rel=1e-6)
    # the simulated cell's slowest branch: 4.5 mΩ (× 1.2 on discharge), τ 800 s
    assert 4.0e-3 < committed.slow_branch.r_ohm < 6.0e-3
    assert 600.0 < committed.slow_branch.tau_s < 1000.0
    assert committed.ocv_hysteresis_v == pytest.approx(regenerated.ocv_hysteresis_v, abs=2e-6)
    # the simulated cell's hysteresis_v is 5 mV (sim/cells/lfp-8ah-sim.yaml)
    assert committed.ocv_hysteresis_v == pytest.approx(0.005, abs=1e-3)
    assert 0.8 < committed.rb_step_ratio < 1.0  # the pulse fit's Rb exceeds a 0.1 s step's


def test_committed_default_cell_carries_its_identified_model_error(regenerated):
    committed, fresh = load_cell(DEFAULT_CELL).model_error, regenerated.model_error
    assert committed is not None and fresh is not None
    # the validation run is the out-of-sample one; the single pulse and CC tests cannot be
    # left out (nothing would identify a cell without them), so they are scored in sample
    assert committed.scored[0] == "check validation.csv (out of sample)"
    assert [line.split()[0] for line in committed.scored] == ["check", "pulse", "cc"]
    assert all(line.endswith("(in sample)") for line in committed.scored[1:])
    # CSV rounding only (the decorrelation fit is a grid search: one grid step apart at most)
    np.testing.assert_allclose(committed.bias_std_v, fresh.bias_std_v, rtol=0.02)
    assert committed.bias_tau_s == pytest.approx(fresh.bias_tau_s, rel=0.13)
    assert committed.current_tau_s == pytest.approx(fresh.current_tau_s, rel=0.05)
    assert committed.voltage_std_v == pytest.approx(fresh.voltage_std_v, rel=0.02)
    # the simulated cell is the easy case: a few mV of slow error on the plateau
    assert 0.002 < committed.bias_std_v[2, 0] < 0.008


def test_dpr_beats_thevenin_open_loop_on_table6(regenerated):
    validation = make_recording("validation", seed=4)
    error = open_loop_error(regenerated, validation, validation.soc_true, "check")
    print(f"\nTable 6 open loop, true SOC: DPR RMSE {error.rmse_dpr_v * 1e3:.2f} mV, max "
          f"{error.max_dpr_v * 1e3:.2f} mV; Thevenin RMSE {error.rmse_thevenin_v * 1e3:.2f} "
          f"mV, max {error.max_thevenin_v * 1e3:.2f} mV")
    assert error.rmse_dpr_v < error.rmse_thevenin_v
    assert error.max_dpr_v < error.max_thevenin_v
