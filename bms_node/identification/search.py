"""One-dimensional minimization over a positive parameter spanning decades."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def minimize_log(f: Callable[[float], float], lo: float, hi: float, grid: int = 24,
            iterations: int = 30) -> float:
    """Minimize ``f`` over log-spaced [lo, hi]: a coarse grid, then golden section."""
    points = np.geomspace(lo, hi, grid)
    values = [f(p) for p in points]
    k = int(np.argmin(values))
    a, b = np.log(points[max(k - 1, 0)]), np.log(points[min(k + 1, grid - 1)])
    ratio = (np.sqrt(5) - 1) / 2
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = f(np.exp(c)), f(np.exp(d))
    for _ in range(iterations):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = f(np.exp(c))
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = f(np.exp(d))
    best = float(np.exp(0.5 * (a + b)))
    return best if f(best) <= values[k] else float(points[k])
