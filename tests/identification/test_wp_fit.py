"""The wp rise polynomial stays a rise over the cell's current range."""

import numpy as np
import pytest

from bms_node.identification.wp_fit import RunRate, fit_poly


def rate(current_c: float, per_s: float) -> RunRate:
    return RunRate(current_c * 2.0, per_s, 0.0, 0.0, 0.0)


def test_a_line_that_would_fall_inside_the_current_limits_becomes_the_mean():
    """Real cell: 4.4e-4 /s at -1C, 2.5e-3 /s at +1C: the line is 0 at -1.4C, negative at
    the -4C limit, so the law would make wp fall in a steady 3C discharge."""
    runs = [rate(-1.0, 4.4e-4), rate(1.0, 2.5e-3)]
    a, b, c = fit_poly(runs, 2.0, (-4.0, 2.0))
    assert (a, b) == (0.0, 0.0) and c == pytest.approx(np.mean([4.4e-4, 2.5e-3]))
    a, b, c = fit_poly(runs, 2.0, (-1.0, 1.0))  # inside a narrower range the line is kept
    assert b == pytest.approx((2.5e-3 - 4.4e-4) / 2) and a == 0.0


def test_a_quadratic_that_stays_positive_is_kept():
    runs = [rate(i, 1e-3 + 2e-4 * i * i) for i in (-2.0, -1.0, 1.0, 2.0)]
    a, b, c = fit_poly(runs, 2.0)
    assert a == pytest.approx(2e-4) and c == pytest.approx(1e-3) and abs(b) < 1e-12
