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
        return NONE
    return _figures(float(time_s[k] - time_s[0]), error[k:], np.asarray(soc_std)[k:])


NONE = Metrics(None, None, None, None, None, None, None, None, None)


def _figures(convergence_s: float, e: np.ndarray, soc_std: np.ndarray) -> Metrics:
    """The metrics of the errors ``e`` (SOC %) and σ (fractions) from convergence on.
    Temporaries are reused (``e`` is overwritten by z): at most four arrays as long."""
    mean_error = float(np.mean(np.abs(e)))
    max_error = float(np.max(np.abs(e)))
    rms_error = float(np.sqrt(np.mean(e * e)))
    sigma = 100.0 * soc_std
    np.maximum(sigma, 1e-12, out=sigma)
    z = np.divide(e, sigma, out=e)
    del sigma
    rms_z = float(np.sqrt(np.mean(z * z)))
    az = np.abs(z, out=z)
    return Metrics(
        convergence_s=convergence_s, mean_error_pct=mean_error, max_error_pct=max_error,
        rms_error_pct=rms_error, rms_z=rms_z,
        within_1sigma=float(np.mean(az <= 1.0)),
        within_2sigma=float(np.mean(az <= 2.0)),
        within_3sigma=float(np.mean(az <= 3.0)),
        mean_soc_std_pct=float(100.0 * np.mean(soc_std)),
    )


class Scorer:
    """:func:`compute` over a run given piece by piece (:meth:`add`, then :meth:`result`),
    with the same figures to the bit. It keeps the error and σ from the convergence
    candidate on (16 bytes a sample), not the run: before convergence only the samples
    since the band was last left, at most ``hold_s`` of them."""

    def __init__(self, band_pct: float = BAND_PCT, hold_s: float = HOLD_S) -> None:
        self.band_pct, self.hold_s = band_pct, hold_s
        self.first_time_s: float | None = None
        self.converged_s: float | None = None  # time of the convergence sample once known
        self.pending = (np.empty(0), np.empty(0), np.empty(0))  # t, e, σ since the candidate
        self.errors, self.stds = Column(), Column()
        self._result: Metrics | None = None

    def add(self, time_s: np.ndarray, soc_est: np.ndarray, soc_true: np.ndarray,
            soc_std: np.ndarray) -> None:
        """The next piece: times (s), estimates, truths and σ (fractions)."""
        assert self._result is None, "Scorer.add after result()"
        if not len(time_s):
            return
        if self.first_time_s is None:
            self.first_time_s = float(time_s[0])
        error = 100.0 * (np.asarray(soc_est) - np.asarray(soc_true))
        if self.converged_s is not None:
            self.errors.append(error)
            self.stds.append(soc_std)
            return
        t, e, s = (np.concatenate((a, b)) for a, b in zip(
            self.pending, (time_s, error, soc_std), strict=True))
        inside = np.abs(e) < self.band_pct
        exits = np.flatnonzero(~inside)
        # as convergence_index, but a run still inside at the piece's end is known to last
        # only to the last time seen: a candidate there is decided by later pieces
        next_exit = np.full(len(t), t[-1])
        if exits.size:
            pos = np.searchsorted(exits, np.arange(len(t)), side="left")
            valid = pos < exits.size
            next_exit[valid] = t[exits[pos[valid]]]
        hits = np.flatnonzero(inside & (next_exit - t >= self.hold_s))
        if hits.size:
            k = int(hits[0])
            self.converged_s = float(t[k])
            self.errors.append(e[k:])
            self.stds.append(s[k:])
            self.pending = (np.empty(0), np.empty(0), np.empty(0))
            return
        after = int(exits[-1]) + 1 if exits.size else 0
        self.pending = (t[after:], e[after:], s[after:])

    def result(self) -> Metrics:
        """The metrics of the pieces added (:data:`NONE` if it never converged); the
        scorer is then done (its errors are overwritten): later calls return the same."""
        if self._result is None:
            self._result = self._score()
        return self._result

    def _score(self) -> Metrics:
        if self.converged_s is None and len(self.pending[0]):
            # a run inside the band to the end counts (its next exit is never)
            self.converged_s = float(self.pending[0][0])
            self.errors.append(self.pending[1])
            self.stds.append(self.pending[2])
        if self.converged_s is None or self.first_time_s is None:
            return NONE
        return _figures(self.converged_s - self.first_time_s, self.errors.values(),
                        self.stds.values())


class Column:
    """A float array appended to piece by piece, in one buffer that doubles when full (a
    large buffer is its own mapping: the old one goes back to the system when replaced,
    and the unwritten half is not resident)."""

    def __init__(self) -> None:
        self._buffer = np.empty(1 << 14)
        self._size = 0

    def append(self, values: np.ndarray) -> None:
        """Add ``values`` at the end."""
        end = self._size + len(values)
        if end > len(self._buffer):
            grown = np.empty(max(end, 2 * len(self._buffer)))
            grown[:self._size] = self._buffer[:self._size]
            self._buffer = grown
        self._buffer[self._size:end] = values
        self._size = end

    def values(self) -> np.ndarray:
        """The values so far (a view of the buffer)."""
        return self._buffer[:self._size]
