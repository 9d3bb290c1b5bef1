"""SOC resolution per OCV band (identify's report): spans from the slope, flat bands, lines."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bms_node.identification.observability import format_resolution, soc_resolution
from bms_node.model import load_cell
from bms_node.resources import cell_path


def _cell_with_ocv(soc_axis, ocv_v):
    cell = load_cell(cell_path("lfp-8ah"))
    n = len(soc_axis)
    tables = {name: np.interp(soc_axis, cell.soc_axis, getattr(cell, name))
              for name in ("rb_ohm", "rpt_ohm", "cp_f")}
    rpc = np.stack([np.interp(soc_axis, cell.soc_axis, row) for row in cell.rpc_ohm])
    assert n == len(ocv_v)
    return dataclasses.replace(cell, soc_axis=np.asarray(soc_axis, float),
                               ocv_v=np.asarray(ocv_v, float), rpc_ohm=rpc, **tables)


def test_a_linear_ocv_gives_the_error_over_the_slope_in_every_band():
    cell = _cell_with_ocv([0.0, 1.0], [3.0, 3.1])  # 100 mV over SOC: 1 mV per % SOC
    rows = soc_resolution(cell, errors_v=(0.002, 0.005))
    assert len(rows) == 20
    for r in rows:
        assert r.ocv_rise_v == pytest.approx(0.005)
        assert r.open_soc == pytest.approx((0.02, 0.05))
    assert (rows[0].soc_low, rows[-1].soc_high) == (0.0, 1.0)


def test_a_flat_band_hides_everything_and_prints_all():
    cell = _cell_with_ocv([0.0, 0.4, 0.6, 1.0], [3.0, 3.2, 3.2, 3.4])
    rows = soc_resolution(cell, errors_v=(0.005,), bands=10)
    assert np.isinf(rows[4].open_soc[0]) and np.isinf(rows[5].open_soc[0])
    assert rows[0].open_soc[0] == pytest.approx(0.005 / 0.5)
    lines = format_resolution(rows, errors_v=(0.005,))
    assert "±5 mV" in lines[1]
    assert lines[2 + 4].split()[-1] == "all" and lines[2].split()[-2:] == ["1.0", "%"]


def test_the_shipped_cells_plateau_is_where_a_few_mv_hide_the_most():
    rows = soc_resolution(load_cell(cell_path("lfp-8ah")))
    worst = max(rows, key=lambda r: r.open_soc[1])
    assert 0.3 <= worst.soc_low <= 0.8  # the LFP plateau, not an end
    assert rows[0].open_soc[1] < 0.01 and rows[-1].open_soc[1] < 0.01
