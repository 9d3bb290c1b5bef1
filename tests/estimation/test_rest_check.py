"""RestCheck: when a rest is checked, the SOC range its voltage allows, and the outcomes;
the estimator acts on them at every rest and resumes a rest from its snapshot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bms_node import resources
from bms_node.estimation import load_config
from bms_node.estimation.estimator import Estimator
from bms_node.estimation.rest import (
    EARLY_S,
    HYSTERESIS_MARGIN,
    RestCheck,
    RestSettings,
    hysteresis_side,
)
from bms_node.model.cell import load_cell

CELL = load_cell(resources.cell_path("lfp-8ah"))
SETTINGS = RestSettings()  # 0.05C, 120 s, 5 mV, 1800 s, 3 σ (as the shipped files)


def band_of(voltage_v: float, extra_v: float = 0.0) -> tuple[float, float]:
    """The SOC range of a steady rested voltage (nothing left to relax)."""
    band = float(CELL.ocv_hysteresis_v) + SETTINGS.voltage_tolerance_v + extra_v
    low, high = np.interp([voltage_v - band, voltage_v + band], CELL.ocv_v, CELL.soc_axis)
    return float(low), float(high)


def rest_for(check: RestCheck, voltage_v: float, seconds: float, current_a: float = 0.1
             ) -> list[float]:
    """Feed ``seconds`` of 10 Hz rest; the rest times (s) at which a check was due."""
    due = []
    for _ in range(round(10 * seconds)):
        if check.observe(current_a, voltage_v, 0.1):
            due.append(check.rested_s)
    return due


def judge(check: RestCheck, soc: float, soc_std: float):
    """The one cell's verdict (None: nothing to say)."""
    verdicts = check.judge(soc, soc_std)
    return None if verdicts is None else verdicts.cell(0)


def test_a_contradiction_shows_from_30_s_and_restarts_once_before_the_full_check():
    """SOC 20 % ± 1 %, rest at 3.355 V (the OCV of ~90 %): due every sample from 30 s; the
    first judgement restarts on the voltage's range, later early ones say nothing."""
    check = RestCheck(SETTINGS, CELL)
    assert rest_for(check, 3.355, EARLY_S - 0.1) == []
    assert check.observe(0.1, 3.355, 0.1)
    verdict = judge(check, 0.2, 0.01)
    assert verdict.outcome == "restart" and not verdict.final
    assert verdict.soc_band == pytest.approx(band_of(3.355), abs=1e-9)
    assert 0.8 < verdict.soc_band[0] < 0.9 < verdict.soc_band[1] < 0.95
    assert verdict.describe().startswith(
        "3.3550 V after 30 s at rest, moving +0.0 ± 0.0 µV/s (last 10 s 3.3550 V; relaxation "
        "left +0.0 to +0.0 mV), says SOC 86.2-93.6 % (that OCV +0.0 ± 9.6 mV)")
    assert rest_for(check, 3.355, 89.8) == []  # restarted once: no early checks left
    (due,) = rest_for(check, 3.355, 0.2)
    assert due == pytest.approx(120.0)
    assert judge(check, 0.2, 0.01).outcome == "restart"  # the full check still acts


def test_an_agreeing_estimate_is_judged_at_120_240_480_s_and_a_load_restarts_the_count():
    """SOC 50 % ± 2 % at the OCV of 50 % (plateau: the voltage allows 42.5-61.5 %, wider
    than ± 3σ): early checks are due but say nothing;
    the full checks at 120 s, 240 s and 480 s agree; a load sample resets the rest."""
    check = RestCheck(SETTINGS, CELL)
    ocv = float(np.interp(0.5, CELL.soc_axis, CELL.ocv_v))
    rest_for(check, ocv, 20.0)
    assert not check.observe(-8.0, ocv - 0.02, 0.1) and check.rested_s == 0.0
    outcomes = []
    for _ in range(5000):
        if check.observe(0.0, ocv, 0.1):
            verdict = judge(check, 0.5, 0.02)
            if verdict is not None:
                outcomes.append((round(verdict.rested_s, 1), verdict.outcome, verdict.final))
    assert outcomes == [(120.0, "agree", True), (240.0, "agree", True),
                        (480.0, "agree", True)]


def test_a_voltage_narrower_than_the_estimate_narrows_it_to_where_both_agree():
    """SOC 10 % ± 1 % where the OCV is steep: the voltage allows less than ± 3σ."""
    check = RestCheck(SETTINGS, CELL)
    ocv = round(float(np.interp(0.1, CELL.soc_axis, CELL.ocv_v)), 3)
    assert rest_for(check, ocv, 120.0)[-1] == pytest.approx(120.0)
    verdict = judge(check, 0.1, 0.01)
    low, high = band_of(ocv)
    assert high - low < 0.06 and verdict.outcome == "narrow" and verdict.final
    assert verdict.soc_band == pytest.approx((max(low, 0.07), min(high, 0.13)), abs=1e-9)


