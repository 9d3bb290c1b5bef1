"""State of power (bms_node.estimation.power): the limits' maths on the shipped cell file,
checked against the DPR model stepped independently, and the kernel's accessor."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bms_node import resources
from bms_node.estimation import power
from bms_node.estimation.config import EstimatorConfigError, config_from_dict, load_config
from bms_node.estimation.kernel import PackEstimator
from bms_node.model import dpr, lookup, slow
from bms_node.model.cell import load_cell
from bms_node.model.params import CellParams

WIDE_A = 300.0  # a cap no voltage limit allows: the voltage limits bind


@pytest.fixture(scope="module")
def cell() -> CellParams:
    return load_cell(resources.cell_path("lfp-8ah"))


def view(cell: CellParams, soc: np.ndarray | float, soc_std: float = 0.01,
         up_v: float = 0.0, up_std_v: float = 0.002, wp: float = 0.0) -> power.FilterView:
    """A filter state of C = len(soc) cells with the cell file's own factors."""
    soc = np.atleast_1d(np.asarray(soc, dtype=float))
    c = soc.size
    return power.FilterView(
        soc=soc, soc_std=np.full(c, soc_std), up_v=np.full(c, up_v),
        up_std_v=np.full(c, up_std_v), soc_up_cov=np.zeros(c),
        capacity_ah=np.full(c, cell.capacity_ah), rb_factor=np.ones(c), rp_factor=np.ones(c),
        slow_v=np.zeros(c), effective_current_c=np.zeros(c), wp=wp, fast_std_v=0.01,
        model_std_v=0.04)


def flat_impedance(cell: CellParams) -> CellParams:
    """The cell with each impedance table at its mean over SOC and no model-error table."""
    def flat(table: np.ndarray) -> np.ndarray:
        return np.broadcast_to(table.mean(axis=-1, keepdims=True), table.shape).copy()

    return replace(cell, rb_ohm=flat(cell.rb_ohm), rpt_ohm=flat(cell.rpt_ohm),
                   cp_f=flat(cell.cp_f), rpc_ohm=flat(cell.rpc_ohm), model_error=None)


def test_limits_monotone_in_soc(cell: CellParams) -> None:
    """With impedance independent of SOC the OCV alone orders the limits: a fuller cell
    takes less charge and gives more discharge current. (On the file's own tables the
    charge limit rises from 10 to 20 % SOC, where its Rb falls by 15 %: a physical
    dependence, not monotone.)"""
    soc = np.linspace(0.05, 0.95, 19)
    flat = flat_impedance(cell)
    lim = power.limits(flat, view(flat, soc, soc_std=1e-4), power.PowerSettings(),
                       -WIDE_A, WIDE_A)
    assert not lim.charge_by_current.any() and not lim.discharge_by_current.any()
    assert np.all(np.diff(lim.charge_current_a, axis=1) <= 1e-6)  # fuller: less charge
    assert np.all(np.diff(-lim.discharge_current_a, axis=1) >= -1e-6)  # fuller: more
    # a longer horizon never allows more
    assert np.all(np.diff(lim.charge_current_a, axis=0) <= 1e-6)
    assert np.all(np.diff(-lim.discharge_current_a, axis=0) <= 1e-6)


def test_limits_shrink_with_uncertainty(cell: CellParams) -> None:
    settings = power.PowerSettings()
    soc = np.array([0.1, 0.5, 0.9])
    base = power.limits(cell, view(cell, soc), settings, -WIDE_A, WIDE_A)
    for wider in (view(cell, soc, soc_std=0.05), view(cell, soc, up_std_v=0.02)):
        lim = power.limits(cell, wider, settings, -WIDE_A, WIDE_A)
        assert np.all(lim.charge_current_a <= base.charge_current_a + 1e-6)
        assert np.all(-lim.discharge_current_a <= -base.discharge_current_a + 1e-6)
        assert np.any(lim.charge_current_a < base.charge_current_a - 0.1)
    surer = power.limits(cell, view(cell, soc), replace(settings, confidence=0.999),
                         -WIDE_A, WIDE_A)
    assert np.all(surer.charge_current_a < base.charge_current_a)
    assert np.all(surer.discharge_current_a > base.discharge_current_a)


def test_limits_respect_current_limits(cell: CellParams) -> None:
    soc = np.linspace(0.1, 0.9, 9)
    lim = power.limits(cell, view(cell, soc), power.PowerSettings())
    assert np.all(lim.charge_current_a <= cell.limits.current_max_a)
    assert np.all(lim.discharge_current_a >= cell.limits.current_min_a)
    assert np.all(lim.charge_current_a[lim.charge_by_current] == cell.limits.current_max_a)
    small = power.limits(cell, view(cell, soc), power.PowerSettings(), -1.0, 2.0)
    assert np.all(small.charge_current_a == 2.0) and np.all(small.discharge_current_a == -1.0)
    assert small.charge_by_current.all() and small.discharge_by_current.all()
    with pytest.raises(ValueError, match="bracket 0"):
        power.limits(cell, view(cell, soc), power.PowerSettings(), 1.0, 2.0)


def test_pack_is_its_limiting_cell(cell: CellParams) -> None:
    soc = np.array([0.5, 0.08, 0.95, 0.6])
    settings = power.PowerSettings()
    lim = power.limits(cell, view(cell, soc), settings, -WIDE_A, WIDE_A)
    assert lim.charge_cell.tolist() == [2, 2, 2] and lim.discharge_cell.tolist() == [1, 1, 1]
    assert np.array_equal(lim.pack_charge_current_a, lim.charge_current_a[:, 2])
    assert np.array_equal(lim.pack_discharge_current_a, lim.discharge_current_a[:, 1])
    for k in range(soc.size):  # batched = each cell alone
        alone = power.limits(cell, view(cell, soc[k]), settings, -WIDE_A, WIDE_A)
        assert np.allclose(alone.charge_current_a[:, 0], lim.charge_current_a[:, k])
        assert np.allclose(alone.discharge_current_a[:, 0], lim.discharge_current_a[:, k])
    # the pack's power: its current times the sum of the cells' voltages, ~3.2 V each
    volts = lim.discharge_power_w / lim.pack_discharge_current_a
    assert np.all((volts > 2.5 * soc.size) & (volts < 3.65 * soc.size))
    assert np.all(lim.charge_power_w > 0) and np.all(lim.discharge_power_w < 0)


