"""Which OCV branch a recording sits on, and the hysteresis half-gap from rested points.

LFP's rested voltage depends on the direction it was last moved in: after a discharge it
sits on the discharge side (midline − h), after a charge on the charge side (midline + h).
The side here is a play operator on the charge moved: it flips once the charge moved in
the other direction since the last turning point exceeds :data:`FLIP_SOC` of the capacity
(short regenerative pulses inside a drive leave it on the discharge side). Before the first
flip the recording is taken to sit on the side opposite its first sustained move (a
discharge test usually starts after a charge). Sign: +1 charge side, -1 discharge side.
"""

from __future__ import annotations

import numpy as np

#: Charge (fraction of capacity) moved against the side that flips it.
FLIP_SOC = 0.05


def side(time_s: np.ndarray, current_a: np.ndarray, capacity_ah: float,
         flip_soc: float = FLIP_SOC) -> np.ndarray:
    """Hysteresis side (+1 charge, -1 discharge) at every sample (see module docstring);
    if the charge never moves ``flip_soc``, the side opposite the net move throughout."""
    time_s, current_a = np.asarray(time_s, float), np.asarray(current_a, float)
    q = np.concatenate(([0.0], np.cumsum(0.5 * (current_a[1:] + current_a[:-1])
                                         * np.diff(time_s)))) / (capacity_ah * 3600.0)
    out = np.zeros(len(q), dtype=int)
    state, turn, low, high = 0, 0.0, 0.0, 0.0  # turn: the charge at the last turning point
    for k, value in enumerate(q.tolist()):
        if state == 0:
            low, high = min(low, value), max(high, value)
            if value < high - flip_soc:
                state, turn = -1, value
            elif value > low + flip_soc:
                state, turn = 1, value
        elif state > 0:
            if value < turn - flip_soc:
                state, turn = -1, value
            else:
                turn = max(turn, value)
        elif value > turn + flip_soc:
            state, turn = 1, value
        else:
            turn = min(turn, value)
        out[k] = state
    first = np.flatnonzero(out)
    if not first.size:  # never moved far enough: opposite the net move
        return np.full(len(q), -1 if q[-1] > 0 else 1)
    out[: first[0]] = -out[first[0]]
    return out


def half_gap_from_points(branch_v: np.ndarray, branch_sign: int, points_v: np.ndarray,
                         points_side: np.ndarray) -> float | None:
    """Half-gap (V, >= 0) from rested points on the side opposite the only branch:
    ``branch_v`` is the branch less its resistive drop at the points' SOC; each such point
    gives ``(branch − point)·sign/2``; their median. None if no point is on the other side."""
    other = np.asarray(points_side) == -branch_sign
    if not other.any():
        return None
    gaps = 0.5 * branch_sign * (np.asarray(branch_v)[other] - np.asarray(points_v)[other])
    return max(0.0, float(np.median(gaps)))
