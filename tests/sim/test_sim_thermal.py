"""The simulated cell's thermal model: energy balance (steady state at ambient + Q/hA, back
to ambient at rest), Arrhenius resistances, the pack's temperatures and bms-sim's
temperature frames and options."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.can.temperature import (
    CELL_TEMPERATURE,
    PACK_TEMPERATURE,
    THERMAL_TRUTH,
    TemperatureCodec,
)
from sim import node as sim_node
from sim import pack as sim_pack
from sim.cell import load_params, resistance_ohm, simulate
from sim.pack import PackRecording
from sim.profiles import Profile
from sim.thermal import ThermalParams, arrhenius, simulate_thermal

DT_S = 0.1


def constant(current_a: float, duration_s: float, rest_s: float = 0.0) -> Profile:
    n, m = round(duration_s / DT_S), round(rest_s / DT_S)
    current = np.concatenate((np.full(n, current_a), np.zeros(m)))
    time_s = DT_S * np.arange(n + m)
    return Profile(time_s, current, np.full(n + m, "test", dtype=object))


def total_resistance_ohm(params, soc: float, current_a: float, temperature_c: float,
                         thermal: ThermalParams) -> float:
    """R0 + Σ R_i of the cell laws at this SOC, current and temperature."""
    soc_a, i_a = np.array([soc]), np.array([current_a])
    r0 = float(resistance_ohm(params, params.ohmic, soc_a, i_a)[0])
    rb = sum(float(resistance_ohm(params, b, soc_a, i_a)[0]) for b in params.branches)
    return (r0 * float(arrhenius(temperature_c, thermal.ohmic_activation_j_per_mol, 25.0))
            + rb * float(arrhenius(temperature_c, thermal.branch_activation_j_per_mol, 25.0)))


def test_arrhenius_is_one_at_the_reference_and_grows_in_the_cold():
    t = ThermalParams()
    assert float(arrhenius(25.0, t.branch_activation_j_per_mol, 25.0)) == 1.0
    cold = 0.0
    ohmic, branch = t.ohmic_activation_j_per_mol, t.branch_activation_j_per_mol
    assert float(arrhenius(cold, ohmic, 25.0)) == pytest.approx(1.88, abs=0.01)
    assert float(arrhenius(cold, branch, 25.0)) == pytest.approx(3.64, abs=0.01)
    assert float(arrhenius(45.0, t.branch_activation_j_per_mol, 25.0)) < 1.0


def test_steady_state_is_ambient_plus_heat_over_ha():
    # a light cell (C_th 2 J/K, hA 0.02 W/K: 100 s) under 2 A discharge for 5 h of the
    # slowest branch (800 s): T follows ambient + I²·R(T)/hA
    thermal = ThermalParams(heat_capacity_j_per_k=2.0, cooling_w_per_k=0.02)
    params = load_params()
    ambient = 5.0
    rec, temp = simulate_thermal(constant(-2.0, 8000.0), 0.8, params, ambient, thermal)
    soc_end = float(rec.soc_true[-1])
    t_end = float(temp[-1])
    heat_w = 2.0 ** 2 * total_resistance_ohm(params, soc_end, -2.0, t_end, thermal)
    want = ambient + heat_w / thermal.cooling_w_per_k
    assert t_end - ambient > 1.0  # it warmed measurably
    assert t_end == pytest.approx(want, rel=0.01 * (want - ambient) / want)


def test_it_cools_back_to_ambient_at_rest_and_never_below():
    thermal = ThermalParams()  # 270 J/K, 0.102 W/K: 44 min
    _, temp = simulate_thermal(constant(-16.0, 900.0, rest_s=40000.0), 0.9, load_params(),
                                 -10.0, thermal)
    peak = float(temp.max())
    assert peak > -10.0 + 3.0
    assert abs(float(temp[-1]) + 10.0) < 1e-3 * (peak + 10.0)
    assert float(temp.min()) >= -10.0 - 1e-12
    top = int(np.argmax(temp))
    assert top >= 9000  # the relaxing polarization still heats for a while at rest
    assert np.all(np.diff(temp[top:]) <= 1e-12)  # then monotone cooling


def test_cold_resistance_drops_the_voltage_more_and_25_c_without_heating_is_the_plain_cell():
    params = load_params()
    profile = constant(-8.0, 60.0)
    plain = simulate(profile, 0.5, params)
    no_heat = ThermalParams(heat_capacity_j_per_k=1e12)  # held at ambient
    same, temp = simulate_thermal(profile, 0.5, params, 25.0, no_heat)
    np.testing.assert_allclose(same.voltage_v, plain.voltage_v, rtol=0, atol=1e-12)
    assert np.all(np.abs(temp - 25.0) < 1e-9)  # 1e12 J/K: heat moves it by ~1e-10 K
    cold, _ = simulate_thermal(profile, 0.5, params, 0.0, no_heat)
    ocv = 3.311  # the table at 50 %
    drop_cold, drop_warm = ocv - cold.voltage_v[-1], ocv - plain.voltage_v[-1]
    assert 1.8 < drop_cold / drop_warm < 3.7  # between the ohmic and the branch factor


def test_a_pack_without_ambient_is_unchanged_and_with_one_spreads_its_temperatures():
    cells = sim_pack.draw_cells(8, 0.7, seed=3)
    base = sim_pack.simulate_pack("udds", cells, seed=3, samples=2000)
    assert base.temperature_c is None and base.temperature_true_c is None
    warm = sim_pack.simulate_pack("udds", cells, seed=3, samples=2000, ambient_c=0.0)
    true = warm.temperature_true_c
    assert true is not None and warm.temperature_c is not None and true.shape == (2000, 8)
    np.testing.assert_allclose(true[0], cells.ambient_offset_k, atol=1e-9)  # soaked
    assert np.all(np.abs(cells.ambient_offset_k) <= 2.0) and np.ptp(cells.ambient_offset_k) > 1.0
    assert np.all(true[-1] > true[0])  # self-heating
    assert np.all(np.abs(warm.temperature_c - true) <= 0.5 + 0.05 + 1e-9)
    assert np.all(warm.voltage_v[-1] < base.voltage_v[-1] + 0.01)  # cold: more drop
    assert np.array_equal(base.soc_true, warm.soc_true)  # charge does not depend on it


class NoBus:
    def send(self, *_):
        raise AssertionError("no bus here")


def thermal_node(fault: str | None = None):
    cells = sim_pack.draw_cells(6, 0.7, seed=1)
    rec: PackRecording = sim_pack.simulate_pack("udds", cells, seed=1, samples=40, ambient_c=0.0)
    node = sim_node.SeriesPackNode(NoBus(), sim_node.PackCodec(6), rec,
                                   8.0 * cells.capacity_factor)
    node.temperature_codec = codec = TemperatureCodec(6)
    node.sensor_fault = None if fault is None else sim_node.parse_sensor_fault(fault, 6)
    return node, codec, rec


def names(codec: TemperatureCodec, frames) -> list[str]:
    return [codec.decode(f)[0] for f in frames if f.arbitration_id in (
        codec.frame_id(PACK_TEMPERATURE), codec.frame_id(CELL_TEMPERATURE),
        codec.frame_id(THERMAL_TRUTH))]


def test_each_sample_carries_pack_and_cell_temperatures_and_the_truth():
    node, codec, rec = thermal_node()
    frames = node.frames(7)
    assert names(codec, frames) == [PACK_TEMPERATURE, CELL_TEMPERATURE, CELL_TEMPERATURE,
                                    THERMAL_TRUTH, THERMAL_TRUTH]
    t = [f for f in frames if f.arbitration_id == codec.frame_id(CELL_TEMPERATURE)]
    got = np.concatenate([codec.decode_cell_temperatures(f).values for f in t])
    np.testing.assert_allclose(got, rec.temperature_c[7], atol=0.051)
    pack_t = codec.decode_pack_temperature(frames[[f.arbitration_id for f in frames].index(
        codec.frame_id(PACK_TEMPERATURE))])
    assert pack_t.counter == 7 and pack_t.sensors == 6 and pack_t.ambient_c == pytest.approx(0.0)


def test_sensor_faults_read_minus_40_or_stop_the_group_from_their_time():
    node, codec, _ = thermal_node("5:open:2.0")
    before, after = node.frames(19), node.frames(20)  # t = 1.9 s, 2.0 s
    groups = [codec.decode_cell_temperatures(f) for f in after
              if f.arbitration_id == codec.frame_id(CELL_TEMPERATURE)]
    assert groups[1].values[0] == pytest.approx(-40.0)
    assert all(codec.decode_cell_temperatures(f).values[0] > -5.0 for f in before
               if f.arbitration_id == codec.frame_id(CELL_TEMPERATURE))
    node, codec, _ = thermal_node("2:stop:2.0")
    assert names(codec, node.frames(19)).count(CELL_TEMPERATURE) == 2
    after = [codec.decode_cell_temperatures(f) for f in node.frames(20)
             if f.arbitration_id == codec.frame_id(CELL_TEMPERATURE)]
    assert [g.first for g in after] == [4]  # cells 1-4's frame stopped


@pytest.mark.parametrize(("argv", "message"), [
    (["--ambient-c", "0"], "--ambient-c needs --cells"),
    (["--cells", "4", "--ambient-c", "-45"], "--ambient-c must be in -30..60"),
    (["--cells", "4", "--ambient-c", "0", "--sensor-fault", "9:open:1"], "cell must be in 1..4"),
    (["--cells", "4", "--ambient-c", "0", "--sensor-fault", "2:melt:1"], "KIND must be one of"),
    (["--cells", "4", "--sensor-fault", "2:open:1"], "--sensor-fault needs --ambient-c"),
])
def test_bad_thermal_options_are_one_line_and_exit_2(argv, message, capsys):
    assert sim_node.main(["--interface", "virtual", "--channel", "t", *argv]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and message in errors[0]
