"""The filters take their model-error figures from the cell file (noise_source: cell)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import yaml
from estimation_data import make_cell, model_recording

from bms_node.estimation import Estimator, EstimatorConfigError, load_config
from bms_node.estimation.config import config_from_dict
from bms_node.estimation.kernel import PackEstimator
from bms_node.estimation.noise import SlowError, describe, resolve
from bms_node.model.params import ModelError
from bms_node.resources import estimator_path

ERROR = ModelError(
    bias_std_v=np.array([[0.03, 0.03, 0.2], [0.003, 0.01, 0.2], [0.03, 0.03, 0.2]]),
    soc_edges=np.array([0.0, 0.1, 0.9, 1.0]), current_edges_c=np.array([0.0, 0.25, 0.75]),
    bias_tau_s=4000.0, bias_soc_length=2.0, current_tau_s=120.0, voltage_std_v=0.0015,
    window_s=30.0, scored=("check x.csv (out of sample)",))


def cell_noise(name: str = "ekpf-dpr"):
    """A shipped configuration with ``noise_source: cell``."""
    return dataclasses.replace(load_config(name), noise_source="cell")


def cell_with_error():
    return dataclasses.replace(make_cell(), model_error=ERROR)


def test_noise_source_is_read_and_old_configs_take_their_own():
    data = yaml.safe_load(estimator_path("ekpf-dpr").read_text())
    data["noise_source"] = "cell"
    assert config_from_dict(data).noise_source == "cell"
    del data["noise_source"]
    assert config_from_dict(data).noise_source == "config"
    data["noise_source"] = "sometimes"
    with pytest.raises(EstimatorConfigError, match=r"noise_source.*cell, config"):
        config_from_dict(data, "x.yaml")


def test_resolve_takes_the_identified_figures_only_where_it_should():
    cfg = cell_noise()
    got = resolve(cfg, cell_with_error())
    assert (got.bias_tau_s, got.bias_soc_length, got.voltage_std_v) == (4000.0, 2.0, 0.0015)
    assert resolve(cfg, make_cell()) is cfg  # no model_error: the fallback
    off = dataclasses.replace(cfg, noise_source="config")
    assert resolve(off, cell_with_error()) is off
    thevenin = dataclasses.replace(cfg, model="thevenin")
    assert resolve(thevenin, cell_with_error()) is thevenin  # identified for the DPR model
    assert "model_error" in describe(cfg, cell_with_error())
    assert "has no model_error" in describe(cfg, make_cell())


def test_without_model_error_the_run_is_the_configurations_bit_for_bit():
    cell = make_cell()
    rec = model_recording(cell, duration_s=300.0)
    cfg = cell_noise()
    a = Estimator(cfg, cell, soc0=0.4)
    b = Estimator(dataclasses.replace(cfg, noise_source="config"), cell, soc0=0.4)
    for i, v in zip(rec.current_a.tolist(), rec.voltage_v.tolist(), strict=True):
        assert a.step(i, v, 0.1) == b.step(i, v, 0.1)


def test_the_slow_error_follows_the_operating_point():
    cfg = resolve(cell_noise(), cell_with_error())
    slow = SlowError(cfg, cell_with_error())
    std, rise = slow.step(0.0, 0.1, np.array([0.5]))
    assert std[0] == pytest.approx(0.003) and rise[0] == 0.0  # a start: no rise
    for _ in range(3000):  # 300 s at 2C: the effective current passes 0.75C
        std, rise = slow.step(-16.0, 0.1, np.array([0.5]))
    assert std[0] == pytest.approx(0.2)
    for _ in range(3000):  # back at rest: σ falls again, never a negative rise
        std, rise = slow.step(0.0, 0.1, np.array([0.5]))
        assert rise[0] >= 0.0
    assert std[0] == pytest.approx(0.003)


def test_a_high_rate_the_model_is_bad_at_leaves_the_soc_honest():
    # the voltage reads 80 mV low at 2C (a diffusion limit the model does not have): with
    # the identified 200 mV at such rates (the run's 2C / 1C / rest cycles keep the
    # effective current near 1C), the estimate stays within 2σ; with the plateau's 3 mV
    # everywhere it is confidently wrong
    cell = cell_with_error()
    flat = dataclasses.replace(cell, model_error=dataclasses.replace(
        ERROR, bias_std_v=np.full_like(ERROR.bias_std_v, 0.003)))
    rec = model_recording(make_cell(), duration_s=600.0, soc0=0.5)
    low = rec.voltage_v - np.where(np.abs(rec.current_a) > 12.0, 0.08, 0.0)
    worst = {}
    for name, c in (("identified", cell), ("flat", flat)):
        est = Estimator(cell_noise(), c, soc0=float(rec.soc_true[0]))
        z = [abs(est.step(i, v, 0.1).soc - s) / est.last.soc_std  # type: ignore[union-attr]
             for i, v, s in zip(rec.current_a.tolist(), low.tolist(), rec.soc_true.tolist(),
                                strict=True)]
        worst[name] = max(z)
    assert worst["identified"] <= 2.0 < 3.0 < worst["flat"]


def test_snapshot_keeps_the_slow_error_state():
    cell = cell_with_error()
    rec = model_recording(make_cell(), duration_s=120.0)
    a = Estimator(cell_noise(), cell, soc0=0.4, seed=5)
    for k in range(600):
        a.step(rec.current_a[k], rec.voltage_v[k], 0.1)
    snap = json.loads(json.dumps(a.snapshot()))
    assert snap["slow_error"]["started"] is True
    b = Estimator(cell_noise(), cell, soc0=0.9, seed=99)
    b.restore(snap)
    for k in range(600, 1200):
        assert a.step(rec.current_a[k], rec.voltage_v[k], 0.1) == b.step(
            rec.current_a[k], rec.voltage_v[k], 0.1)
    snap["slow_error"]["std_v"] = [-1.0]
    with pytest.raises(ValueError, match="slow_error"):
        b.restore(snap)


def test_the_pack_takes_the_same_noise_per_cell():
    two_bands = dataclasses.replace(ERROR, soc_edges=np.array([0.0, 0.4, 1.0]),
                                    bias_std_v=ERROR.bias_std_v[:2])
    cell = dataclasses.replace(make_cell(), model_error=two_bands)
    pack = PackEstimator(cell_noise(), cell, cells=2, soc0=[0.02, 0.9])
    out = pack.step(0.0, [3.0, 3.34], 0.1)
    assert out.soc[0] < 0.4 < out.soc[1]
    np.testing.assert_allclose(pack._noise.std_v, [0.03, 0.003])  # each cell its own band
