"""The synthetic fleet's logs (:mod:`sim.fleet`): a log longer than its drive cycle repeats
the cycle with the vehicle's power scaled down, so an hour-long log of any drive stays
inside the cell's charge; a short log is the cycle's start, as before."""

from __future__ import annotations

import numpy as np
import pytest

from sim import fleet
from sim.scenario import make_recording

HOUR = 36_000  # samples at 10 Hz


@pytest.mark.parametrize("drive", fleet.DRIVES)
def test_an_hour_long_log_repeats_its_cycle_and_keeps_charge(drive):
    vehicle = fleet.Vehicle(drive, capacity_factor=0.8, resistance_factor=1.5, soc0_true=0.6,
                            noise_seed=1, layout="csv")
    assert len(make_recording(drive, noise=False)) < HOUR  # one cycle is shorter
    rec = fleet.simulate(vehicle, HOUR)
    assert len(rec) == HOUR
    assert np.all(np.diff(rec.time_s) > 0)
    # the most aged cell, the lowest start: still charged at the end, and discharged on
    assert 0.2 < float(rec.soc_true.min()) < 0.5
    assert rec.soc_true[-1] < rec.soc_true[0] - 0.1


def test_a_log_within_one_cycle_is_the_cycles_start():
    vehicle = fleet.Vehicle("udds", 0.9, 1.2, 0.8, 3, "csv")
    short = fleet.simulate(vehicle, 1500)
    longer = fleet.simulate(vehicle, 3000)
    np.testing.assert_array_equal(short.voltage_v, longer.voltage_v[:1500])
