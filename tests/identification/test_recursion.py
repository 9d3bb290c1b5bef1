import numpy as np

from bms_node.identification.openloop import dpr_voltage
from bms_node.identification.recursion import heun_rc, linear_recursion
from bms_node.model import load_cell, simulate_voltage_given_soc, wp_series
from sim import profiles


def test_linear_recursion_matches_loop():
    rng = np.random.default_rng(1)
    log_a = -rng.uniform(0, 3, 5000)  # large decays: forces many blocks
    log_a[100:200] = 0.0
    b = rng.normal(size=5000)
    x, expected = 0.7, []
    for la, bb in zip(log_a, b, strict=True):
        x = np.exp(la) * x + bb
        expected.append(x)
    np.testing.assert_allclose(linear_recursion(log_a, b, 0.7), expected, rtol=1e-10,
                               atol=1e-12)


def test_heun_rc_steady_state_is_rp_times_i():
    t = np.arange(20000) * 0.1
    up = heun_rc(t, np.full(len(t), -8.0), 4e-3, 5000.0)
    assert up[-1] == np.float64(-8.0 * 4e-3) or abs(up[-1] + 8.0 * 4e-3) < 1e-9


def test_open_loop_equals_the_model_simulation():
    cell = load_cell("config/cells/lfp-8ah.yaml")
    p = profiles.build("validation", cycles=1)
    soc = 0.1 + np.cumsum(p.current_a) * 0.1 / cell.capacity_c
    for model in ("dpr", "thevenin"):
        reference = simulate_voltage_given_soc(cell, p.time_s, p.current_a, soc, model)
        wp = wp_series(cell, p.time_s, p.current_a) if model == "dpr" else 0.0
        voltage, up = dpr_voltage(cell, p.time_s, p.current_a, soc, wp)
        np.testing.assert_allclose(up, reference.up_v, atol=1e-10)
        np.testing.assert_allclose(voltage, reference.voltage_v, atol=1e-10)
