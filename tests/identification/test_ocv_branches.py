"""OCV branches from one file or several, one direction only, and rests that are no branch."""

import numpy as np
import pytest

from bms_node.identification import ocv as ocv_mod
from bms_node.identification.segments import Detection, IdentificationError
from bms_node.recording import Recording
from sim import profiles

D = Detection()


@pytest.fixture(scope="module")
def low_rate(true_cell, make_model_recording):
    """The C/20 discharge-rest-charge run through the model (wp = 1 on the branches)."""
    return make_model_recording(true_cell, "ident-ocv")


def split(rec: Recording) -> tuple[Recording, Recording]:
    """The run cut into a discharge file and a charge file (each with its rests)."""
    middle = int(np.flatnonzero(rec.segment.astype(str) == "ocv_charge")[0])
    return rec.slice(0, middle), rec.slice(middle - 1, len(rec))


def branches(recs, capacity_ah=None):
    return {sign: ocv_mod.make_branch(rec, run)
            for sign, (rec, run) in ocv_mod.branch_runs(recs, capacity_ah, D).items()}


def test_two_files_give_what_one_file_gives(low_rate):
    one = branches([low_rate])
    two = branches(list(split(low_rate)))
    assert sorted(one) == sorted(two) == [-1, 1]
    assert ocv_mod.capacity_from_branches(two) == pytest.approx(
        ocv_mod.capacity_from_branches(one), rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(ocv_mod.OcvModel(two).curve(0.0, 0.0).ocv_v,
                               ocv_mod.OcvModel(one).curve(0.0, 0.0).ocv_v, atol=1e-9)
    # the files in the other order, and the discharge file alone
    assert sorted(branches(list(split(low_rate))[::-1])) == [-1, 1]
    assert sorted(branches([split(low_rate)[0]])) == [-1]


def test_a_rest_is_never_a_branch():
    """A C/20 discharge then a 4 h rest whose sensor reads +3 mA (charge-signed, longer than
    any low-rate threshold): the rest is no charge branch, and a rest-only file names
    itself in the error."""
    c = 2.3
    p = profiles.concatenate([profiles.rest(600), profiles.constant(-0.05 * c, 20 * 3600,
                                                                    "d"),
                              profiles.rest(4 * 3600)])
    t, i = p.time_s[::10], p.current_a[::10] + 3e-3  # 1 s samples
    v = 3.3 + 0.1 * np.cumsum(i) / (c * 3600)
    rec = Recording(t, i, v, source="dis.csv")
    found = ocv_mod.branch_runs([rec], None, D)
    assert list(found) == [-1]
    capacity, offset = ocv_mod.capacity_from_branches(
        {-1: ocv_mod.make_branch(*found[-1])})
    assert capacity == pytest.approx(20 * 0.05 * c - 20 * 3e-3, rel=1e-3) and offset is None
    rest_only = rec.slice(len(rec) - 4 * 3600, len(rec))
    assert ocv_mod.branch_runs([rest_only], None, D) == {}
    with pytest.raises(IdentificationError, match=r"^dis\.csv: no low-rate OCV branch"):
        ocv_mod.require_branches([rest_only], {})


def test_one_branch_midline_is_the_branch_less_drop_and_half_gap(low_rate, true_cell):
    """On the charge branch alone: midline = branch − I·R − h (the charge side is above)."""
    charge = branches([split(low_rate)[1]])
    model = ocv_mod.OcvModel(charge)
    assert model.one_branch == 1
    r = np.full(len(ocv_mod.FINE_SOC), 0.02)
    mid = model.midline(r, 0.015)
    np.testing.assert_allclose(mid, charge[1].voltage_v - charge[1].current_a * 0.02 - 0.015)
    both = ocv_mod.OcvModel(branches([low_rate]))
    # the model's branches differ only by their resistive drop: no hysteresis
    inner = (ocv_mod.FINE_SOC > 0.1) & (ocv_mod.FINE_SOC < 0.9)
    resistance = np.interp(ocv_mod.FINE_SOC, true_cell.soc_axis,
                           true_cell.rb_ohm + true_cell.rpc_ohm[3])
    assert both.half_gap_from_branches(resistance) < 1e-3
    assert float(np.median(both.raw_half_gap_v()[inner])) > 5e-3  # the drop is there


def test_discharge_branch_alone_lies_below_the_midline(low_rate):
    """The discharge branch alone: midline = branch + |I|·R + h."""
    discharge = branches([split(low_rate)[0]])
    model = ocv_mod.OcvModel(discharge)
    assert model.one_branch == -1 and discharge[-1].current_a < 0
    mid = model.midline(0.02, 0.015)
    np.testing.assert_allclose(mid, discharge[-1].voltage_v
                               + abs(discharge[-1].current_a) * 0.02 + 0.015)
    assert "discharge branch only" in model.curve(0.02, 0.015).method
