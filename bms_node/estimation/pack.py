"""The pack's usable SOC from the SOC of its series cells.

The cells' SOC comes from the filter kernel (:class:`.kernel.PackEstimator`: C cells ×
M particles in one batch). :func:`pack_soc` is the pack's usable SOC: charge the pack can
still deliver over the charge it can deliver plus take, both limited by the weakest cell
in that direction. No clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PackSoc:
    """The pack's usable SOC (fraction), its 1σ, and the limiting cells (0-based index):
    ``min_cell`` empties first on discharge, ``max_cell`` fills first on charge."""

    soc: float
    soc_std: float
    min_cell: int
    max_cell: int


def pack_soc(soc: np.ndarray, soc_std: np.ndarray, capacity_ah: np.ndarray) -> PackSoc:
    """Usable pack SOC of series cells with SOC ``soc``, 1σ ``soc_std`` and capacities
    ``capacity_ah`` (A·h, per cell): with D = min_c SOC_c·Q_c (charge until the first cell
    is empty) and R = min_c (1 − SOC_c)·Q_c (room until the first cell is full), SOC =
    D / (D + R). Equal cells give their common SOC. σ by first-order propagation from the
    two limiting cells' σ (one cell limiting both ways: its own σ)."""
    soc, std, q = (np.asarray(v, dtype=float) for v in (soc, soc_std, capacity_ah))
    delivered, room = soc * q, (1.0 - soc) * q
    low, high = int(np.argmin(delivered)), int(np.argmin(room))
    d, r = float(delivered[low]), float(room[high])
    total = d + r
    if total <= 0.0:
        return PackSoc(float(soc[low]), float(std[low]), low, high)
    if low == high:
        return PackSoc(d / total, float(std[low]), low, high)
    # ∂SOC/∂SOC_low = r·Q_low / T², ∂SOC/∂SOC_high = d·Q_high / T²
    g_low, g_high = r * q[low] / total**2, d * q[high] / total**2
    sigma = math.hypot(g_low * std[low], g_high * std[high])
    return PackSoc(d / total, float(sigma), low, high)
