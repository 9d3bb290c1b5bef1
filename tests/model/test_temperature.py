"""Cell files over temperature: the axis, its interpolation and extrapolation, validation,
and the filter on a temperature axis (against the plain cell at that temperature)."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from model_cells import make_cell

from bms_node.estimation import load_config, make_estimator
from bms_node.estimation.kernel import PackEstimator
from bms_node.model import CellFileError, dump_cell, load_cell, to_dict
from bms_node.model.temperature import EXTRAPOLATE_K, KELVIN, TemperatureAxis, cell_at

REPO = Path(__file__).resolve().parents[2]


def axis(**overrides) -> TemperatureAxis:
    fields = dict(axis_c=np.array([0.0, 25.0, 45.0]), reference_c=25.0,
                  rb_factor=np.array([2.2, 1.0, 0.45]), rp_factor=np.array([3.0, 1.0, 0.4]),
                  tau_factor=np.array([1.3, 1.0, 0.9]),
                  rpc_factor=np.array([[5.0, 2.5, 4.0, 3.0], [1.0] * 4, [0.3, 0.5, 0.4, 0.6]]))
    fields.update(overrides)
    return TemperatureAxis(**fields)


def test_the_shipped_cell_file_has_no_axis_and_writes_none():
    cell = load_cell(REPO / "config" / "cells" / "lfp-8ah.yaml")
    assert cell.temperature is None
    assert "temperature" not in to_dict(cell)


def test_factors_are_exact_at_the_points_and_monotone_between():
    a = axis()
    f = a.factors(np.array([0.0, 25.0, 45.0]))
    np.testing.assert_allclose(f[0], [2.2, 1.0, 0.45], rtol=1e-6)
    np.testing.assert_allclose(f[1], [3.0, 1.0, 0.4], rtol=1e-6)
    np.testing.assert_allclose(f[2], np.array([1.3, 1.0, 0.9]) / [3.0, 1.0, 0.4], rtol=1e-6)
    t = np.linspace(0.0, 45.0, 451)
    g = a.factors(t)
    assert np.all(np.diff(g[0]) < 0) and np.all(np.diff(g[1]) < 0)


def test_two_points_follow_the_arrhenius_line_and_extrapolate_it_then_hold():
    ea_over_r = 4000.0  # K
    temps = np.array([10.0, 40.0])
    factor = np.exp(ea_over_r * (1 / (temps + KELVIN) - 1 / (40.0 + KELVIN)))
    a = axis(axis_c=temps, reference_c=40.0, rb_factor=factor, rp_factor=factor,
             tau_factor=np.ones(2), rpc_factor=np.ones((2, 4)))
    probe = np.array([-10.0, 0.0, 25.0, 55.0])
    want = np.exp(ea_over_r * (1 / (probe + KELVIN) - 1 / (40.0 + KELVIN)))
    np.testing.assert_allclose(a.factors(probe)[0], want, rtol=1e-4)
    far = a.factors(np.array([temps[0] - EXTRAPOLATE_K - 20.0, temps[0] - EXTRAPOLATE_K]))
    np.testing.assert_allclose(far[0, 0], far[0, 1], rtol=1e-6)
    assert a.factors_at(25.0)[0] == pytest.approx(float(a.factors(np.array([25.0]))[0, 0]))


def test_axis_round_trips_and_cell_at_scales_the_tables(tmp_path):
    cell = make_cell(temperature=axis())
    dump_cell(cell, tmp_path / "t.yaml")
    back = load_cell(tmp_path / "t.yaml")
    assert to_dict(back) == to_dict(cell)
    cold = cell_at(back, 0.0)
    assert cold.temperature is None
    np.testing.assert_allclose(cold.rb_ohm, cell.rb_ohm * 2.2, rtol=1e-6)
    np.testing.assert_allclose(cold.rpc_ohm, cell.rpc_ohm * np.array([[5.0], [2.5], [4.0],
                                                                       [3.0]]), rtol=1e-6)
    np.testing.assert_allclose(cold.rpt_ohm, cell.rpt_ohm * 3.0, rtol=1e-6)
    np.testing.assert_allclose(cold.rpt_ohm * cold.cp_f, cell.rpt_ohm * cell.cp_f * 1.3,
                               rtol=1e-6)


def bad(tmp_path, edit) -> Path:
    data = copy.deepcopy(to_dict(make_cell(temperature=axis())))
    edit(data["temperature"])
    path = tmp_path / "bad-thermal.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


CASES = [
    (lambda t: t.update(axis_c=[0.0, 45.0, 25.0]), "'temperature.axis_c': axis not strictly"),
    (lambda t: t.update(axis_c=[25.0], rb_factor=[1.0], rp_factor=[1.0], tau_factor=[1.0],
                        rpc_factor=[[1.0] * 4]),
     "'temperature.axis_c': needs at least 2"),
    (lambda t: t.update(reference_c=20.0), "'temperature.reference_c': 20.0 is not a point"),
    (lambda t: t.update(rb_factor=[2.0, 1.1, 0.5]), "'temperature.rb_factor': must be 1"),
    (lambda t: t.update(rp_factor=[2.0, 1.0]), "'temperature.rp_factor': expected 3"),
    (lambda t: t.update(tau_factor=[0.0, 1.0, 1.0]), "'temperature.tau_factor[0]': zero"),
    (lambda t: t.update(axis_c=[-80.0, 25.0, 45.0]), "'temperature.axis_c': outside"),
    (lambda t: t.pop("rp_factor"), "'temperature.rp_factor': missing"),
    (lambda t: t["rpc_factor"][1].__setitem__(0, 1.5), "'temperature.rpc_factor': must be 1"),
    (lambda t: t["rpc_factor"][0].pop(), "'temperature.rpc_factor[0]': expected 4"),
    (lambda t: t.update(bias_std_v=[[[0.01]], [[0.01]], [[0.01]]]), "needs a model_error"),
]


@pytest.mark.parametrize(("edit", "message"), CASES)
def test_a_bad_axis_is_one_error_naming_file_and_key(tmp_path, edit, message):
    path = bad(tmp_path, edit)
    with pytest.raises(CellFileError) as info:
        load_cell(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_evaluate_refuses_a_non_monotone_axis_in_one_line(tmp_path):
    path = bad(tmp_path, lambda t: t.update(axis_c=[0.0, 45.0, 25.0]))
    csv = tmp_path / "rec.csv"
    csv.write_text("time_s,current_a,voltage_v,soc_true,temperature_c\n"
                   + "".join(f"{k * 0.1:.1f},-1.0,3.3,0.5,5.0\n" for k in range(50)))
    done = subprocess.run([str(Path(sys.executable).with_name("bms-node")), "evaluate",
                           "--cell", str(path), str(csv)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "temperature.axis_c" in lines[0] and str(path) in lines[0]


def run_filter(cell, temperature_c, particles: bool, steps: int = 400):
    config = "ekpf-dpr" if particles else "ekf-dpr"
    rng = np.random.default_rng(3)
    current = np.where(np.arange(steps) % 100 < 50, -16.0, 4.0) + rng.normal(0, 0.1, steps)
    est = make_estimator(config, cell, soc0=0.6, seed=1)
    out = []
    for k in range(steps):
        v = 3.3 + 0.01 * current[k] * 0.01
        e = est.step(float(current[k]), v, 1.0, temperature_c)
        out.append((e.soc, e.soc_std, e.up_v))
    return np.array(out)


@pytest.mark.parametrize("particles", [False, True])
def test_factors_of_one_run_the_filter_bit_for_bit(particles):
    plain = make_cell()
    ones = np.ones(3)
    flat = make_cell(temperature=axis(rb_factor=ones, rp_factor=ones, tau_factor=ones,
                                      rpc_factor=np.ones((3, 4))))
    np.testing.assert_array_equal(run_filter(plain, None, particles),
                                  run_filter(flat, 3.0, particles))


@pytest.mark.parametrize("particles", [False, True])
def test_the_filter_at_a_temperature_is_the_plain_cell_there(particles):
    cell = make_cell(temperature=axis())
    for temperature in (-5.0, 12.0, 45.0):
        np.testing.assert_allclose(run_filter(cell, temperature, particles),
                                   run_filter(cell_at(cell, temperature), None, particles),
                                   rtol=1e-7, atol=1e-10)


def test_a_pack_takes_each_cells_temperature():
    cell = make_cell(temperature=axis())
    config = load_config("ekf-dpr")
    temps = np.array([0.0, 25.0, 40.0])
    pack = PackEstimator(config, cell, 3, soc0=0.6)
    singles = [make_estimator(config, cell_at(cell, t), soc0=0.6) for t in temps]
    for k in range(200):
        current = -16.0 if k % 60 < 30 else 4.0
        volts = np.array([3.28, 3.29, 3.30])
        e = pack.step(current, volts, 1.0, temps)
        for c, single in enumerate(singles):
            s = single.step(current, float(volts[c]), 1.0)
            assert e.soc[c] == pytest.approx(s.soc, rel=1e-9, abs=1e-12)
            assert e.rp_ohm[c] == pytest.approx(s.rp_ohm, rel=1e-9)
    with pytest.raises(ValueError, match="temperatures_c"):
        pack.step(-1.0, np.full(3, 3.3), 1.0, [0.0, np.nan, 1.0])


def test_evaluate_temperature_flag_runs_the_axis_at_that_temperature(tmp_path):
    import json

    from bms_node.model import coulomb_count, simulate_voltage_given_soc
    from bms_node.recording import Recording, write_csv

    cell = make_cell(temperature=axis())
    cold = cell_at(cell, 0.0)
    t = np.arange(0.0, 600.0, 1.0)
    current = np.where((t // 60) % 2 == 0, -8.0, 2.0)
    soc = coulomb_count(cold, t, current, 0.7)
    volts = simulate_voltage_given_soc(cold, t, current, soc, "thevenin").voltage_v
    csv = tmp_path / "cold.csv"
    write_csv(Recording(t, current, volts, soc), csv)
    dump_cell(cell, tmp_path / "axis.yaml")
    dump_cell(cold, tmp_path / "cold.yaml")
    exe = str(Path(sys.executable).with_name("bms-node"))

    def final_soc(*extra: str) -> float:
        done = subprocess.run([exe, "evaluate", "--config", "ekf-dpr", "--json", str(csv),
                               *extra], capture_output=True, text=True, timeout=300, check=True)
        return json.loads(done.stdout)["results"][0]["final_soc"]

    with_flag = final_soc("--cell", str(tmp_path / "axis.yaml"), "--temperature-c", "0")
    plain = final_soc("--cell", str(tmp_path / "cold.yaml"))
    blind = final_soc("--cell", str(tmp_path / "axis.yaml"))
    assert with_flag == pytest.approx(plain, abs=1e-6)
    assert abs(blind - plain) > 1e-4  # the reference temperature's parameters differ
