"""The optional slow RC branch of a cell (``slow_branch`` in a cell file).

A voltage ``Us`` in series with the DPR model, ``dUs/dt = (r·I − Us)/τ``: diffusion that
builds over minutes under a sustained current and relaxes over a rest as long, which the
paper's one RC branch (τ of tens of seconds) cannot follow. It depends on the current alone
(not on SOC), so a filter needs no state for it: the estimator subtracts it from the
measured voltage. Each step is exact for a current linear between two samples. SI units;
current positive = charge (a charge raises Us).
"""

from __future__ import annotations

import math

import numpy as np

from bms_node.model.params import SlowBranch


def step(us_v: float, current0_a: float, current1_a: float, dt_s: float,
         branch: SlowBranch) -> float:
    """Us (V) after ``dt_s`` (s, >= 0) from ``us_v`` with the current linear from
    ``current0_a`` to ``current1_a`` (A)."""
    if dt_s <= 0.0:
        return us_v
    x = dt_s / branch.tau_s
    a = math.exp(-x)
    # (1 − a)/x → 1 as x → 0: the ramp term vanishes for a short step
    ramp = (current1_a - current0_a) * (-math.expm1(-x) / x)
    return a * us_v + branch.r_ohm * (current1_a - a * current0_a - ramp)


def voltage(branch: SlowBranch, time_s: np.ndarray, current_a: np.ndarray,
            us0_v: float = 0.0) -> np.ndarray:
    """Us (V) at every sample of a current series (A at times s), from ``us0_v`` at the
    first sample: :func:`step` from sample to sample, vectorized."""
    return branch.r_ohm * unit_response(branch.tau_s, time_s, current_a,
                                        us0_v / branch.r_ohm)


#: Longest run of the vectorized recursion, in time constants (exp(600) is finite).
_BLOCK_TAUS = 600.0


def unit_response(tau_s: float, time_s: np.ndarray, current_a: np.ndarray,
                  us0_v: float = 0.0) -> np.ndarray:
    """:func:`voltage` of a branch with r = 1 Ω and time constant ``tau_s`` (s): Us is linear
    in r, so r × this is the branch's voltage (what identification regresses on).

    ``us_k = a_k·us_(k−1) + b_k`` solved as ``us_k = e^(L_k)·(us_0 + Σ_(j≤k) b_j·e^(−L_j))``,
    ``L_k = Σ log a`` = −(t_k − t_0)/τ, in blocks short enough for e^(−L) to stay finite."""
    time_s, current_a = np.asarray(time_s, float), np.asarray(current_a, float)
    out = np.empty(len(time_s))
    if not len(out):
        return out
    dt = np.diff(time_s)
    x = dt / tau_s
    a = np.exp(-x)
    with np.errstate(invalid="ignore", divide="ignore"):
        shape = np.where(x > 0.0, -np.expm1(-x) / np.where(x > 0.0, x, 1.0), 1.0)
    i0, i1 = current_a[:-1], current_a[1:]
    b = i1 - a * i0 - (i1 - i0) * shape
    elapsed = (time_s - time_s[0]) / tau_s
    out[0] = us0_v
    start = 1
    while start < len(out):
        stop = int(np.searchsorted(elapsed, elapsed[start - 1] + _BLOCK_TAUS, side="right"))
        stop = max(stop, start + 1)
        decay = elapsed[start:stop] - elapsed[start - 1]  # −L relative to the block start
        grow = np.exp(decay)
        out[start:stop] = (out[start - 1] + np.cumsum(b[start - 1:stop - 1] * grow)) / grow
        start = stop
    return out
