"""Online capacity (bms_node.estimation.capacity): rest-to-rest points, the weighted fit,
the gate, fading, the SOC variance it adds, and its state."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bms_node.estimation.capacity import CapacityLearner, CapacitySettings

PRIOR_AH = 2.0
REST_A = 0.05 * PRIOR_AH


def learner(cells: int = 1, **settings: float) -> CapacityLearner:
    return CapacityLearner(CapacitySettings(**settings), np.full(cells, PRIOR_AH), 1.0,
                           4.0e-8, 2.0e-10)


def move(lrn: CapacityLearner, charge_ah: float, current_a: float = 2.0) -> None:
    """Count ``charge_ah`` at ``current_a`` (sign from the charge) in 1 s samples."""
    amps = math.copysign(current_a, charge_ah)
    steps = round(abs(charge_ah) * 3600.0 / current_a)
    for _ in range(steps):
        lrn.count(amps, 1.0, REST_A)


def rest_at(lrn: CapacityLearner, soc: float, half_width: float = 0.005) -> np.ndarray:
    """One full rest check whose voltage says ``soc`` ± ``half_width``."""
    lrn.count(0.0, 1.0, REST_A)
    return lrn.anchor(np.array([soc - half_width]), np.array([soc + half_width]))


def test_without_rests_the_capacity_is_the_prior_with_its_sigma():
    lrn = learner(prior_std=0.1)
    move(lrn, -1.0)
    assert lrn.capacity_ah.tolist() == [PRIOR_AH]
    assert math.sqrt(lrn.capacity_var_ah2[0]) == pytest.approx(0.1 * PRIOR_AH)


def test_one_rest_cannot_move_it_two_well_placed_rests_find_an_aged_cell():
    true_ah = 0.85 * PRIOR_AH
    lrn = learner()
    move(lrn, -0.3)
    assert not rest_at(lrn, 0.9).any()  # one rest: no point, nothing moves
    assert lrn.capacity_ah[0] == PRIOR_AH
    move(lrn, -0.7 * true_ah)
    assert rest_at(lrn, 0.2).all()  # 70 % apart, ±0.5 %: the capacity moves to the truth
    q, sd = lrn.capacity_ah[0], math.sqrt(lrn.capacity_var_ah2[0])
    assert abs(q - true_ah) < 2.0 * sd
    assert sd < 0.02 * PRIOR_AH


def test_later_checks_of_the_same_rest_replace_its_anchor_only_when_narrower():
    lrn = learner()
    rest_at(lrn, 0.9)
    move(lrn, -0.7 * PRIOR_AH)
    rest_at(lrn, 0.25, half_width=0.05)  # first check: wide
    wide = lrn.capacity_var_ah2[0]
    rest_at(lrn, 0.2, half_width=0.005)  # later, narrower: replaces it
    assert lrn.capacity_var_ah2[0] < wide
    assert lrn.capacity_ah[0] == pytest.approx(PRIOR_AH, rel=0.02)
    rest_at(lrn, 0.5, half_width=0.3)  # wider again: ignored
    assert lrn.capacity_ah[0] == pytest.approx(PRIOR_AH, rel=0.02)


def test_a_point_beyond_the_gate_is_refused_and_counted():
    lrn = learner()
    rest_at(lrn, 0.9)
    for _ in range(4):  # four good cycles 90 -> 20 -> 90 %
        move(lrn, -0.7 * PRIOR_AH)
        rest_at(lrn, 0.2)
        move(lrn, 0.7 * PRIOR_AH)
        rest_at(lrn, 0.9)
    settled = lrn.capacity_ah[0]
    move(lrn, -0.7 * PRIOR_AH)
    rest_at(lrn, 0.6)  # a misjudged rest: 30 % moved for 70 % of the capacity
    move(lrn, 0.1)
    rest_at(lrn, 0.65)  # the next rest commits it: refused
    assert lrn.refused >= 1
    assert lrn.capacity_ah[0] == pytest.approx(settled, rel=0.01)


def test_rests_too_close_together_make_no_point():
    lrn = learner(min_soc_change=0.05)
    rest_at(lrn, 0.5)
    move(lrn, -0.02 * PRIOR_AH)
    rest_at(lrn, 0.49)
    assert lrn.capacity_ah[0] == PRIOR_AH


def test_a_gap_breaks_the_chain_no_point_spans_it():
    lrn = learner()
    rest_at(lrn, 0.9)
    lrn.gap()  # the charge while off was not counted
    move(lrn, -0.3 * PRIOR_AH)
    rest_at(lrn, 0.2)  # 70 % apart but only 30 % counted: must not make a point
    assert lrn.capacity_ah[0] == PRIOR_AH


def test_old_points_fade_so_a_fading_cell_is_followed():
    lrn, fixed = learner(memory_fec=1.0), learner(memory_fec=1e6)
    for one in (lrn, fixed):
        rest_at(one, 0.9)
        for capacity in np.linspace(1.0, 0.8, 30) * PRIOR_AH:  # 20 % fade over 30 cycles
            move(one, -0.7 * capacity)
            rest_at(one, 0.2)
            move(one, 0.7 * capacity)
            rest_at(one, 0.9)
    assert lrn.refused == 0
    assert lrn.capacity_ah[0] == pytest.approx(0.8 * PRIOR_AH, rel=0.03)
    assert fixed.capacity_ah[0] > 0.86 * PRIOR_AH  # without fading: the lifetime's mean


def test_cells_learn_their_own_capacity():
    lrn = learner(cells=2)
    lrn.anchor(np.array([0.895, 0.895]), np.array([0.905, 0.905]))
    move(lrn, -0.7 * PRIOR_AH)
    lrn.count(0.0, 1.0, REST_A)
    # the same charge moved cell 0 by 70 %, cell 1 (smaller) by 80 %
    lrn.anchor(np.array([0.195, 0.095]), np.array([0.205, 0.105]))
    q = lrn.capacity_ah
    assert q[0] == pytest.approx(PRIOR_AH, rel=0.02)
    assert q[1] == pytest.approx(0.7 / 0.8 * PRIOR_AH, rel=0.02)


def test_the_soc_variance_it_adds_follows_the_net_charge_since_the_anchor():
    lrn = learner(prior_std=0.1)
    rest_at(lrn, 0.9)
    move(lrn, -0.5 * PRIOR_AH)
    total = 0.0
    for _ in range(3600):  # 0.2 more of the capacity
        stored = lrn.stored_ah(-0.4, 1.0)
        total += float(lrn.soc_variance_growth(stored)[0])
        lrn.count(-0.4, 1.0, REST_A)
    assert total == pytest.approx(0.01 * (0.7**2 - 0.5**2), rel=1e-6)
    assert float(lrn.soc_variance_growth(lrn.stored_ah(0.4, 1.0))[0]) == 0.0  # back: none


def test_the_state_resumes_exactly_and_refuses_garbage():
    lrn = learner()
    rest_at(lrn, 0.9)
    move(lrn, -0.6 * PRIOR_AH)
    rest_at(lrn, 0.3)
    copy = learner()
    copy.set_state(json.loads(json.dumps(lrn.state())))
    for one in (lrn, copy):
        move(one, 0.5 * PRIOR_AH)
        rest_at(one, 0.8)
    assert copy.capacity_ah.tolist() == lrn.capacity_ah.tolist()
    assert copy.state() == lrn.state()
    broken = lrn.state() | {"capacity_ah": [-1.0]}
    with pytest.raises(ValueError, match="capacity state"):
        copy.set_state(broken)
    with pytest.raises(ValueError, match="capacity state"):
        copy.set_state({"capacity_ah": [1.0]})
    assert copy.state() == lrn.state()  # unchanged by the refusals


# -- in the filter ------------------------------------------------------------------------

def cycled_recording(plant_ah: float, cycles: int = 2, seed: int = 0):
    """A cell of ``plant_ah`` (the test cell otherwise) from 90 %: rest, 0.7 of it down at
    0.85C, rest, back up, rest (20 min each), 1 s samples, 1 mV / 10 mA noise."""
    from estimation_data import make_cell

    from bms_node.model import simulate_voltage
    from bms_node.recording import Recording

    plant = make_cell(capacity_ah=plant_ah)
    amps = 0.85 * plant_ah
    leg_s = 0.7 * 3600.0 / 0.85
    pieces = [np.zeros(1200)]
    for _ in range(cycles):
        pieces += [np.full(round(leg_s), -amps), np.zeros(1200), np.full(round(leg_s), amps),
                   np.zeros(1200)]
    current = np.concatenate(pieces)
    t = np.arange(current.size, dtype=float)
    truth = simulate_voltage(plant, t, current, 0.9, model="dpr")
    rng = np.random.default_rng(seed)
    return Recording(t, current + rng.normal(0, 0.01, t.size),
                     truth.voltage_v + rng.normal(0, 0.001, t.size), truth.soc, truth.up_v)


def learning_estimator(cell, learn: bool = True):
    import dataclasses

    from bms_node.estimation import Estimator, load_config

    config = load_config("ekf-dpr")
    config = dataclasses.replace(config, capacity=CapacitySettings() if learn else None)
    return Estimator(config, cell, soc0=0.5)


def test_the_filter_learns_an_aged_cells_capacity_and_its_soc_becomes_honest(cell):
    rec = cycled_recording(0.85 * cell.capacity_ah)
    learned, fixed = learning_estimator(cell), learning_estimator(cell, learn=False)
    dt = np.diff(rec.time_s, prepend=rec.time_s[0] - 1.0)
    ratios: dict[int, list[float]] = {id(learned): [], id(fixed): []}
    for k, (i, v, d) in enumerate(zip(rec.current_a, rec.voltage_v, dt, strict=True)):
        for est in (learned, fixed):
            e = est.step(float(i), float(v), float(d))
            if k > 3000:  # after the first rest and into the first discharge
                ratios[id(est)].append(abs(e.soc - rec.soc_true[k]) / e.soc_std)
    e = learned.last
    assert abs(e.capacity_ah - 0.85 * cell.capacity_ah) < 0.03 * cell.capacity_ah
    assert abs(e.capacity_ah - 0.85 * cell.capacity_ah) < 2.0 * e.capacity_std_ah
    assert fixed.last.capacity_ah == cell.capacity_ah and fixed.last.capacity_std_ah is None
    share = {key: float(np.mean(np.array(r) <= 2.0)) for key, r in ratios.items()}
    assert share[id(learned)] >= 0.9 > 0.5 >= share[id(fixed)]  # the fixed file: wrong
    assert max(ratios[id(learned)]) < 0.5 * max(ratios[id(fixed)])


def test_a_snapshot_resumes_the_learned_capacity_exactly(cell):
    rec = cycled_recording(0.85 * cell.capacity_ah, cycles=1)
    est = learning_estimator(cell)
    dt = np.diff(rec.time_s, prepend=rec.time_s[0] - 1.0)
    half = len(dt) * 3 // 4
    for i, v, d in zip(rec.current_a[:half], rec.voltage_v[:half], dt[:half], strict=True):
        est.step(float(i), float(v), float(d))
    assert est.last.capacity_ah != cell.capacity_ah  # learned before the snapshot
    copy = learning_estimator(cell)
    copy.restore(json.loads(json.dumps(est.snapshot())))
    for i, v, d in zip(rec.current_a[half:], rec.voltage_v[half:], dt[half:], strict=True):
        a, b = est.step(float(i), float(v), float(d)), copy.step(float(i), float(v), float(d))
        assert (a.soc, a.soc_std, a.capacity_ah) == (b.soc, b.soc_std, b.capacity_ah)
