"""The vectorized EKPF agrees with the bench's per-particle loop reference."""

from __future__ import annotations

import dataclasses

import numpy as np
from estimation_data import make_cell, model_recording

from bms_node.bench import LoopEKPF
from bms_node.estimation import load_config, make_estimator


def test_vectorized_ekpf_matches_loop_reference():
    cell = make_cell()
    cfg = load_config("ekpf-dpr")
    cfg = dataclasses.replace(cfg, particles=dataclasses.replace(
        cfg.particles, count=20, resample_threshold=0.9,
        initial_spread=0.5))  # spread-out cloud: resamples often
    # data from a different cell (OCV 15 mV higher): innovations beyond S drive the
    # adaptive bias, weights spread, resampling happens
    other = make_cell(ocv_v=cell.ocv_v + 0.015)
    rec = model_recording(other, duration_s=60.0, soc0=0.2)
    est, loop = make_estimator(cfg, cell, soc0=0.5, seed=4), LoopEKPF(cfg, cell, 0.5, 4)
    for i, v in zip(rec.current_a, rec.voltage_v, strict=True):
        e = est.step(i, v, 0.1)
        soc, std = loop.step(float(i), float(v), 0.1)
        np.testing.assert_allclose([e.soc, e.soc_std], [soc, std], rtol=1e-9, atol=1e-12)
    assert est.resample_count > 0
