"""The ``model_error`` section of a cell file: round trip, old files, errors naming the key."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import yaml
from model_cells import make_cell

from bms_node.model import CellFileError, dump_cell, load_cell, to_dict
from bms_node.model.error import bias_std_at, effective_current_c, effective_current_step
from bms_node.model.params import ModelError


def error(**changes: object) -> ModelError:
    base = ModelError(
        bias_std_v=np.array([[0.05, 0.08], [0.004, 0.03], [0.02, 0.02]]),
        soc_edges=np.array([0.0, 0.1, 0.9, 1.0]), current_edges_c=np.array([0.0, 1.0]),
        bias_tau_s=3000.0, bias_soc_length=0.3, current_tau_s=200.0, voltage_std_v=0.002,
        window_s=30.0, scored=("check drive.csv (out of sample)",))
    return dataclasses.replace(base, **changes)


def test_round_trip(tmp_path):
    cell = dataclasses.replace(make_cell(), model_error=error())
    dump_cell(cell, tmp_path / "c.yaml")
    back = load_cell(tmp_path / "c.yaml")
    assert back.model_error is not None
    assert to_dict(back) == to_dict(cell)
    np.testing.assert_array_equal(back.model_error.bias_std_v, cell.model_error.bias_std_v)


def test_a_file_without_it_loads_with_none(tmp_path):
    data = to_dict(make_cell())
    assert "model_error" not in data
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(data))
    assert load_cell(tmp_path / "old.yaml").model_error is None


@pytest.mark.parametrize(("edit", "key", "words"), [
    (lambda m: m.update(bias_tau_s=0.0), "model_error.bias_tau_s", "must be > 0"),
    (lambda m: m.pop("current_tau_s"), "model_error", "current_tau_s"),
    (lambda m: m.update(soc_edges=[0.1, 0.9, 1.0]), "model_error.soc_edges", "from 0 to 1"),
    (lambda m: m.update(soc_edges=[0.0, 0.5, 0.5, 1.0]), "model_error.soc_edges",
     "strictly increasing"),
    (lambda m: m.update(current_edges_c=[0.5, 1.0]), "model_error.current_edges_c",
     "start at 0"),
    (lambda m: m["bias_std_v"].pop(), "model_error.bias_std_v", "expected 3 rows"),
    (lambda m: m["bias_std_v"][1].append(0.1), "model_error.bias_std_v[1]",
     "one per current band"),
    (lambda m: m["bias_std_v"][2].__setitem__(0, -0.01), "model_error.bias_std_v[2][0]",
     "negative"),
    (lambda m: m.update(scored="lab"), "model_error.scored", "list of strings"),
])
def test_bad_sections_name_the_key(tmp_path, edit, key, words):
    data = copy.deepcopy(to_dict(dataclasses.replace(make_cell(), model_error=error())))
    edit(data["model_error"])
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CellFileError) as info:
        load_cell(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and key in message and words in message


def test_bias_std_at_takes_the_band_and_clamps():
    e = error()
    assert bias_std_at(e, 0.05, 0.5) == pytest.approx(0.05)
    assert bias_std_at(e, 0.05, 3.0) == pytest.approx(0.08)  # the last band is open
    assert bias_std_at(e, 0.5, 0.2) == pytest.approx(0.004)
    assert bias_std_at(e, 1.2, 0.0) == pytest.approx(0.02)  # beyond the axis: the end band
    np.testing.assert_allclose(bias_std_at(e, np.array([0.5, 0.95]), np.array([2.0, 0.0])),
                               [0.03, 0.02])


def test_effective_current_is_the_same_low_pass_online_and_over_a_recording():
    t = np.arange(0.0, 600.0, 0.5)
    current = np.where(t < 100.0, -16.0, 0.0)
    batch = effective_current_c(t, current, 8.0, 200.0)
    online = [abs(current[0]) / 8.0]
    for k in range(1, len(t)):
        online.append(float(effective_current_step(online[-1], current[k], 8.0, 0.5, 200.0)))
    np.testing.assert_allclose(batch, online, rtol=1e-12)
    assert batch[199] == pytest.approx(2.0)  # 2C held
    assert batch[-1] == pytest.approx(2.0 * np.exp(-(t[-1] - t[199]) / 200.0), rel=1e-3)
