"""Table-7 style accuracy metrics of an SOC trace against the true SOC.

Definitions (SOC error e = estimate − true, in percentage points of SOC):

- convergence time: the first time t_c (s after the first sample) at which |e| < band
  (default 2 %) and stays below the band for the next ``hold_s`` (default 300 s, or to the
  end of the run); ``None`` if that never happens;
- mean / max error: mean and maximum of |e| over all samples at or after t_c (later
  excursions above the band count);
- normalized error z = e/σ over the same samples (σ: the filter's 1σ): RMS of z and the
  share of samples with |z| ≤ 1, 2, 3 (for an honest Gaussian σ: 1, 68 %, 95 %, 99.7 %).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

BAND_PCT = 2.0
HOLD_S = 300.0


@dataclass(frozen=True)
class Metrics:
    """Accuracy figures of one run (errors in SOC percentage points, times in s)."""

    convergence_s: float | None
    mean_error_pct: float | None
    max_error_pct: float | None
    rms_error_pct: float | None
    rms_z: float | None
    within_1sigma: float | None
    within_2sigma: float | None
    within_3sigma: float | None
    mean_soc_std_pct: float | None

    def to_dict(self) -> dict[str, float | None]:
        return asdict(self)


def convergence_index(time_s: np.ndarray, abs_error_pct: np.ndarray, band_pct: float = BAND_PCT,
                      hold_s: float = HOLD_S) -> int | None:
    """Index of the first sample where |e| < band holds for ``hold_s`` (or to the end)."""
    inside = abs_error_pct < band_pct
    # last index before which the band was left: for each sample, time of the next exit
    n = len(time_s)
    next_exit = np.full(n, np.inf)
    exits = np.flatnonzero(~inside)
    if exits.size:
        pos = np.searchsorted(exits, np.arange(n), side="left")
        valid = pos < exits.size
        next_exit[valid] = time_s[exits[pos[valid]]]
    ok = inside & (next_exit - time_s >= hold_s)
    hits = np.flatnonzero(ok)
    return int(hits[0]) if hits.size else None


def compute(time_s: np.ndarray, soc_est: np.ndarray, soc_true: np.ndarray,
            soc_std: np.ndarray, band_pct: float = BAND_PCT, hold_s: float = HOLD_S) -> Metrics:
    """Metrics of an estimate series (SOC as fractions) against the truth."""
    error = 100.0 * (np.asarray(soc_est) - np.asarray(soc_true))
    k = convergence_index(np.asarray(time_s), np.abs(error), band_pct, hold_s)
    if k is None:
        return Metrics(None, None, None, None, None, None, None, None, None)
    e = error[k:]
    z = e / np.maximum(100.0 * np.asarray(soc_std)[k:], 1e-12)
    az = np.abs(z)
    return Metrics(
        convergence_s=float(time_s[k] - time_s[0]),
        mean_error_pct=float(np.mean(np.abs(e))),
        max_error_pct=float(np.max(np.abs(e))),
        rms_error_pct=float(np.sqrt(np.mean(e * e))),
        rms_z=float(np.sqrt(np.mean(z * z))),
        within_1sigma=float(np.mean(az <= 1.0)),
        within_2sigma=float(np.mean(az <= 2.0)),
        within_3sigma=float(np.mean(az <= 3.0)),
        mean_soc_std_pct=float(100.0 * np.mean(np.asarray(soc_std)[k:])),
    )
