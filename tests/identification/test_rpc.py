"""Rp,c rows from runs that reach only part of the SOC range: positive and finite."""

import numpy as np

from bms_node.identification import rpc

AXIS = np.linspace(0.0, 1.0, 41)


def test_partial_coverage_holds_the_nearest_measured_value_never_zero():
    """A 2C discharge from 100 % that collapses at 31 % SOC: Eq. 3 values run negative in
    the collapse (OCV ahead of the voltage). The points it reaches are measured; the rest
    hold the nearest good value (Rp,t shape at most ×2), none is 0, negative or NaN."""
    soc = np.linspace(1.0, 0.31, 5000)
    values = 0.02 + 0.01 * (soc - 0.31)
    values[soc < 0.36] = -0.05  # the collapse
    shape = 0.01 * (1.0 + 40.0 * np.exp(-AXIS / 0.05))  # pulse Rp,t: 40× at SOC 0
    row = rpc.table_row(soc, values, AXIS, -4.6, 0.0125, "cc_2C.csv", shape)
    assert np.all(np.isfinite(row.rpc_ohm)) and np.all(row.rpc_ohm > 0)
    assert not row.covered[AXIS < 0.36].any() and row.covered[AXIS > 0.4].all()
    nearest = row.rpc_ohm[np.flatnonzero(row.covered)[0]]
    low = row.rpc_ohm[AXIS < 0.3]
    assert np.all(low >= 0.5 * nearest) and np.all(low <= 2.0 * nearest)
    np.testing.assert_allclose(row.rpc_ohm[row.covered], 0.02 + 0.01 * (AXIS[row.covered]
                                                                        - 0.31), rtol=1e-6)
