"""Cell YAML loading: round trip and validation errors that name file and key."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml
from model_cells import make_cell

from bms_node.model import CellFileError, SlowBranch, dump_cell, load_cell, to_dict

REPO = Path(__file__).resolve().parents[2]


def test_default_cell_file_loads():
    cell = load_cell(REPO / "config" / "cells" / "lfp-8ah.yaml")
    assert cell.capacity_ah > 0 and len(cell.soc_axis) == len(cell.ocv_v)


def test_dump_then_load_round_trips(tmp_path):
    cell = make_cell()
    dump_cell(cell, tmp_path / "c.yaml", header="made by a test")
    back = load_cell(tmp_path / "c.yaml")
    assert (tmp_path / "c.yaml").read_text().startswith("# made by a test\n")
    assert to_dict(back) == to_dict(cell)
    np.testing.assert_array_equal(back.rpc_ohm, cell.rpc_ohm)


def write(tmp_path, data) -> Path:
    path = tmp_path / "bad-cell.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def edited(edit):
    data = copy.deepcopy(to_dict(make_cell()))
    edit(data)
    return data


CASES = [
    (lambda d: d.pop("rb_ohm"), "'rb_ohm': missing"),
    (lambda d: d["limits"].pop("voltage_max_v"), "'limits.voltage_max_v': missing"),
    (lambda d: d.update(rb_ohms=[1]), "'rb_ohms': unknown key"),
    (lambda d: d["wp_law"].update(window=1), "'wp_law.window': unknown key"),
    (lambda d: d.update(soc_axis=[0.0, 0.5, 0.4, 0.9, 1.0]), "'soc_axis': axis not strictly"),
    (lambda d: d.update(soc_axis=[-0.1, 0.1, 0.5, 0.9, 1.0]), "'soc_axis': outside [0, 1]"),
    (lambda d: d.update(soc_axis=[0.0, 0.1, 0.5, 0.9, 1.1]), "'soc_axis': outside [0, 1]"),
    (lambda d: d["rpc"].update(current_axis_a=[-16, -4, 16, 4]),
     "'rpc.current_axis_a': axis not strictly"),
    (lambda d: d["rpc"].update(current_axis_a=[-16, 0, 4, 16]), "'rpc.current_axis_a'"),
    (lambda d: d["rpc"].update(current_axis_a=[1, 2, 4, 16]), "'rpc.current_axis_a'"),
    (lambda d: d["rpt_ohm"].__setitem__(2, -0.001), "'rpt_ohm[2]': negative"),
    (lambda d: d["cp_f"].__setitem__(0, 0.0), "'cp_f[0]': zero"),
    (lambda d: d["rpc"]["rpc_ohm"][1].__setitem__(3, -1e-3), "'rpc.rpc_ohm[1][3]': negative"),
    (lambda d: d.update(ocv_v=[3.0, 3.1]), "'ocv_v': expected 5 values"),
    (lambda d: d["rpc"]["rpc_ohm"].pop(), "'rpc.rpc_ohm': expected 4 rows"),
    (lambda d: d["rpc"]["rpc_ohm"][0].pop(), "'rpc.rpc_ohm[0]': expected 5 values"),
    (lambda d: d.update(ocv_v=[3.0, 3.1, 3.1, 3.3, 3.4]), "'ocv_v': axis not strictly"),
    (lambda d: d.update(capacity_ah="8 Ah"), "'capacity_ah': expected a number"),
    (lambda d: d.update(capacity_ah=-8.0), "'capacity_ah': must be > 0"),
    (lambda d: d["rb_ohm"].__setitem__(1, "x"), "'rb_ohm[1]': expected a number"),
    (lambda d: d.update(rb_ohm=0.01), "'rb_ohm': expected a list"),
    (lambda d: d.update(limits=[1, 2]), "'limits': expected a mapping"),
    (lambda d: d.update(coulombic_efficiency=1.2), "'coulombic_efficiency'"),
    (lambda d: d["wp_law"].update(rise_poly=[1, 2]), "'wp_law.rise_poly': expected 3"),
    (lambda d: d["wp_law"].update(fall_step_per_s=0.1), "'wp_law.fall_step_per_s'"),
    (lambda d: d.update(format_version=2), "'format_version'"),
    (lambda d: d["limits"].update(current_min_a=5.0), "'limits.current_min_a'"),
    (lambda d: d["rpc"]["rpc_ohm"][2].__setitem__(0, 0.0), "'rpc.rpc_ohm[2][0]': zero"),
    (lambda d: d["rb_ohm"].__setitem__(3, float("nan")), "'rb_ohm[3]': not finite"),
    (lambda d: d["cp_f"].__setitem__(4, float("inf")), "'cp_f[4]': not finite"),
    (lambda d: d["rpc"]["rpc_ohm"][0].__setitem__(1, float("-inf")),
     "'rpc.rpc_ohm[0][1]': not finite"),
    (lambda d: d.update(capacity_ah=float("nan")), "'capacity_ah': not finite"),
    (lambda d: d.update(ocv_hysteresis_v=-0.01), "'ocv_hysteresis_v': must be >= 0"),
    (lambda d: d.update(ocv_hysteresis_v=float("nan")), "'ocv_hysteresis_v': not finite"),
    (lambda d: d.update(ocv_hysteresis_v=[0.01, 0.02]), "'ocv_hysteresis_v': expected 5"),
    (lambda d: d.update(ocv_hysteresis_v=[0.01, 0.02, -0.01, 0.0, 0.0]),
     "'ocv_hysteresis_v[2]': negative"),
    (lambda d: d.update(slow_branch={"r_ohm": 0.0, "tau_s": 800.0}),
     "'slow_branch.r_ohm': must be > 0"),
    (lambda d: d.update(slow_branch={"r_ohm": 0.004, "tau_s": 5.0}), "'slow_branch.tau_s'"),
    (lambda d: d.update(slow_branch={"r_ohm": 0.004, "tau_s": float("inf")}),
     "'slow_branch.tau_s': not finite"),
    (lambda d: d.update(slow_branch={"r_ohm": 0.004}), "'slow_branch.tau_s': missing"),
    (lambda d: d.update(slow_branch=0.004), "'slow_branch': expected a mapping"),
]


@pytest.mark.parametrize(("edit", "message"), CASES)
def test_validation_error_names_file_and_key(tmp_path, edit, message):
    path = write(tmp_path, edited(edit))
    with pytest.raises(CellFileError) as info:
        load_cell(path)
    text = str(info.value)
    assert text.startswith(f"{path}: key "), text
    assert message in text, text


def test_hysteresis_number_or_list_round_trips(tmp_path):
    for value in (0.025, [0.0, 0.01, 0.02, 0.03, 0.04]):
        path = write(tmp_path, edited(lambda d, v=value: d.update(ocv_hysteresis_v=v)))
        cell = load_cell(path)
        np.testing.assert_array_equal(cell.ocv_hysteresis_v, value)
        assert to_dict(cell)["ocv_hysteresis_v"] == value
    assert load_cell(write(tmp_path, edited(lambda d: d.pop("ocv_hysteresis_v")))
                     ).ocv_hysteresis_v == 0.0


def test_slow_branch_is_optional_and_round_trips(tmp_path):
    assert make_cell().slow_branch is None and "slow_branch" not in to_dict(make_cell())
    cell = dataclasses.replace(make_cell(), slow_branch=SlowBranch(0.0045, 800.0))
    dump_cell(cell, tmp_path / "c.yaml")
    assert load_cell(tmp_path / "c.yaml").slow_branch == SlowBranch(0.0045, 800.0)


def test_dump_refuses_a_cell_that_would_not_load(tmp_path):
    cell = make_cell()
    bad = dataclasses.replace(cell, rpt_ohm=np.where(np.arange(len(cell.soc_axis)) == 1,
                                                     np.nan, cell.rpt_ohm))
    with pytest.raises(CellFileError, match=r"out\.yaml: key 'rpt_ohm\[1\]': not finite"):
        dump_cell(bad, tmp_path / "out.yaml")
    assert not (tmp_path / "out.yaml").exists()


def test_unreadable_and_non_yaml_files_name_the_file(tmp_path):
    with pytest.raises(CellFileError, match=r"nope\.yaml: no such file"):
        load_cell(tmp_path / "nope.yaml")
    path = tmp_path / "broken.yaml"
    path.write_text("soc_axis: [0, 1\n")
    with pytest.raises(CellFileError, match=r"broken\.yaml: not valid YAML"):
        load_cell(path)
    path.write_text("- 1\n- 2\n")
    with pytest.raises(CellFileError, match=r"broken\.yaml: key '<top level>': expected a"):
        load_cell(path)