@pytest.mark.parametrize("rate_v_per_s", [20e-6, -20e-6])
def test_a_voltage_still_relaxing_moves_the_range_its_way_by_up_to_tau_times_its_rate(
        rate_v_per_s):
    """Rising (after a discharge) or falling (after a charge) 20 µV/s at 120 s: the OCV lies
    that way of the voltage, by up to 1800 s × (20 µV/s + 2 se), and not the other way
    (beyond the lagging average, which trails the voltage)."""
    check = RestCheck(SETTINGS, CELL)
    t = np.arange(1, 1201) * 0.1
    for v in 3.30 + rate_v_per_s * t:
        check.observe(0.0, float(v), 0.1)
    verdict = judge(check, 0.5, 0.05)
    ahead, behind = verdict.remaining_high_v, verdict.remaining_low_v
    if rate_v_per_s < 0.0:
        ahead, behind = -behind, -ahead
    assert ahead == pytest.approx(1800.0 * 20e-6, rel=1e-3) and behind == 0.0
    band_v = float(CELL.ocv_hysteresis_v) + 0.005
    assert verdict.band_v == pytest.approx(band_v, rel=1e-9)
    # the lagging average trails the ramp by rate × 10 s: the edge behind starts from it
    assert verdict.recent_v - verdict.voltage_v == pytest.approx(-rate_v_per_s * 10.0,
                                                                 rel=0.01)
    levels = sorted((verdict.voltage_v, verdict.recent_v))
    edges = (levels[0] + verdict.remaining_low_v - band_v,
             levels[1] + verdict.remaining_high_v + band_v)
    assert verdict.voltage_soc == pytest.approx(
        tuple(np.interp(edges, CELL.ocv_v, CELL.soc_axis)), abs=1e-9)


def test_the_hysteresis_side_follows_the_throughput_exactly():
    """e-fold toward sign(I) per ``settle_soc`` of capacity, in one step or many; no
    current (or the tracker off) leaves it."""
    q_as = 3600.0 * CELL.capacity_ah
    one = hysteresis_side(0.0, -8.0, 0.05 * q_as / 8.0, CELL.capacity_ah, 0.05)
    assert one == pytest.approx(-(1.0 - np.exp(-1.0)), rel=1e-12)
    many = 0.0
    for _ in range(100):
        many = hysteresis_side(many, -8.0, 0.0005 * q_as / 8.0, CELL.capacity_ah, 0.05)
    assert many == pytest.approx(one, rel=1e-12)
    assert hysteresis_side(-0.9, 8.0, 0.05 * q_as / 8.0, CELL.capacity_ah, 0.05) == (
        pytest.approx(1.0 - 1.9 * np.exp(-1.0), rel=1e-12))
    assert hysteresis_side(0.4, 0.0, 1e6, CELL.capacity_ah, 0.05) == 0.4
    assert hysteresis_side(0.4, -8.0, 1e6, CELL.capacity_ah, 0.0) == 0.4


@pytest.mark.parametrize("current_a", [-8.0, 8.0])
def test_after_a_long_discharge_or_charge_the_rested_voltage_is_on_that_side(current_a):
    """20 % of SOC one way (ĥ = ∓0.98), then 120 s at rest at a steady voltage: the OCV is
    the voltage + (−) (|ĥ| − margin/2)·half-gap, within ± (1 − |ĥ| + margin/2)·half-gap
    + 5 mV (without the side: ± the half-gap + 5 mV); ``forget`` (history unknown) gives
    the symmetric range."""
    settings = dataclasses.replace(SETTINGS, hysteresis_soc=0.05)
    check = RestCheck(settings, CELL)
    for _ in range(round(0.2 * 3600.0 * CELL.capacity_ah / abs(current_a))):
        check.observe(current_a, 3.30, 1.0)
    side = check.hysteresis_side
    assert side == pytest.approx(np.sign(current_a) * (1.0 - np.exp(-4.0)), rel=1e-5)
    h = float(CELL.ocv_hysteresis_v)
    rest_for(check, 3.30, 120.0, current_a=0.0)
    verdict = judge(check, 0.5, 0.05)
    # h within [−1, ĥ + 1 − |ĥ| + margin] (discharge; mirrored for charge)
    assert verdict.hysteresis_shift_v == pytest.approx(
        -np.sign(current_a) * h * (abs(side) - HYSTERESIS_MARGIN / 2.0), rel=1e-9)
    assert verdict.band_v == pytest.approx(
        h * (1.0 - abs(side) + HYSTERESIS_MARGIN / 2.0) + 0.005, rel=1e-9)
    symmetric = band_of(3.30)
    low, high = verdict.voltage_soc
    if current_a < 0.0:  # discharge side: the OCV above the voltage
        assert symmetric[0] < low < high == pytest.approx(symmetric[1], abs=2e-3)
    else:
        assert symmetric[1] > high > low == pytest.approx(symmetric[0], abs=2e-3)
    check.forget()
    assert check.hysteresis_side == 0.0
    rest_for(check, 3.30, 120.0, current_a=0.0)
    verdict = judge(check, 0.5, 0.05)
    assert verdict.hysteresis_shift_v == 0.0 and verdict.voltage_soc == pytest.approx(
        symmetric, abs=1e-9)


