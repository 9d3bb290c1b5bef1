"""The rise branch of the Eq. 6 wp law, fitted from constant-current runs.

In a constant-current run the law's rise branch ``dwp/dt = a·I² + b·I + c`` (I in C-rate)
is a constant rate r(I). Per run, wp is taken as 0 until the e30 window holds only the run's
current (``window_s`` after the step; before that the law's fall branches hold it at the
transient value) and then ``min(1, r·t)``; r is the rate whose open-loop DPR voltage
(given SOC, identified tables) fits the run's first ``score_s`` best. The polynomial is
then the least-squares fit of r against the run currents (runs whose best rate sits at
the search bound are left out: they cannot tell it). The law's thresholds and fall rates
are not identifiable from these tests and keep the paper's values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bms_node.identification.openloop import dpr_voltage
from bms_node.identification.search import minimize_log
from bms_node.identification.segments import IdentificationError, Run
from bms_node.model.params import CellParams

RATE_RANGE_PER_S = (1e-5, 1.0)


@dataclass(frozen=True)
class RunRate:
    """Best wp rise rate (1/s) of one run and the run's voltage errors (V) with it."""

    current_a: float
    rate_per_s: float
    rmse_v: float
    max_error_v: float
    rmse_thevenin_v: float
    time_s: np.ndarray = field(repr=False, default_factory=lambda: np.empty(0))
    measured_v: np.ndarray = field(repr=False, default_factory=lambda: np.empty(0))
    fitted_v: np.ndarray = field(repr=False, default_factory=lambda: np.empty(0))
    thevenin_v: np.ndarray = field(repr=False, default_factory=lambda: np.empty(0))


def _ramp(time_s: np.ndarray, start_s: float, rate: float) -> np.ndarray:
    return np.clip(rate * (time_s - start_s), 0.0, 1.0)


def fit_run(cell: CellParams, time_s: np.ndarray, current_a: np.ndarray, soc: np.ndarray,
            voltage_v: np.ndarray, run: Run, pre_s: float = 300.0,
            score_s: float = 1200.0, soc_range: tuple[float, float] = (0.05, 0.95)
            ) -> RunRate:
    """Best constant rise rate for one constant-current run: simulated from ``pre_s``
    before the run, scored over the run's first ``score_s`` (the transition), on samples
    whose SOC is inside ``soc_range`` (the steep OCV ends would dominate otherwise)."""
    dt = float(np.median(np.diff(time_s)))
    start = max(0, run.start - round(pre_s / dt))
    sl = slice(start, run.stop)
    t, i, s, v = time_s[sl], current_a[sl], soc[sl], voltage_v[sl]
    first = run.start - start
    scored = np.zeros(len(t), bool)
    scored[first:first + round(score_s / dt)] = True
    scored &= (s >= soc_range[0]) & (s <= soc_range[1])
    if not scored.any():
        raise IdentificationError(
            f"constant-current run at {run.current_a:.2f} A: no samples inside SOC "
            f"{soc_range} in its first {score_s:g} s to fit the wp rise rate")
    ramp_start = time_s[run.start] + cell.wp_law.window_s

    def model(rate: float) -> np.ndarray:
        return dpr_voltage(cell, t, i, s, _ramp(t, ramp_start, rate))[0]

    rate = minimize_log(lambda r: float(np.sum((model(r) - v)[scored] ** 2)),
                        *RATE_RANGE_PER_S)
    fitted, thevenin = model(rate), model(0.0)
    err = (fitted - v)[scored]
    return RunRate(run.current_a, rate, float(np.sqrt(np.mean(err**2))),
                   float(np.max(np.abs(err))),
                   float(np.sqrt(np.mean((thevenin - v)[scored] ** 2))),
                   t[scored] - time_s[run.start], v[scored], fitted[scored], thevenin[scored])


def at_bound(rate: RunRate) -> bool:
    """True if the run's best rate sits at the search range's end (the run cannot tell
    the rate: its fit does not improve inside the range)."""
    lo, hi = RATE_RANGE_PER_S
    return not lo * 1.01 < rate.rate_per_s < hi / 1.01


def fit_poly(rates: list[RunRate], capacity_ah: float,
             span_c: tuple[float, float] = (-4.0, 2.0)) -> tuple[float, float, float]:
    """(a, b, c) of ``r = a·I² + b·I + c`` (I in C-rate) by least squares over the runs
    whose rate is not at a search bound; with fewer than three such runs, fewer terms
    (c only, then b·I + c). A polynomial that is not positive everywhere over ``span_c``
    (the cell's current limits, C) and the runs' currents (a rise law that falls where the
    cell is driven) drops a term, down to the mean rate."""
    usable = [r for r in rates if not at_bound(r)]
    if not usable:
        raise IdentificationError("no constant-current run constrains the wp rise rate "
                                  "(every best rate is at the search range's end)")
    current_c = np.array([r.current_a for r in usable]) / capacity_ah
    rate = np.array([r.rate_per_s for r in usable])
    span = np.linspace(min(current_c.min(), span_c[0]), max(current_c.max(), span_c[1]), 121)
    for degree in range(min(2, len(usable) - 1), -1, -1):
        coef = np.polyfit(current_c, rate, degree)
        if degree == 0 or np.all(np.polyval(coef, span) > 0):
            break
    return tuple(float(x) for x in np.concatenate((np.zeros(2 - degree), coef)))  # type: ignore[return-value]