def test_limit_is_the_model_at_its_voltage_limit(cell: CellParams) -> None:
    """At confidence 0.5 (z = 0) the DPR model, stepped by bms_node.model.dpr in 10 ms steps
    at the limit current (plus the file's slow branch), ends the horizon at the voltage
    limit: the prediction is the model's, within its impedance frozen at mid-horizon."""
    settings = power.PowerSettings(horizons_s=(10.0,), confidence=0.5)
    for soc in (0.1, 0.5, 0.9):
        state = view(cell, soc, up_v=0.01)
        lim = power.limits(cell, state, settings, -WIDE_A, WIDE_A)
        for current, bound in ((lim.charge_current_a[0, 0], cell.limits.voltage_max_v),
                               (lim.discharge_current_a[0, 0], cell.limits.voltage_min_v)):
            s, up, dt = soc, 0.01, 0.01
            rise = np.polyval(cell.wp_law.rise_poly, current / cell.capacity_ah)
            mid = soc + 5.0 * current / cell.capacity_c
            wp = (min(1.0, 10.0 * rise)  # the larger Rp end the limits assume
                  if lookup.rpc(cell, mid, current) > lookup.rpt(cell, mid) else 0.0)
            for _ in range(1000):
                s, up = dpr.step(cell, s, up, current, current, dt, wp)
            assert cell.slow_branch is not None  # the file's slow branch, from 0 V
            us = slow.step(0.0, current, current, 10.0, cell.slow_branch)
            end = dpr.output_voltage(cell, s, up, current) + us
            assert abs(float(end) - bound) < 0.004, (soc, current, float(end))


def test_no_current_where_the_voltage_is_already_beyond(cell: CellParams) -> None:
    lim = power.limits(cell, view(cell, 1.0, up_v=0.15), power.PowerSettings())
    assert np.all(lim.charge_current_a == 0.0) and np.all(lim.discharge_current_a < 0)
    lim = power.limits(cell, view(cell, 0.0, up_v=-0.25), power.PowerSettings())
    assert np.all(lim.discharge_current_a == 0.0)


def test_kernel_view_of_a_pack(cell: CellParams) -> None:
    est = PackEstimator(load_config("ekpf-dpr"), cell, 3, soc0=[0.3, 0.5, 0.7],
                        capacity_factors=[1.0, 0.9, 1.1], resistance_factors=[1.0, 1.2, 1.0])
    for _ in range(50):
        est.step(-8.0, [3.25, 3.24, 3.28], 0.1)
    v = est.power_view()
    assert v.soc.shape == (3,) and np.allclose(v.soc, est.last.soc)
    assert np.all(v.soc_std >= est.last.soc_std - 1e-12)
    assert np.allclose(v.capacity_ah, cell.capacity_ah * np.array([1.0, 0.9, 1.1]))
    assert np.allclose(v.rp_factor, [1.0, 1.2, 1.0])
    assert np.allclose(v.up_v, est.last.up_v) and np.all(v.up_std_v > 0)
    lim = power.limits(cell, v, est.config.power)
    assert lim.charge_current_a.shape == (3, 3)


def config_with(section: object) -> dict:
    data = {"format_version": 1, "name": "x", "filter": "ekf", "model": "dpr", "seed": 0,
            "initial": {"soc": 0.5, "soc_std": 0.3, "up_v": 0.0, "up_std_v": 0.05,
                        "bias_std_v": 0.03, "rest_voltage_std_v": 0.01},
            "process_noise": {"soc_var_per_s": 0.0, "soc_var_per_as": 0.0,
                              "up_var_v2_per_s": 0.0, "bias_std_v": 0.0, "bias_tau_s": 1.0,
                              "bias_soc_length": 1.0, "bias_adapt_tau_s": 0.0,
                              "bias_step_ohm": 0.0, "bias_floor_std_v": 0.0,
                              "mismatch_bias_sigma": 0.0},
            "measurement_noise": {"voltage_std_v": 0.01, "current_ohm": 0.0,
                                  "transient_ohm": 0.0, "transient_tau_s": 1.0,
                                  "gate_sigma": 0.0, "split_soc_step": 0.02}}
    if section is not None:
        data["state_of_power"] = section
    return data


def test_config_section() -> None:
    assert config_from_dict(config_with(None)).power == power.PowerSettings()
    cfg = config_from_dict(config_with({"horizons_s": [5, 20], "confidence": 0.99}), "f.yaml")
    assert cfg.power.horizons_s == (5.0, 20.0) and cfg.power.z == pytest.approx(2.326, 1e-3)
    for section, key in (({"horizons_s": [2, 90], "confidence": 0.975}, r"horizons_s\[1\]"),
                         ({"horizons_s": [2.5], "confidence": 0.975}, "whole seconds"),
                         ({"horizons_s": [1, 2, 3, 4], "confidence": 0.975}, "1 to 3"),
                         ({"horizons_s": [10], "confidence": 1.0}, "confidence"),
                         ({"horizons_s": [10]}, "confidence")):
        with pytest.raises(EstimatorConfigError, match=key):
            config_from_dict(config_with(section), "f.yaml")
