"""The batched pack estimator: each cell is the single-cell filter, cells do not interact,
capacity and resistance factors are the cell file scaled, and the pack's usable SOC."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import yaml
from estimation_data import make_cell, model_recording

from bms_node.estimation import Estimator, config_from_dict, load_config
from bms_node.estimation.config import resolve_config_path
from bms_node.estimation.kernel import PackEstimator
from bms_node.estimation.pack import pack_soc

STEPS = 3000


def configuration(name: str, model: str | None = None):
    """``name`` without online ohmic tracking and the innovation-fed bias (the plain filter
    the scaled-cell comparisons below are about), optionally on another ``model``."""
    raw = yaml.safe_load(resolve_config_path(name).read_text())
    raw.pop("ohmic_tracking", None)
    raw["process_noise"]["bias_adapt_tau_s"] = 0.0
    if model is not None:
        raw["model"] = model
    return config_from_dict(raw)


def plain_ekf():
    """ekf-dpr without ohmic tracking and the fed bias: a deterministic filter to compare
    cell by cell."""
    return configuration("ekf-dpr")


def scaled(cell, capacity: float = 1.0, resistance: float = 1.0):
    """The cell file with capacity × ``capacity``, Rb and Rp × ``resistance``, Cp ÷ it."""
    return dataclasses.replace(
        cell, capacity_ah=cell.capacity_ah * capacity, rb_ohm=cell.rb_ohm * resistance,
        rpt_ohm=cell.rpt_ohm * resistance, rpc_ohm=cell.rpc_ohm * resistance,
        cp_f=cell.cp_f / resistance)


def single_trace(config, cell, rec, soc0):
    est = Estimator(config, cell, soc0=soc0, seed=5)
    out = [est.step(i, v, 0.1) for i, v in zip(rec.current_a[:STEPS], rec.voltage_v[:STEPS],
                                                strict=True)]
    return np.array([[e.soc, e.soc_std, e.up_v] for e in out])


@pytest.mark.parametrize(("config", "capacity", "resistance"), [
    (plain_ekf(), 1.0, 1.0), (load_config("ekpf-dpr"), 1.0, 1.0),
    # w_p is the pack's (C-rate of the file's capacity): factors are compared on Thevenin
    (configuration("ekf-dpr", "thevenin"), 0.9, 1.2),
    (configuration("ekpf-dpr", "thevenin"), 0.9, 1.2)],
    ids=["ekf-dpr", "ekpf-dpr", "ekf-thevenin-scaled", "ekpf-thevenin-scaled"])
def test_a_pack_of_one_is_the_single_cell_filter_on_its_scaled_cell(config, capacity,
                                                                    resistance):
    cell = make_cell()
    rec = model_recording(scaled(cell, capacity, resistance), soc0=0.3)
    expected = single_trace(config, scaled(cell, capacity, resistance), rec, 0.6)
    pack = PackEstimator(config, cell, 1, soc0=0.6, capacity_factors=[capacity],
                         resistance_factors=[resistance], seed=5)
    got = np.array([[e.soc[0], e.soc_std[0], e.up_v[0]] for e in (
        pack.step(i, [v], 0.1) for i, v in zip(rec.current_a[:STEPS], rec.voltage_v[:STEPS],
                                                strict=True))])
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)


def test_cells_do_not_interact_each_is_its_own_filter():
    """Three EKF cells with their own capacity, resistance, start SOC and voltages: each
    equals a single-cell run on its scaled cell file."""
    cell, config = make_cell(), configuration("ekf-dpr", "thevenin")
    factors = [(1.0, 1.0, 0.2), (0.93, 1.1, 0.45), (1.04, 0.85, 0.8)]
    recs = [model_recording(scaled(cell, c, r), soc0=s, seed=k)
            for k, (c, r, s) in enumerate(factors)]
    pack = PackEstimator(config, cell, 3, soc0=0.5, seed=5,
                         capacity_factors=[f[0] for f in factors],
                         resistance_factors=[f[1] for f in factors])
    got = np.array([[[e.soc[c], e.soc_std[c], e.up_v[c]] for c in range(3)] for e in (
        pack.step(recs[0].current_a[k], [r.voltage_v[k] for r in recs], 0.1)
        for k in range(STEPS))])
    for c, (cap, res, _) in enumerate(factors):
        single = dataclasses.replace(recs[c], current_a=recs[0].current_a)
        expected = single_trace(config, scaled(cell, cap, res), single, 0.5)
        np.testing.assert_allclose(got[:, c], expected, rtol=1e-9, atol=1e-12)


def test_ekpf_pack_tracks_cells_at_different_soc():
    """EKPF-200 on four cells from 15 to 80 % (the same current, the estimate starting at
    50 %): every cell within 2σ of its truth at the end, and within 2 points where the
    truth ends on the steep low end of the OCV (below 10 %)."""
    cell = make_cell()
    starts = [0.15, 0.2, 0.6, 0.8]
    recs = [model_recording(cell, duration_s=1200.0, soc0=s, seed=k)
            for k, s in enumerate(starts)]
    pack = PackEstimator(load_config("ekpf-dpr"), cell, 4, soc0=0.5, seed=2)
    for k in range(len(recs[0].time_s)):
        e = pack.step(recs[0].current_a[k], [r.voltage_v[k] for r in recs], 0.1)
    truth = np.array([r.soc_true[-1] for r in recs])
    error = e.soc - truth
    assert np.all(truth[:2] < 0.1) and np.all(truth[2:] > 0.4)
    assert np.all(np.abs(error[:2]) < 0.02), error
    assert np.all(np.abs(error) <= 2.0 * e.soc_std), (error, e.soc_std)


def test_bad_factors_and_voltages_are_named():
    with pytest.raises(ValueError, match="capacity_factors: expected one number or 4"):
        PackEstimator(load_config("ekpf-dpr"), make_cell(), 4, capacity_factors=[1.0, 1.0])
    pack = PackEstimator(load_config("ekpf-dpr"), make_cell(), 4)
    with pytest.raises(ValueError, match="voltages_v: expected 4 finite values or NaN"):
        pack.step(-5.0, [3.3, 3.3, float("inf"), 3.3], 0.1)


@pytest.mark.parametrize("name", ["ekf-thevenin", "ekf-dpr"])
def test_the_shipped_ekf_configurations_run_a_pack_cell_by_cell(name):
    """The shipped EKF configurations (online ohmic tracking and the innovation-fed bias,
    one per cell): a pack of one is the single-cell filter bit for bit; in a pack of three
    with their own start SOC and voltages, one of them a cell whose Rb is 1.6 × its
    file's, each cell equals a single-cell run on its own voltages (its own Rb scale)."""
    cell, config = make_cell(), load_config(name)
    recs = [model_recording(c, soc0=s, seed=k) for k, (c, s) in enumerate(
        ((cell, 0.2), (dataclasses.replace(cell, rb_ohm=1.6 * cell.rb_ohm), 0.45),
         (cell, 0.8)))]
    one = PackEstimator(config, cell, 1, soc0=0.5)
    got = np.array([[e.soc[0], e.soc_std[0], e.up_v[0]] for e in (
        one.step(i, [v], 0.1) for i, v in zip(recs[0].current_a[:STEPS],
                                              recs[0].voltage_v[:STEPS], strict=True))])
    np.testing.assert_array_equal(got, single_trace(config, cell, recs[0], 0.5))
    pack = PackEstimator(config, cell, 3, soc0=0.5)
    out = [pack.step(recs[0].current_a[k], [r.voltage_v[k] for r in recs], 0.1)
           for k in range(STEPS)]
    got = np.array([[[e.soc[c], e.soc_std[c], e.up_v[c]] for c in range(3)] for e in out])
    for c in range(3):
        single = dataclasses.replace(recs[c], current_a=recs[0].current_a)
        np.testing.assert_allclose(got[:, c], single_trace(config, cell, single, 0.5),
                                   rtol=1e-9, atol=1e-12)
    assert out[-1].rb_scale[1] > 1.3 and out[-1].rb_scale[0] == out[-1].rb_scale[2] == 1.0


