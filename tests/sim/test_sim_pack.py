"""The simulated pack: seeded spread within bounds, the weak cell, one current."""

from __future__ import annotations

import numpy as np
import pytest

from sim.pack import PackSpread, draw_cells, simulate_pack


def test_spread_is_seeded_and_within_bounds():
    a, b = draw_cells(96, 0.9, seed=4), draw_cells(96, 0.9, seed=4)
    np.testing.assert_array_equal(a.capacity_factor, b.capacity_factor)
    assert np.all(np.abs(a.capacity_factor - 1.0) <= 0.03)
    assert np.all(np.abs(a.resistance_factor - 1.0) <= 0.10)
    assert np.all(np.abs(a.soc0 - 0.9) <= 0.03)
    assert np.ptp(a.capacity_factor) > 0.03  # it does spread
    assert not np.array_equal(a.soc0, draw_cells(96, 0.9, seed=5).soc0)


def test_the_weak_cell_empties_first_on_a_discharge():
    cells = draw_cells(8, 0.9, seed=1, spread=PackSpread(weak_cell=5))
    pack = simulate_pack("udds", cells, seed=1)
    assert pack.voltage_v.shape == pack.soc_true.shape == (len(pack.time_s), 8)
    assert int(np.argmin(pack.soc_true[-1])) == 5
    # one current for all: each cell's charge moved is the same, its SOC change ∝ 1/capacity
    drop = pack.soc_true[0] - pack.soc_true[-1]
    np.testing.assert_allclose(drop * cells.capacity_factor, drop[0] * cells.capacity_factor[0],
                               rtol=1e-9)
    single = pack.cell(5)
    assert single.voltage_v[0] == pack.voltage_v[0, 5]


def test_bad_pack_is_refused():
    with pytest.raises(ValueError, match="at least 1 cell"):
        draw_cells(0, 0.5, seed=0)
    with pytest.raises(ValueError, match=r"weak cell 9 outside 0\.\.3"):
        draw_cells(4, 0.5, seed=0, spread=PackSpread(weak_cell=9))
