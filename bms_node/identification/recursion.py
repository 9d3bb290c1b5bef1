"""The first-order linear recursion ``x[k] = a[k]·x[k−1] + b[k]``, vectorized over time.

RC voltages and hysteresis states under piecewise-constant inputs are such recursions; the
closed form (cumulative products and sums) runs in numpy instead of a Python loop.
"""

from __future__ import annotations

import numpy as np

from bms_node.model.simulate import heun_coefficients, substeps

_BLOCK_DECAY = 350.0  # cumulative log-decay per block; exp(±700) stays finite


def linear_recursion(log_a: np.ndarray, b: np.ndarray, x0: float) -> np.ndarray:
    """Solve ``x[k] = exp(log_a[k])·x[k−1] + b[k]`` for k = 0..n−1 with ``x[−1] = x0``.

    ``log_a`` must be <= 0 (a decay). Evaluated in blocks whose cumulative decay stays
    representable, so it is exact to rounding for any length.
    """
    log_a = np.maximum(np.asarray(log_a, dtype=float), -_BLOCK_DECAY)
    b = np.asarray(b, dtype=float)
    if not (np.all(np.isfinite(log_a)) and np.all(np.isfinite(b))):
        raise ValueError("linear recursion: non-finite coefficients (a resistance or "
                         "capacitance that is zero, negative or not finite)")
    n = len(log_a)
    out = np.empty(n)
    if n == 0:
        return out
    total = np.cumsum(-log_a)
    edges = np.searchsorted(total, np.arange(_BLOCK_DECAY, total[-1], _BLOCK_DECAY))
    start, x = 0, float(x0)
    for stop in (*np.unique(edges), n):
        if stop <= start:
            continue
        cum = np.cumsum(log_a[start:stop])
        out[start:stop] = np.exp(cum) * (x + np.cumsum(b[start:stop] * np.exp(-cum)))
        x = float(out[stop - 1])
        start = stop
    return out


def heun_rc(time_s: np.ndarray, current_a: np.ndarray, rp_ohm: np.ndarray | float,
            cp_f: np.ndarray | float, up0_v: float = 0.0) -> np.ndarray:
    """Up of one RC pair under the model's improved-Euler step (Eqs. 8–10), per sample.

    ``Up ← (1 − a + a²/2)·Up + (b/2)·(I₀ + I₁) − (a·b/2)·I₀`` with ``a = h/(Cp·Rp)``,
    ``b = h/Cp`` from sample k, over the sub-steps of
    :func:`bms_node.model.simulate.substeps` — the same recursion as
    :func:`bms_node.model.simulate_voltage_given_soc`, evaluated without a Python loop.
    """
    time_s = np.asarray(time_s, float)
    current_a = np.asarray(current_a, float)
    n = len(time_s)
    steps = substeps(time_s, current_a)
    alpha, beta = heun_coefficients(steps, np.broadcast_to(np.asarray(rp_ohm, float), (n,)),
                                    np.broadcast_to(np.asarray(cp_f, float), (n,)))
    up = np.empty(n)
    up[0] = up0_v
    up[1:] = linear_recursion(np.log(alpha), beta, up0_v)[steps.ends]
    return up