def test_a_pack_snapshot_resumes_every_cell_and_refuses_another_pack():
    """EKPF-200 on three cells: a JSON snapshot mid-run restored into a fresh pack goes on
    exactly as the original; a pack of another cell count or other factors refuses it,
    naming why, and keeps its state."""
    cell, config = make_cell(), load_config("ekpf-dpr")
    recs = [model_recording(cell, duration_s=120.0, soc0=s, seed=k)
            for k, s in enumerate((0.2, 0.5, 0.8))]
    volts = np.array([r.voltage_v for r in recs]).T
    current = recs[0].current_a
    a = PackEstimator(config, cell, 3, soc0=0.5, seed=3, capacity_factors=[1.0, 0.9, 1.1])
    for k in range(600):
        a.step(current[k], volts[k], 0.1)
    snap = json.loads(json.dumps(a.snapshot()))
    b = PackEstimator(config, cell, 3, soc0=0.1, seed=8, capacity_factors=[1.0, 0.9, 1.1])
    b.restore(snap)
    for k in range(600, 1200):
        ea, eb = a.step(current[k], volts[k], 0.1), b.step(current[k], volts[k], 0.1)
        np.testing.assert_array_equal(ea.soc, eb.soc)
        np.testing.assert_array_equal(ea.soc_std, eb.soc_std)
    for other, message in ((PackEstimator(config, cell, 4), "made for 3 cells"),
                           (PackEstimator(config, cell, 3), "cell factors")):
        before = other.snapshot()
        with pytest.raises(ValueError, match=message):
            other.restore(snap)
        assert other.snapshot() == before


