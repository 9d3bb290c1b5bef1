"""Table interpolation and derivatives."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.model import lookup


def test_ocv_interpolates_linearly_and_clamps(cell):
    np.testing.assert_allclose(lookup.ocv(cell, [0.05, 0.3, 0.5, -0.1, 1.2]),
                               [3.05, 3.25, 3.3, 2.9, 3.5])


def test_ocv_slope_is_exact_derivative_of_interpolant(cell):
    soc = np.array([0.05, 0.3, 0.7, 0.95])
    np.testing.assert_allclose(lookup.docv_dsoc(cell, soc), [3.0, 0.25, 0.1, 1.6])
    h = 1e-7
    numeric = (lookup.ocv(cell, soc + h) - lookup.ocv(cell, soc - h)) / (2 * h)
    np.testing.assert_allclose(lookup.docv_dsoc(cell, soc), numeric, rtol=1e-6)
    # on a knot: the right-hand segment; on the axis ends: one-sided; outside: zero
    np.testing.assert_allclose(lookup.docv_dsoc(cell, [0.1, 0.0, 1.0, -0.01, 1.01]),
                               [0.25, 3.0, 1.6, 0.0, 0.0])


def test_rb_slope(cell):
    np.testing.assert_allclose(lookup.drb_dsoc(cell, [0.05, 0.3]), [-0.02, -0.00125])


def test_rpc_bilinear_sign_respecting_and_clamped(cell):
    # rows: -16 A: 7 mΩ, -4 A: 9 mΩ, +4 A: 10 mΩ, +16 A: 8 mΩ
    currents = np.array([-40.0, -16.0, -10.0, -4.0, -1.0, 0.0, 1.0, 4.0, 10.0, 16.0, 99.0])
    expected = [0.007, 0.007, 0.008, 0.009, 0.009, 0.0095, 0.010, 0.010, 0.009, 0.008, 0.008]
    np.testing.assert_allclose(lookup.rpc(cell, np.full(len(currents), 0.5), currents),
                               expected)
    for c, e in zip(currents, expected, strict=True):
        assert lookup.rpc(cell, 0.5, float(c)) == pytest.approx(e)


def test_rpc_interpolates_in_soc(cell):
    table = np.array([[1, 2, 3, 4, 5], [2, 3, 4, 5, 6], [3, 4, 5, 6, 7], [4, 5, 6, 7, 8]],
                     dtype=float) * 1e-3
    from model_cells import make_cell
    c = make_cell(rpc_ohm=table)
    # SOC 0.3 is halfway between knots 0.1 and 0.5 (columns 1, 2); I = 10 A halfway 4..16 A
    assert lookup.rpc(c, 0.3, 10.0) == pytest.approx(0.5 * (4.5e-3 + 5.5e-3))
    assert lookup.rpc(c, np.array([0.3]), np.array([10.0]))[0] == pytest.approx(5e-3)
