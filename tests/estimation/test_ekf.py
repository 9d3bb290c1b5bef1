"""The batched EKF against a textbook linear Kalman filter on a linear cell."""

from __future__ import annotations

import dataclasses

import numpy as np
from estimation_data import make_cell

from bms_node.estimation import gaussian, load_config, make_estimator
from bms_node.estimation.gaussian import ROWS


def linear_cell():
    """OCV linear in SOC and constant resistances: the model is linear (Thevenin)."""
    n = 2
    return make_cell(
        soc_axis=np.array([0.0, 1.0]), ocv_v=np.array([3.0, 3.6]),
        rb_ohm=np.full(n, 0.01), rpt_ohm=np.full(n, 0.005), cp_f=np.full(n, 3000.0),
        rpc_ohm=np.full((4, n), 0.008))


def linear_config():
    cfg = load_config("ekf-thevenin")
    return dataclasses.replace(cfg, soc_var_per_as=0.0, current_ohm=0.0, transient_ohm=0.0,
                               gate_sigma=0.0, bias_std_v=0.004, bias_tau_s=200.0,
                               bias_adapt_tau_s=0.0, bias_step_ohm=0.0, bias_floor_std_v=0.0,
                               bias_soc_length=0.02, ohmic=None)


def kalman_reference(cell, cfg, soc0, current, voltage, dt):
    """Linear KF in matrix form: x = [SOC, Up, b], Heun transition, affine output."""
    q_c, rb, rp, cp = cell.capacity_c, 0.01, 0.005, 3000.0
    slope, ocv0 = 0.6, 3.0
    a, b_up = dt / (cp * rp), dt / cp
    h = np.array([slope, 1.0, 1.0])
    r = cfg.voltage_std_v**2
    x = np.array([soc0, cfg.up0_v, 0.0])
    p = np.diag([cfg.soc0_std**2, cfg.up0_std_v**2, cfg.bias0_std_v**2])
    out = []
    previous = current[0]
    for i, y in zip(current, voltage, strict=True):
        throughput = abs(previous + i) / 2 * dt / q_c
        beta = np.exp(-dt / cfg.bias_tau_s - throughput / cfg.bias_soc_length)
        phi = np.diag([1.0, 1.0 - a + a * a / 2, beta])
        q = np.diag([cfg.soc_var_per_s * dt, cfg.up_var_v2_per_s * dt,
                     cfg.bias_std_v**2 * (1 - beta**2)])
        u = np.array([dt * (previous + i) / (2 * q_c),
                      0.5 * b_up * (previous + i) - 0.5 * a * b_up * previous, 0.0])
        x = phi @ x + u
        p = phi @ p @ phi.T + q
        s = h @ p @ h + r
        k = p @ h / s
        x = x + k * (y - (ocv0 + h @ x + rb * i))
        m = np.eye(3) - np.outer(k, h)
        p = m @ p @ m.T + r * np.outer(k, k)
        out.append((x.copy(), p.copy()))
        previous = i
    return out


