import dataclasses

import numpy as np
import pytest

from sim import profiles
from sim.cell import Branch, SimCell, SimCellError, load_params, simulate


@pytest.fixture(scope="module")
def params():
    return load_params()


def test_step_loop_equals_simulate(params):
    profile = profiles.concatenate([profiles.rest(5), profiles.constant(-16, 40, "d"),
                                    profiles.constant(8, 20, "c"), profiles.rest(30)])
    whole = simulate(profile, 0.5, params)
    cell = SimCell(params, 0.5)
    stepped = [cell.step(i, 0.0 if k == 0 else 0.1)
               for k, i in enumerate(profile.current_a)]
    np.testing.assert_allclose(stepped, whole.voltage_v, atol=1e-12)
    assert cell.soc == pytest.approx(whole.soc_true[-1], abs=1e-12)
    assert cell.up_v == pytest.approx(whole.up_true_v[-1], abs=1e-12)


def test_single_branch_step_response_is_exact():
    # one branch, no hysteresis, flat shape: analytic V = OCV + R0·I + R1·I·(1 − e^(−t/τ))
    base = load_params()
    p = dataclasses.replace(
        base, hysteresis_v=0.0, soc_shape=dict(low_gain=0, low_width=1, high_gain=0,
                                               high_width=1),
        ocv_v=np.linspace(3.3, 3.3 + 1e-6, len(base.soc_axis)),
        branches=(Branch(r_ohm=5e-3, tau_s=20.0),))
    profile = profiles.concatenate([profiles.constant(-8.0, 60, "d")])
    rec = simulate(profile, 0.5, p)
    t = profile.time_s
    expected_up = -8.0 * 5e-3 * (1 - np.exp(-t / 20.0))
    np.testing.assert_allclose(rec.up_true_v, expected_up, atol=1e-12)
    r0 = p.ohmic.r_ohm * p.ohmic.discharge_factor
    np.testing.assert_allclose(rec.voltage_v - rec.up_true_v, 3.3 - 8.0 * r0, atol=2e-6)


def test_long_run_sees_more_polarization_than_a_pulse(params):
    # the effect the DPR model exists for: Up/I after 30 s is well below Up/I after 1 h
    rec = simulate(profiles.build("cc", c_rate=-1.0, duration_s=3000), 0.9, params)
    r_30 = rec.up_true_v[300] / rec.current_a[300]
    r_3600 = rec.up_true_v[-1] / rec.current_a[-1]
    assert r_3600 > 1.6 * r_30


def test_resistance_depends_on_direction(params):
    dis = simulate(profiles.build("pulse", c_rate=-1, rest_before_s=0, rest_after_s=0),
                   0.5, params)
    chg = simulate(profiles.build("pulse", c_rate=1, rest_before_s=0, rest_after_s=0),
                   0.5, params)
    assert -dis.up_true_v[-1] > 1.05 * chg.up_true_v[-1]


def test_hysteresis_separates_charge_and_discharge_rest_voltage(params):
    after_charge = simulate(profiles.concatenate(
        [profiles.constant(4, 900, "c"), profiles.rest(7200)]), 0.375, params)
    after_discharge = simulate(profiles.concatenate(
        [profiles.constant(-4, 900, "d"), profiles.rest(7200)]), 0.625, params)
    gap = after_charge.voltage_v[-1] - after_discharge.voltage_v[-1]
    assert after_charge.soc_true[-1] == pytest.approx(after_discharge.soc_true[-1], abs=1e-4)
    assert 0.006 < gap < 0.011  # 2 × 5 mV minus what the slow branch has not yet shed


def test_soc_off_table_raises_and_names_time(params):
    with pytest.raises(SimCellError, match=r"outside \[0, 1\].*t = "):
        simulate(profiles.build("cc", c_rate=-1, duration_s=3600), 0.5, params)
    cell = SimCell(params, 0.001)
    with pytest.raises(SimCellError):
        cell.step(-8.0, 10.0)
    assert cell.soc == 0.001  # state unchanged


def test_load_params_names_file_and_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\n")
    with pytest.raises(SimCellError, match=r"bad\.yaml: missing key 'capacity_ah'"):
        load_params(path)
