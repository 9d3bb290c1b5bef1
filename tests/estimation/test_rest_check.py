"""RestCheck: when a rest is checked, the SOC range its voltage allows, and the outcomes;
the estimator acts on them at every rest and resumes a rest from its snapshot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bms_node import resources
from bms_node.estimation import load_config
from bms_node.estimation.estimator import Estimator
from bms_node.estimation.rest import EARLY_S, RestCheck, RestSettings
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
        "3.3550 V after 30 s at rest, moving +0.0 ± 0.0 µV/s (relaxation left +0.0 to +0.0 mV)")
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
    that way of the voltage, by up to 1800 s × (20 µV/s + 2 se), and not the other way."""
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
    edges = (verdict.voltage_v + verdict.remaining_low_v - band_v,
             verdict.voltage_v + verdict.remaining_high_v + band_v)
    assert verdict.voltage_soc == pytest.approx(
        tuple(np.interp(edges, CELL.ocv_v, CELL.soc_axis)), abs=1e-9)


def test_the_state_resumes_the_rest_exactly_and_refuses_garbage():
    a, b = RestCheck(SETTINGS, CELL), RestCheck(SETTINGS, CELL)
    t = np.arange(1, 700) * 0.1
    for v in 3.30 + 1e-3 * np.exp(-t / 50.0):
        a.observe(0.0, float(v), 0.1)
    b.set_state(a.state())
    assert rest_for(a, 3.3, 60.0) == rest_for(b, 3.3, 60.0)
    assert judge(a, 0.5, 0.02) == judge(b, 0.5, 0.02)
    for bad in ({}, {**a.state(), "rested_s": -1.0}, {**a.state(), "fit": {"n": "x"}}):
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
    assert widened._rest.rested_s == 0.0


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