def test_the_state_resumes_the_rest_exactly_and_refuses_garbage():
    a, b = RestCheck(SETTINGS, CELL), RestCheck(SETTINGS, CELL)
    t = np.arange(1, 700) * 0.1
    for v in 3.30 + 1e-3 * np.exp(-t / 50.0):
        a.observe(0.0, float(v), 0.1)
    b.set_state(a.state())
    assert rest_for(a, 3.3, 60.0) == rest_for(b, 3.3, 60.0)
    assert judge(a, 0.5, 0.02) == judge(b, 0.5, 0.02)
    older = a.state()
    del older["hysteresis_side"]  # state files from before the hysteresis side: unknown
    b.set_state(older)
    assert b.hysteresis_side == 0.0
    for bad in ({}, {**a.state(), "rested_s": -1.0}, {**a.state(), "fit": {"n": "x"}},
                {**a.state(), "hysteresis_side": 1.5}, {**a.state(), "hysteresis_side": "x"}):
        with pytest.raises(ValueError, match=r"(rest check|relaxation fit) state"):
            b.set_state(bad)


def ekpf(rest: bool = True, soc0: float = 0.2) -> Estimator:
    config = load_config("ekpf-dpr")
    if not rest:
        config = dataclasses.replace(config, rest=None)
    return Estimator(config, CELL, soc0=soc0)


def test_the_estimator_restarts_a_contradicted_soc_and_reports_the_verdict():
    """Started at 20 % (σ 30 %, so first narrowed by the voltage itself), then 5 min at
    the OCV of 90 %: the estimate ends within the rested voltage's range; without the rest
    check the same run stays further off."""
    ocv = float(np.interp(0.9, CELL.soc_axis, CELL.ocv_v))
    results = {}
    for rest in (True, False):
        est = ekpf(rest)
        verdicts = []
        for _ in range(3000):
            out = est.step(0.0, ocv, 0.1)
            if out.rest is not None:
                verdicts.append(out.rest)
        results[rest] = (out.soc, verdicts)
    soc, verdicts = results[True]
    low, high = band_of(ocv)
    assert low <= soc <= high
    assert verdicts and verdicts[-1].final and round(verdicts[-1].rested_s) == 240
    assert results[False][1] == []
    assert abs(results[False][0] - 0.9) > abs(soc - 0.9)


def test_an_estimator_snapshot_taken_mid_rest_resumes_the_same_checks():
    ocv = float(np.interp(0.9, CELL.soc_axis, CELL.ocv_v))
    a = ekpf()
    for _ in range(600):
        a.step(0.0, ocv, 0.1)
    b = ekpf(soc0=0.5)
    b.restore(a.snapshot())
    for _ in range(1200):
        ea, eb = a.step(0.0, ocv, 0.1), b.step(0.0, ocv, 0.1)
        assert (ea.soc, ea.rest) == (eb.soc, eb.rest)
    widened = ekpf()
    widened.restore(a.snapshot())
    widened.widen_soc(0.01)  # time off: the rest is broken, counted again from the resume
    assert widened.snapshot()["rest_check"]["rested_s"] == 0.0


def test_each_full_check_fits_only_the_samples_since_the_last_one():
    """A 50 mV relaxation (falling, as after a charge) with τ 20 s, then steady: the check
    at 120 s still sees its tail in the 0-120 s line (the OCV up to 0.52 V below, none above),
    the one at 240 s fits 120-240 s only, where 0.1 mV is left (range 1.3 mV; fitted over the
    whole 0-240 s it would be 0.16 V)."""
    check = RestCheck(SETTINGS, CELL)
    remaining = {}
    for k in range(1, 2401):
        t = 0.1 * k
        if check.observe(0.0, 3.30 + 0.05 * np.exp(-t / 20.0), 0.1):
            verdict = judge(check, 0.5, 0.3)
            if verdict is not None:
                remaining[round(verdict.rested_s)] = (verdict.remaining_low_v,
                                                      verdict.remaining_high_v)
    assert sorted(remaining) == [120, 240]
    assert remaining[120][0] < -0.1 and remaining[120][1] == 0.0
    assert remaining[240][1] - remaining[240][0] < 2e-3