def test_ekf_equals_linear_kalman_filter():
    cell, cfg = linear_cell(), linear_config()
    rng = np.random.default_rng(0)
    n, dt = 3000, 0.1
    current = np.repeat(rng.uniform(-16, 16, n // 50), 50)
    voltage = 3.0 + 0.6 * 0.5 + rng.normal(0, 0.02, n)
    est = make_estimator(cfg, cell, soc0=0.45)
    reference = kalman_reference(cell, cfg, 0.45, current, voltage, dt)
    for k in range(n):
        est.step(current[k], voltage[k], dt)
        state = np.array(est.snapshot()["state"])[:, 0]
        x, p = reference[k]
        assert state.shape == (ROWS,)
        np.testing.assert_allclose(state[:3], x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(state[3:], p[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]],
                                   rtol=1e-9, atol=1e-15)


def test_ekpf_with_one_particle_and_no_sampling_is_the_ekf():
    cell = make_cell()
    ekf_cfg = load_config("ekf-dpr")
    ekpf_cfg = load_config("ekpf-dpr")
    particles = dataclasses.replace(ekpf_cfg.particles, count=1, resample_threshold=0.0)
    cfg = dataclasses.replace(ekf_cfg, filter="ekpf", particles=particles)
    ekf, ekpf = make_estimator(ekf_cfg, cell, 0.3), make_estimator(cfg, cell, 0.3)
    rng = np.random.default_rng(2)
    for _ in range(800):
        i, v = float(rng.uniform(-16, 16)), float(rng.uniform(3.1, 3.4))
        assert ekf.step(i, v, 0.1) == ekpf.step(i, v, 0.1)


def test_filter_time_update_is_the_models_improved_euler_step():
    from bms_node.estimation import gaussian
    from bms_node.model import dpr

    cell = make_cell()
    tables = gaussian.ModelTables(cell, "dpr")
    rng = np.random.default_rng(3)
    state = np.zeros((ROWS, 50))
    state[0], state[1] = rng.uniform(0.05, 0.95, 50), rng.normal(0, 0.05, 50)
    state[3], state[6] = 1e-4, 1e-4
    soc, up = state[0].copy(), state[1].copy()
    gaussian.time_update(state, tables, -12.0, 5.0, 0.1, 0.4, 0.0, 0.0, 1.0, 0.0)
    soc_ref, up_ref = dpr.step(cell, soc, up, -12.0, 5.0, 0.1, 0.4)
    np.testing.assert_allclose(state[0], soc_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(state[1], up_ref, rtol=0, atol=1e-15)


def test_quadrature_update_is_the_kalman_update_for_a_linear_output():
    cell = linear_cell()  # output linear in SOC (slope 0.6 V)
    tables = gaussian.ModelTables(cell, "thevenin")
    rng = np.random.default_rng(4)
    state = np.zeros((ROWS, 20))  # priors well inside [0, 1]: no truncation
    state[0], state[1], state[2] = rng.uniform(0.4, 0.6, 20), rng.normal(0, 0.02, 20), 0.01
    state[3], state[4], state[5] = 0.03**2, 2e-5, -1e-5
    state[6], state[7], state[8] = 0.02**2, 1e-5, 0.01**2
    kalman, quadrature = state.copy(), state.copy()
    out_k = gaussian.measurement_update(kalman, tables, 2.0, 3.33, 1e-4)
    out_q = gaussian.quadrature_update(quadrature, tables, 2.0, 3.33, 1e-4, points=256)
    np.testing.assert_allclose(quadrature[:3], kalman[:3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(quadrature[3:], kalman[3:], rtol=1e-4, atol=1e-12)
    for a, b in zip(out_q, out_k, strict=True):  # predicted, innovation, S, R used
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


def test_quadrature_update_stays_wide_on_a_flat_ocv_and_inside_zero_one():
    cell = make_cell()  # OCV steep below 10 %, flat above
    tables = gaussian.ModelTables(cell, "dpr")
    state = np.zeros((ROWS, 1))
    state[0], state[3], state[6], state[8] = 0.9, 0.3**2, 0.02**2, 0.03**2
    plateau = float(np.interp(0.5, cell.soc_axis, cell.ocv_v))
    gaussian.quadrature_update(state, tables, 0.0, plateau, 0.01**2)
    assert 0.0 <= state[0, 0] <= 1.0
    assert np.sqrt(state[3, 0]) > 0.1  # the plateau voltage does not pin SOC
    state[0], state[3] = 0.9, 0.3**2
    steep = float(np.interp(0.05, cell.soc_axis, cell.ocv_v))
    gaussian.quadrature_update(state, tables, 0.0, steep, 0.01**2)
    assert abs(state[0, 0] - 0.05) < 0.02 and np.sqrt(state[3, 0]) < 0.03


def test_far_off_start_is_corrected_by_the_quadrature_update():
    cell = make_cell()  # OCV steep below 10 %, flat above
    cfg = load_config("ekf-dpr")
    voltage = float(np.interp(0.05, cell.soc_axis, cell.ocv_v))  # at rest, SOC 5 %
    one_tangent = make_estimator(dataclasses.replace(cfg, split_soc_step=1.0), cell, 0.5)
    split = make_estimator(dataclasses.replace(cfg, quadrature_soc_std=0.05), cell, 0.5)
    e1, e2 = one_tangent.step(0.0, voltage, 0.1), split.step(0.0, voltage, 0.1)
    assert abs(e2.soc - 0.05) < 0.01
    assert abs(e2.soc - 0.05) < abs(e1.soc - 0.05) / 3


def test_filter_rp_row_equals_model_lookup():
    from bms_node.estimation import gaussian
    from bms_node.model import lookup

    cell = make_cell()
    tables = gaussian.ModelTables(cell, "dpr")
    for current in (-40.0, -16.0, -9.5, -4.0, -1.0, 0.0, 0.5, 4.0, 7.0, 16.0, 30.0):
        expected = 0.3 * lookup.rpc_row(cell, current) + 0.7 * cell.rpt_ohm
        np.testing.assert_allclose(tables.rp_row(current, 0.3), expected, rtol=1e-12)
