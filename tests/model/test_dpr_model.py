"""Model equations: Euler/Heun order against the analytic RC step, batching, output."""

from __future__ import annotations

import numpy as np
from model_cells import make_cell

from bms_node.model import dpr, lookup, simulate_voltage

R_OHM, C_F, I_A = 0.005, 2000.0, -8.0  # tau = 10 s


def flat_cell():
    n = 5
    return make_cell(rpt_ohm=np.full(n, R_OHM), cp_f=np.full(n, C_F))


def final_error(method: str, dt_s: float, t_end_s: float = 20.0) -> float:
    cell = flat_cell()
    soc, up = np.array([0.5]), np.array([0.0])
    for _ in range(round(t_end_s / dt_s)):
        soc, up = dpr.step(cell, soc, up, I_A, I_A, dt_s, wp=0.0, method=method)
    exact = I_A * R_OHM * (1.0 - np.exp(-t_end_s / (R_OHM * C_F)))
    return abs(float(up[0]) - exact)


def test_explicit_euler_is_first_order():
    errors = [final_error("euler", dt) for dt in (1.0, 0.5, 0.25, 0.125)]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 1.8) & (ratios < 2.2)), ratios


def test_improved_euler_is_second_order_and_beats_euler():
    errors = [final_error("heun", dt) for dt in (1.0, 0.5, 0.25, 0.125)]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 3.6) & (ratios < 4.4)), ratios
    assert final_error("heun", 0.1) < final_error("euler", 0.1) / 50


def test_heun_matches_matrix_form_of_eqs_8_to_10(cell):
    soc, up = np.array([0.3, 0.7]), np.array([-0.01, 0.02])
    i0, i1, dt = -5.0, 7.0, 0.1
    rp = dpr.polarization_resistance(cell, soc, i0, wp=np.array([0.2, 0.9]))
    cp = lookup.cp(cell, soc)
    got_soc, got_up = dpr.heun_step(cell, soc, up, i0, i1, dt, rp, cp)
    for n in range(2):
        a = dt / (cp[n] * rp[n])
        A = np.array([[1, 0], [0, 1 - a]])
        F = np.array([[1, 0], [0, 1 - a * (1 - a)]])
        B = np.array([dt / cell.capacity_c, dt / cp[n]])
        G = np.array([0, dt**2 / (cp[n] ** 2 * rp[n])])
        x = np.array([soc[n], up[n]])
        expected = 0.5 * ((A @ x + B * i0) + (F @ x + B * i1 - G * i0))
        np.testing.assert_allclose([got_soc[n], got_up[n]], expected, rtol=0, atol=1e-15)


def test_batch_equals_one_by_one(cell):
    soc, up, wp = np.linspace(0.05, 0.95, 7), np.linspace(-0.03, 0.03, 7), np.linspace(0, 1, 7)
    batch = dpr.step(cell, soc, up, -3.0, -4.0, 0.1, wp)
    for n in range(7):
        one = dpr.step(cell, soc[n:n + 1], up[n:n + 1], -3.0, -4.0, 0.1, wp[n:n + 1])
        assert batch[0][n] == one[0][0] and batch[1][n] == one[1][0]


def test_rp_is_weighted_mix_of_eq_4(cell):
    soc = np.array([0.5])
    rpt, rpc = lookup.rpt(cell, soc), lookup.rpc(cell, soc, -4.0)
    for wp in (0.0, 0.25, 1.0):
        got = dpr.polarization_resistance(cell, soc, -4.0, wp)
        np.testing.assert_allclose(got, wp * rpc + (1 - wp) * rpt)


def test_output_voltage_sign_convention(cell):
    # Charge (I > 0) raises the terminal voltage above OCV + Up.
    assert dpr.output_voltage(cell, 0.5, 0.0, 8.0) > lookup.ocv(cell, 0.5)
    np.testing.assert_allclose(dpr.output_voltage(cell, 0.5, 0.01, -8.0),
                               3.3 - 8.0 * 0.0095 + 0.01)


def test_open_loop_simulation_settles_at_rpc_under_constant_current(cell):
    t = np.arange(0, 4000, 0.1)
    current = np.full(len(t), -8.0)
    dpr_run = simulate_voltage(cell, t, current, soc0=0.9, model="dpr")
    thev_run = simulate_voltage(cell, t, current, soc0=0.9, model="thevenin")
    assert dpr_run.wp[-1] == 1.0 and np.all(thev_run.wp == 0)
    soc_end = dpr_run.soc[-1]
    np.testing.assert_allclose(soc_end, 0.9 - 8.0 * (t[-1] - t[0]) / 28800.0)
    np.testing.assert_allclose(dpr_run.up_v[-1], -8.0 * lookup.rpc(cell, soc_end, -8.0),
                               rtol=1e-3)
    np.testing.assert_allclose(thev_run.up_v[-1], -8.0 * lookup.rpt(cell, soc_end), rtol=1e-3)
