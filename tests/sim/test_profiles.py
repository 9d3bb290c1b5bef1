import numpy as np
import pytest

from sim import profiles
from sim.cell import simulate


def test_validation_profile_shape_and_soc_cycle():
    p = profiles.build("validation")
    assert np.allclose(np.diff(p.time_s), 0.1) and p.time_s[0] == 0
    assert len(p) == 4 * (1620 + 1369 + 1200 + 1369 + 300 + 620) * 10
    rec = simulate(p, 0.1)
    n = len(p) // 4
    for cycle in range(4):
        soc = rec.soc_true[cycle * n:(cycle + 1) * n]
        assert soc.min() > 0.05 and soc.max() < 0.85
        assert soc[-1] == pytest.approx(0.1, abs=0.005)


def test_udds_removes_forty_percent_within_limits():
    udds = profiles.build("udds")
    net_ah = np.sum(udds.current_a) * 0.1 / 3600
    assert net_ah == pytest.approx(-3.2, rel=1e-9)
    assert udds.current_a.min() > -32.0 and udds.current_a.max() < 16.0  # 4C / 2C
    assert np.count_nonzero(udds.current_a > 0) > 100  # regen happens


def test_other_cycles_use_same_vehicle_scale():
    assert profiles.build("us06").current_a.min() < -20
    assert len(profiles.build("hwfet")) == 7650


def test_ident_pulse_has_all_pulses_net_zero():
    p = profiles.build("ident-pulse")
    labels = set(p.segment)
    for rate in ("0.5", "1", "2", "3"):
        assert f"pulse_discharge_{rate}c" in labels and f"pulse_charge_{rate}c" in labels
    pulses = np.char.startswith(p.segment.astype(str), "pulse")
    assert abs(np.sum(p.current_a[pulses])) < 1e-9
    rec = simulate(p, 1.0)
    assert rec.soc_true.min() == pytest.approx(0.1 - 0.025, abs=1e-3)


def test_ident_cc_and_ocv_stay_in_range():
    for name in ("ident-cc", "ident-ocv"):
        rec = simulate(profiles.build(name), 1.0)
        assert rec.soc_true.min() >= 0 and rec.soc_true.max() <= 1
    ocv = profiles.build("ident-ocv")
    assert np.count_nonzero(ocv.segment == "ocv_discharge") == 20 * 3600 * 10


def test_bad_names_and_options():
    with pytest.raises(ValueError, match="unknown profile 'nope'"):
        profiles.build("nope")
    with pytest.raises(ValueError, match="exactly one of c_rate or current_a"):
        profiles.build("cc")
    with pytest.raises(ValueError, match="bad option"):
        profiles.build("cc", c_rate=1, colour="red")
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="park_s must be finite and >= 0"):
            profiles.build("udds", park_s=bad)


def test_park_appends_zero_current_after_the_profile():
    drive = profiles.build("udds")
    parked = profiles.build("udds", park_s=600.0)
    n = len(drive.time_s)
    assert len(parked.time_s) == n + 6000
    np.testing.assert_array_equal(parked.current_a[:n], drive.current_a)
    assert np.all(parked.current_a[n:] == 0.0) and set(parked.segment[n:]) == {"park"}
    np.testing.assert_allclose(np.diff(parked.time_s), profiles.DT_S)  # one time base
    assert profiles.build("udds", park_s=0.0).time_s.shape == drive.time_s.shape
    truth = simulate(parked, 0.9)
    assert np.all(truth.soc_true[n:] == truth.soc_true[n])  # parked: no charge moves
