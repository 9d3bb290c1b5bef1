"""The hysteresis side of a recording, and the half-gap from one OCV branch and the pulse
tests' long rests (no drive)."""

import dataclasses

import numpy as np
import pytest

from bms_node.identification import hysteresis
from bms_node.identification.pipeline import Options, identify
from bms_node.model import coulomb_count, lookup, simulate_voltage_given_soc
from bms_node.recording import Recording
from sim import profiles

from protocols import cc_steps, pulse_steps

HALF_GAP_V = 0.015


def test_side_flips_after_five_percent_the_other_way():
    """1 Ah cell, 1 s samples: a 20 % discharge (side -1 once 5 % is out; before that the
    side it came from, +1), 3 % regen pulses (stays -1), then a 10 % charge (+1 after 5 %)."""
    current = np.concatenate([np.full(720, -1.0), np.full(108, 1.0), np.full(300, -1.0),
                              np.full(360, 1.0)])
    t = np.arange(len(current), dtype=float)
    side = hysteresis.side(t, current, 1.0)
    assert np.all(side[:170] == 1) and np.all(side[190:1150] == -1)
    assert np.all(side[-100:] == 1)
    assert np.all(hysteresis.side(t[:100], current[:100], 1.0) == 1)  # never 5 %: opposite


def with_half_gap(cell, profile, soc0: float, source: str) -> Recording:
    soc = coulomb_count(cell, profile.time_s, profile.current_a, soc0)
    v = simulate_voltage_given_soc(cell, profile.time_s, profile.current_a, soc).voltage_v
    side = hysteresis.side(profile.time_s, profile.current_a, cell.capacity_ah)
    return Recording(profile.time_s, profile.current_a, v + side * HALF_GAP_V, soc,
                     source=source)


def test_one_branch_and_pulse_rests_give_the_half_gap(true_cell):
    """The own DPR model with Rp,c = Rp,t and a 15 mV half-gap: a C/20 charge branch, a
    discharge pulse test (its 1200 s rests sit on the discharge side) and a ±1C CC pair."""
    cell = dataclasses.replace(true_cell, rpc_ohm=np.tile(true_cell.rpt_ohm, (6, 1)))
    c = cell.capacity_ah
    pulse, cc = pulse_steps(c), cc_steps(c)
    branch = profiles.concatenate([profiles.rest(600), profiles.constant(0.05 * c, 72000, "c"),
                                   profiles.rest(600)])
    branch = dataclasses.replace(branch, time_s=branch.time_s[::50],
                                 current_a=branch.current_a[::50], segment=branch.segment[::50])
    recs = [with_half_gap(cell, profiles.concatenate(pulse), 0.9, "pulse.csv"),
            with_half_gap(cell, profiles.concatenate(cc), 0.9, "cc.csv"),
            with_half_gap(cell, branch, 0.0, "ocv_charge.csv")]
    result = identify([recs[0]], [recs[1]], [recs[2]], Options(soc0=0.9), report=False)
    assert "pulse tests' long rests" in result.half_gap_how
    assert float(result.cell.ocv_hysteresis_v) == pytest.approx(HALF_GAP_V, abs=1.5e-3)
    axis = result.cell.soc_axis
    inner = (axis >= 0.2) & (axis <= 0.9)
    np.testing.assert_allclose(result.cell.ocv_v[inner], lookup.ocv(cell, axis[inner]),
                               atol=2.5e-3)
