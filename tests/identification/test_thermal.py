"""Identification across temperatures: grouping by temperature, and a known cell over
temperature recovered from its own model's tests at three temperatures."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bms_node.identification.pipeline import Options
from bms_node.identification.segments import IdentificationError
from bms_node.identification.thermal import (
    format_thermal_report,
    groups,
    identify_over_temperature,
)
from bms_node.model.temperature import TemperatureAxis, cell_at
from bms_node.recording import Recording

TEMPS = (0.0, 25.0, 45.0)
RB, RP, TAU, RPC = (2.2, 1.0, 0.45), (3.0, 1.0, 0.4), (1.3, 1.0, 0.85), (6.0, 1.0, 0.3)


def at(rec: Recording, temperature_c: float) -> Recording:
    return replace(rec, temperature_c=np.full(len(rec), temperature_c),
                   source=f"{rec.source}@{temperature_c:g}")


def test_groups_by_median_temperature_and_refuses_a_mix(model_data):
    pulse, cc = model_data["ident-pulse"], model_data["ident-cc"]
    found = groups({"pulse": [at(pulse, 0.4), at(pulse, 25.0)],
                    "cc": [at(cc, 1.5), at(cc, 24.0)], "drive": []})
    assert [t for t, _ in found] == [0.4, 25.0]
    assert [len(g["cc"]) for _, g in found] == [1, 1]
    assert groups({"pulse": [pulse], "cc": [cc], "drive": []}) == []
    with pytest.raises(IdentificationError, match="no temperature_c column"):
        groups({"pulse": [at(pulse, 0.0)], "cc": [cc], "drive": []})


@pytest.fixture(scope="module")
def over(true_cell, make_model_recording):
    truth = replace(true_cell, temperature=TemperatureAxis(
        np.array(TEMPS), 25.0, np.array(RB), np.array(RP), np.array(TAU),
        np.repeat(np.array(RPC)[:, None], len(true_cell.rpc_ohm), axis=1)))
    grouped_recs = {}
    for t in TEMPS:
        cell = cell_at(truth, t)
        grouped_recs[t] = {name: at(make_model_recording(cell, name), t)
                           for name in ("ident-pulse", "ident-cc", "ident-ocv")}
    grouped = groups({"pulse": [g["ident-pulse"] for g in grouped_recs.values()],
                      "cc": [g["ident-cc"] for g in grouped_recs.values()], "drive": []})
    return identify_over_temperature(grouped, [grouped_recs[25.0]["ident-ocv"]], Options())


def test_the_factors_of_a_known_cell_are_recovered(over):
    axis = over.cell.temperature
    assert axis is not None and axis.reference_c == 25.0
    np.testing.assert_allclose(axis.rb_factor, RB, rtol=0.03)
    np.testing.assert_allclose(axis.rp_factor, RP, rtol=0.05)
    np.testing.assert_allclose(axis.tau_factor, TAU, rtol=0.05)
    np.testing.assert_allclose(axis.rpc_factor, np.repeat(np.array(RPC)[:, None],
                                                          axis.rpc_factor.shape[1], axis=1),
                               rtol=0.05)
    assert len(axis.bias_std_v) == 3 and over.cell.model_error is not None
    ratio = [p.pulse_resistance_model_ohm / p.pulse_resistance_data_ohm for p in over.points]
    np.testing.assert_allclose(ratio, 1.0, rtol=0.03)


def test_the_report_lists_every_temperature(over):
    text = format_thermal_report(over)
    for t in TEMPS:
        assert f"\n  {t:8.1f} " in text
    assert "left out" in text