def test_a_cell_without_its_voltage_is_only_predicted():
    """Cell 1's voltage is missing (NaN) for 50 steps mid-run: its SOC moves by the charge
    counted alone, its σ grows, cell 0 is exactly as in a run where cell 1 had every
    voltage (EKF: deterministic)."""
    cell, config = make_cell(), plain_ekf()
    rec = model_recording(cell, soc0=0.3)
    full = PackEstimator(config, cell, 2, soc0=0.5)
    gap = PackEstimator(config, cell, 2, soc0=0.5)
    for k in range(1000):
        i, v = rec.current_a[k], rec.voltage_v[k]
        a = full.step(i, [v, v], 0.1)
        b = gap.step(i, [v, float("nan") if 900 <= k < 950 else v], 0.1)
        if k == 899:
            before = b
        if k == 949:
            after = b
        assert a.soc[0] == b.soc[0] and a.soc_std[0] == b.soc_std[0]
    charge = np.sum(0.5 * (rec.current_a[899:949] + rec.current_a[900:950])) * 0.1
    assert after.soc[1] - before.soc[1] == pytest.approx(charge / cell.capacity_c, rel=1e-6)
    assert after.soc_std[1] > before.soc_std[1]
    assert np.isnan(after.innovation_v[1]) and not np.isnan(after.innovation_v[0])


def test_pack_soc_is_limited_by_the_weakest_cell_each_way():
    q = np.array([8.0, 8.0, 8.0])
    equal = pack_soc(np.full(3, 0.6), np.full(3, 0.01), q)
    assert equal.soc == pytest.approx(0.6) and equal.soc_std == pytest.approx(0.01)
    # cell 1 empties first (0.2 of 8 Ah left), cell 2 fills first (0.1 of 8 Ah room):
    # 1.6 A·h deliverable, 0.8 A·h to take: 1.6 / 2.4
    spread = pack_soc(np.array([0.5, 0.2, 0.9]), np.array([0.01, 0.02, 0.03]), q)
    assert (spread.min_cell, spread.max_cell) == (1, 2)
    assert spread.soc == pytest.approx(1.6 / 2.4)
    # σ: ∂SOC/∂SOC_1 = R·Q_1/T² = 0.8·8/2.4², ∂SOC/∂SOC_2 = D·Q_2/T² = 1.6·8/2.4²
    assert spread.soc_std == pytest.approx(np.hypot(0.8 * 8 / 5.76 * 0.02,
                                                    1.6 * 8 / 5.76 * 0.03))
    # a small cell limits discharge although its SOC is not the lowest
    small = pack_soc(np.array([0.30, 0.32]), np.array([0.01, 0.01]), np.array([8.0, 6.0]))
    assert small.min_cell == 1


