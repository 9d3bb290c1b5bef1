"""The slow branch from long rests: recovered where the data have one, none where not."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bms_node.identification import slow as slow_fit
from bms_node.model import coulomb_count, simulate_voltage_given_soc
from bms_node.model.params import SlowBranch
from bms_node.recording import Recording
from sim import profiles


def steps_with_rests(capacity_ah: float) -> profiles.Profile:
    """0.5C steps of 10 % down from 90 %, each followed by 30 min at rest, then back up."""
    out = [profiles.rest(600.0)]
    for sign in (-1.0, 1.0):
        for _ in range(4):
            out += [profiles.constant(sign * 0.5 * capacity_ah, 720.0, "step"),
                    profiles.rest(1800.0)]
    return profiles.concatenate(out)


def series(cell, branch: SlowBranch | None, seed: int = 0) -> tuple[Recording, np.ndarray]:
    """A recording of ``cell`` with ``branch`` over :func:`steps_with_rests`, and its SOC."""
    profile = steps_with_rests(cell.capacity_ah)
    t, i = profile.time_s, profile.current_a
    soc = coulomb_count(cell, t, i, 0.9)
    v = simulate_voltage_given_soc(dataclasses.replace(cell, slow_branch=branch), t, i,
                                   soc).voltage_v
    v = v + np.random.default_rng(seed).normal(0.0, 1e-3, v.size)  # a 1 mV sensor
    return Recording(t, i, v), soc


@pytest.mark.parametrize("branch", [SlowBranch(3e-3, 500.0), SlowBranch(6e-3, 1500.0)])
def test_a_slow_branch_is_recovered_from_the_rests(true_cell, branch):
    rec, soc = series(true_cell, branch)
    fit = slow_fit.fit(true_cell, [rec], [soc], 0.05 * true_cell.capacity_ah)
    assert fit.branch is not None, fit.note
    assert fit.branch.r_ohm == pytest.approx(branch.r_ohm, rel=0.1)
    assert fit.branch.tau_s == pytest.approx(branch.tau_s, rel=0.1)
    assert fit.rests == 8 and fit.rms_after_v < 0.5 * fit.rms_before_v
    assert "slow branch: r " in fit.note


def test_no_slow_branch_where_the_data_have_none_or_no_long_rest(true_cell):
    rec, soc = series(true_cell, None)
    fit = slow_fit.fit(true_cell, [rec], [soc], 0.05 * true_cell.capacity_ah)
    assert fit.branch is None and "slow branch: none" in fit.note, fit.note
    rec, soc = series(true_cell, SlowBranch(3e-3, 500.0))
    keep = rec.time_s < 900.0  # the first 10 min rest and one step: no rest of >= 600 s after
    cut = Recording(rec.time_s[keep], rec.current_a[keep], rec.voltage_v[keep])
    fit = slow_fit.fit(true_cell, [cut], [soc[keep]], 0.05 * true_cell.capacity_ah)
    assert fit.branch is None and "no rest" in fit.note, fit.note
