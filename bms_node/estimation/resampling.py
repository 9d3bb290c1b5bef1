"""Particle weights and resampling: small pure functions on arrays of shape (M,)."""

from __future__ import annotations

import numpy as np


def normalize_log_weights(log_weights: np.ndarray) -> np.ndarray:
    """Normalized weights (sum 1) from unnormalized log-weights, without overflow (Eq. 22)."""
    w = np.exp(log_weights - np.max(log_weights))
    return w / np.sum(w)


def effective_sample_size(weights: np.ndarray) -> float:
    """N_eff = 1 / Σ w_i² for normalized weights (Eq. 23)."""
    return float(1.0 / np.dot(weights, weights))


def systematic_resample(weights: np.ndarray, u: float) -> np.ndarray:
    """Indices of the particles kept by systematic resampling.

    One uniform ``u`` in [0, 1) places M evenly spaced pointers ``(u + i)/M`` on the cumulative
    weights; particle j is copied as many times as pointers fall in its interval (between
    ⌊M·w_j⌋ and ⌈M·w_j⌉ copies), so the weighted mean is kept in expectation over ``u``.
    """
    m = len(weights)
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0  # guard against round-off leaving the last pointer uncovered
    pointers = (u + np.arange(m)) / m
    return np.searchsorted(cumulative, pointers, side="right")