def test_the_quadrature_in_blocks_is_the_quadrature(monkeypatch):
    """Rows are independent: blocks of 150 rows (across cells' particle sets) give the
    same pack run, bit for bit, as one block. Half the SOC variance in each particle
    (σ 21 % > quadrature_soc_std) makes every step take the quadrature."""
    from bms_node.estimation import gaussian

    cell = make_cell()
    recs = [model_recording(cell, duration_s=3.0, soc0=s, seed=k)
            for k, s in enumerate((0.2, 0.5, 0.8))]
    raw = yaml.safe_load(resolve_config_path("ekpf-dpr").read_text())
    raw["particles"]["initial_spread"] = 0.5
    config = config_from_dict(raw)
    blocks = []
    block = gaussian.quadrature_block
    monkeypatch.setattr(gaussian, "quadrature_block",
                        lambda state, *a, **k: blocks.append(state.shape[1]) or block(
                            state, *a, **k))

    def trace():
        pack = PackEstimator(config, cell, 3, soc0=0.5, seed=4)
        return np.array([pack.step(recs[0].current_a[k], [r.voltage_v[k] for r in recs],
                                   0.1).soc for k in range(len(recs[0].time_s))])

    whole = trace()
    assert set(blocks) == {600}
    blocks.clear()
    monkeypatch.setattr(gaussian, "QUADRATURE_ROWS", 150)
    np.testing.assert_array_equal(trace(), whole)
    assert set(blocks) == {150}


def rest_voltages(cell, socs, seconds: float, noise_v: float = 0.0005, seed: int = 3):
    """``seconds`` of 10 Hz rest at each cell's OCV (a voltage per cell per sample)."""
    ocv = np.interp(socs, cell.soc_axis, cell.ocv_v)
    rng = np.random.default_rng(seed)
    return ocv + noise_v * rng.standard_normal((round(10 * seconds), len(socs)))


def test_a_pack_of_one_checks_its_rests_as_the_single_cell_filter_does():
    """Started at 20 %, then 5 min at the OCV of 90 % (0.05 A): the same checks with the
    same outcomes at the same samples, the same SOC."""
    cell = make_cell()
    config = load_config("ekpf-dpr")
    voltages = rest_voltages(cell, [0.9], 300.0)
    single = Estimator(config, cell, soc0=0.2, seed=5)
    pack = PackEstimator(config, cell, 1, soc0=0.2, seed=5)
    outcomes = []
    for v in voltages:
        e, p = single.step(0.05, float(v[0]), 0.1), pack.step(0.05, v, 0.1)
        assert p.soc[0] == pytest.approx(e.soc, rel=1e-9, abs=1e-12)
        assert (e.rest is None) == (p.rest is None or p.rest.cell(0) is None)
        if e.rest is not None:
            got = p.rest.cell(0)
            assert (got.outcome, got.rested_s) == (e.rest.outcome, e.rest.rested_s)
            assert got.soc_band == pytest.approx(e.rest.soc_band, rel=1e-9)
            outcomes.append(e.rest.outcome)
    assert outcomes and set(outcomes) <= {"restart", "narrow", "agree"}


def test_each_cell_of_a_resting_pack_is_checked_against_its_own_voltage():
    """Three cells started at 50 %, truly at 90 %, 50 % and 8 %, then 5 min at rest (one
    cell's voltage missing now and then): the 90 % cell is contradicted and restarted on
    its voltage's range, the 8 % one (steep OCV) narrowed, the 50 % one agrees; each ends
    inside its rested voltage's range; without rest checks the 90 % cell stays further
    off."""
    cell = make_cell()
    truth = np.array([0.9, 0.5, 0.08])
    voltages = rest_voltages(cell, truth, 300.0)
    voltages[::7, 1] = np.nan
    ends = {}
    for rest in (True, False):
        config = load_config("ekpf-dpr")
        if not rest:
            config = dataclasses.replace(config, rest=None)
        pack = PackEstimator(config, cell, 3, soc0=[0.5, 0.5, 0.5], seed=2)
        first: dict[int, str] = {}
        last = None
        for v in voltages:
            out = pack.step(0.0, v, 0.1)
            if out.rest is not None and out.rest.final:
                last = out.rest
                for c in range(3):
                    first.setdefault(c, out.rest.cell(c).outcome)
        ends[rest] = (out.soc, first, last)
    soc, first, last = ends[True]
    assert first[2] == "narrow" and first[1] in ("agree", "narrow")
    assert last is not None
    band = (last.voltage_low, last.voltage_high)
    assert np.all((band[0] - 1e-9 <= soc) & (soc <= band[1] + 1e-9)), (soc, band)
    assert abs(soc[0] - truth[0]) < abs(ends[False][0][0] - truth[0])
    assert ends[False][1] == {}
