"""identify recovers the parameters of data made by the estimator's own DPR model."""

import dataclasses

import numpy as np
import pytest

from bms_node.estimation import ohmic
from bms_node.identification.pipeline import Options, identify
from bms_node.identification.report import format_report
from bms_node.identification.segments import IdentificationError
from bms_node.model import lookup


@pytest.fixture(scope="module")
def result(model_data):
    return identify([model_data["ident-pulse"]], [model_data["ident-cc"]],
                    [model_data["ident-ocv"]], Options(soc0=1.0), report=False)


def test_capacity_and_ocv(result, true_cell):
    assert result.capacity_ah == pytest.approx(true_cell.capacity_ah, rel=1e-4)
    assert result.current_offset_a == pytest.approx(0.0, abs=1e-4)
    axis = result.cell.soc_axis
    want = lookup.ocv(true_cell, axis)
    np.testing.assert_allclose(result.cell.ocv_v, want, rtol=0.02)
    # inside the run the branch mean is exact to a fraction of a mV; at SOC 0 and 1 one
    # branch has only just started (no polarization yet), which leaves a few mV
    inner = (axis > 0.03) & (axis < 0.97)
    np.testing.assert_allclose(result.cell.ocv_v[inner], want[inner], atol=5e-4)


def test_pulse_parameters_within_two_percent(result, true_cell):
    assert len(result.pulse_fits) == 9
    for fit in result.pulse_fits:
        for name, got in (("rb", fit.rb_ohm), ("rpt", fit.rpt_ohm), ("cp", fit.cp_f)):
            want = float(getattr(lookup, name)(true_cell, fit.soc))
            assert got == pytest.approx(want, rel=0.02), (name, fit.soc)
        print(f"SOC {fit.soc:.3f}: rmse {fit.rmse_v * 1e3:.3f} mV")
        assert fit.rmse_v < 2e-3


def test_rpc_within_two_percent_where_measured(result, true_cell):
    assert [round(r.current_a) for r in result.rpc_rows] == [-16, -8, -4, 4, 8, 16]
    checked = 0
    for row in result.rpc_rows:
        want = lookup.rpc(true_cell, result.cell.soc_axis, np.full(41, row.current_a))
        np.testing.assert_allclose(row.rpc_ohm[row.covered], want[row.covered], rtol=0.02)
        checked += np.count_nonzero(row.covered)
    assert checked > 100


def test_wp_rise_rates_recovered(result, true_cell, rate_of):
    for run in result.run_rates:
        assert run.rate_per_s == pytest.approx(rate_of(true_cell, run.current_a), rel=0.05)
    fitted = result.cell.wp_law.rise_poly
    for current in (-16.0, -8.0, 8.0, 16.0):
        a, b, c = fitted
        i = current / 8.0
        assert (a * i + b) * i + c == pytest.approx(rate_of(true_cell, current), rel=0.05)


def test_a_current_sensor_offset_is_measured_and_removed_before_fitting(model_data, result):
    """+150 mA on every recording (rests read as 1.9 % of 1C, above the 1 % rest threshold):
    without the correction no pulse would be found; with it the fit matches the clean one."""
    offset_a = 0.15
    shifted = [dataclasses.replace(r, current_a=r.current_a + offset_a)
               for r in (model_data[n] for n in ("ident-pulse", "ident-cc", "ident-ocv"))]
    got = identify([shifted[0]], [shifted[1]], [shifted[2]], Options(soc0=1.0), report=False)
    assert got.current_offset_a == pytest.approx(offset_a, abs=1e-3)
    assert got.capacity_ah == pytest.approx(result.capacity_ah, rel=1e-3)
    assert len(got.pulse_fits) == len(result.pulse_fits)
    for name in ("ocv_v", "rb_ohm", "rpt_ohm", "cp_f"):
        np.testing.assert_allclose(getattr(got.cell, name), getattr(result.cell, name),
                                   rtol=0.01, err_msg=name)
    with pytest.raises(IdentificationError, match="current-sensor offset"):
        identify([shifted[0]], [shifted[1]], [shifted[2]],
                 Options(soc0=1.0, correct_offset=False), report=False)



def test_pulse_tests_without_a_sharp_step_leave_the_step_ratio_at_one(model_data, result,
                                                                      monkeypatch):
    """A slew-limited tester ramps each current change over many samples: no 0.1 s step
    reaches the threshold (step_ratio raises, as test_ohmic checks), so there is no ratio
    to store (1) and the report says so, instead of identify failing."""
    assert result.step_count > 100 and 0.9 < result.cell.rb_step_ratio < 1.1

    def no_step(recordings, min_step_v):
        raise ValueError("no current step")

    monkeypatch.setattr(ohmic, "step_ratio", no_step)
    ramped = identify([model_data["ident-pulse"]], [model_data["ident-cc"]],
                      [model_data["ident-ocv"]], Options(soc0=1.0), report=False)
    assert ramped.step_count == 0 and ramped.cell.rb_step_ratio == 1.0
    assert "rb_step_ratio 1 (online ohmic tracking" in format_report(ramped)


def test_the_report_ends_with_where_the_voltage_can_place_soc(result):
    """The identified cell's OCV per 5 % band, with the SOC 2 / 5 / 20 mV hide there."""
    lines = format_report(result).splitlines()
    start = next(k for k, line in enumerate(lines)
                 if line.startswith("where the voltage can place SOC"))
    assert len(lines) == start + 22  # the heading, the column names, twenty bands
    assert lines[start + 2].split()[0] == "0–5" and lines[-1].split()[0] == "95–100"
