import numpy as np
import pytest

from bms_node.recording import read_csv
from sim.scenario import export_csv, make_recording
from sim.sensor import Sensor, SensorParams


def test_noise_offset_and_quantization():
    truth = make_recording("rest", soc0=0.5, noise=False, duration_s=2000)
    measured = Sensor(seed=3).apply(truth)
    di = measured.current_a - truth.current_a
    dv = measured.voltage_v - truth.voltage_v
    assert np.mean(di) == pytest.approx(5e-3, abs=1e-3)
    assert np.std(di) == pytest.approx(10e-3, rel=0.05)
    assert np.std(dv) == pytest.approx(1e-3, rel=0.1)
    np.testing.assert_allclose(measured.current_a * 1000, np.round(measured.current_a * 1000),
                               atol=1e-6)
    np.testing.assert_allclose(measured.voltage_v * 1000, np.round(measured.voltage_v * 1000),
                               atol=1e-6)
    np.testing.assert_array_equal(measured.soc_true, truth.soc_true)


def test_seeded_and_per_sample_equals_whole():
    truth = make_recording("pulse", soc0=0.5, noise=False, c_rate=2)
    whole = Sensor(seed=7).apply(truth)
    sensor = Sensor(seed=7)
    per_sample = [sensor.measure(i, v) for i, v in zip(truth.current_a, truth.voltage_v,
                                                         strict=True)]
    np.testing.assert_array_equal(np.array(per_sample), np.column_stack(
        [whole.current_a, whole.voltage_v]))
    other = Sensor(seed=8).apply(truth)
    assert not np.array_equal(other.voltage_v, whole.voltage_v)


def test_zero_noise_params_only_quantize():
    p = SensorParams(current_noise_a=0, current_offset_a=0, voltage_noise_v=0)
    assert Sensor(p).measure(1.23456, 3.21987) == (1.235, 3.220)


def test_export_csv_round_trip(tmp_path):
    rec = export_csv("pulse", tmp_path / "p.csv", soc0=0.5, seed=1, c_rate=-1)
    back = read_csv(tmp_path / "p.csv")
    np.testing.assert_allclose(back.current_a, rec.current_a, atol=1e-9)
    np.testing.assert_allclose(back.voltage_v, rec.voltage_v, atol=1e-9)
    np.testing.assert_allclose(back.soc_true, rec.soc_true, atol=1e-6)
    assert list(back.segment[:3]) == ["rest"] * 3


def test_export_and_plot_commands(tmp_path):
    from sim import export, plot

    assert export.main(["rest", str(tmp_path / "r.csv"), "--option", "duration_s=5"]) == 0
    assert len(read_csv(tmp_path / "r.csv")) == 50
    assert export.main(["cc", str(tmp_path / "x.csv"), "--option", "c_rate=-2"]) == 2
    assert plot.main(["pulse", str(tmp_path / "p.png"), "--option", "c_rate=1"]) == 0
    assert (tmp_path / "p.png").stat().st_size > 10_000
