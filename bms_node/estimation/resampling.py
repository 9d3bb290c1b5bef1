"""Particle weights and resampling: small pure functions on rows of weights, (M,) or (C, M)
(one row per cell)."""

from __future__ import annotations

import numpy as np


def normalize_log_weights(log_weights: np.ndarray) -> np.ndarray:
    """Normalized weights (each row sums to 1) from unnormalized log-weights, without
    overflow (Eq. 22)."""
    w = np.exp(log_weights - np.max(log_weights, axis=-1, keepdims=True))
    return w / np.sum(w, axis=-1, keepdims=True)


def systematic_resample(weights: np.ndarray, u: float | np.ndarray) -> np.ndarray:
    """Indices of the particles kept by systematic resampling, within each row.

    One uniform ``u`` in [0, 1) per row places M evenly spaced pointers ``(u + i)/M`` on the
    row's cumulative weights; particle j is copied as many times as pointers fall in its
    interval (between ⌊M·w_j⌋ and ⌈M·w_j⌉ copies), so the weighted mean is kept in
    expectation over ``u``. Rows are searched at once: row r's cumulative weights and
    pointers are offset by r, which keeps them apart in one sorted array.
    """
    rows = np.atleast_2d(weights)
    count, m = rows.shape
    cumulative = np.cumsum(rows, axis=1)
    cumulative[:, -1] = 1.0  # guard against round-off leaving the last pointer uncovered
    pointers = (np.reshape(u, (-1, 1)) + np.arange(m)) / m
    offset = np.arange(count)[:, None]
    picked = np.searchsorted((cumulative + offset).ravel(), (pointers + offset).ravel(),
                             side="right")
    return (picked.reshape(count, m) - offset * m).reshape(np.shape(weights))
