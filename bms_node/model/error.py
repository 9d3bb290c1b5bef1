"""The identified model error of a cell (:class:`~bms_node.model.params.ModelError`) as
functions of the operating point: the effective current it is banded by and the slow-error σ
at a SOC and effective current. Pure numpy; identification measures the table
(:mod:`bms_node.identification.model_error`), the estimators read it.
"""

from __future__ import annotations

import math

import numpy as np

from bms_node.model.params import ModelError


def effective_current_step(previous_c: float | np.ndarray, current_a: float | np.ndarray,
                           capacity_ah: float, dt_s: float,
                           tau_s: float) -> float | np.ndarray:
    """The effective current (C-rate, >= 0) after a sample ``dt_s`` (s) on from
    ``previous_c``: |``current_a``| (A) over ``capacity_ah`` (Ah) through a first-order
    low-pass of time constant ``tau_s`` (s). The model's error at high rate outlasts the
    current (relaxation, diffusion): it is banded by this, not by the instantaneous |I|."""
    a = math.exp(-dt_s / tau_s)
    return a * previous_c + (1.0 - a) * (np.abs(current_a) / capacity_ah)


def effective_current_c(time_s: np.ndarray, current_a: np.ndarray, capacity_ah: float,
                        tau_s: float) -> np.ndarray:
    """:func:`effective_current_step` over a recording (C-rate per sample), starting at the
    first sample's |I|."""
    t = np.asarray(time_s, dtype=float).tolist()
    current = np.asarray(current_a, dtype=float).tolist()
    out = [0.0] * len(current)
    y = abs(current[0]) / capacity_ah if current else 0.0
    for k, (i, dt) in enumerate(zip(current, np.diff(t, prepend=t[:1]).tolist(), strict=True)):
        y = float(effective_current_step(y, i, capacity_ah, dt, tau_s))
        out[k] = y
    return np.array(out)


def bias_band(error: ModelError, soc: float | np.ndarray,
              current_c: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of ``error``'s σ table for each (SOC fraction, effective current in C)
    pair; SOC outside the edges takes the end band."""
    rows = np.clip(np.searchsorted(error.soc_edges, soc, side="right") - 1, 0,
                   len(error.soc_edges) - 2)
    cols = np.clip(np.searchsorted(error.current_edges_c, current_c, side="right") - 1, 0,
                   len(error.current_edges_c) - 1)
    return rows, cols


def bias_std_at(error: ModelError, soc: float | np.ndarray,
                current_c: float | np.ndarray) -> np.ndarray:
    """The slow-error σ (V) of ``error``'s band holding each (SOC fraction, effective
    current in C) pair; SOC outside the edges takes the end band."""
    rows, cols = bias_band(error, soc, current_c)
    return np.asarray(error.bias_std_v[rows, cols], dtype=float)
