"""The identified model's voltage error, measured on recordings it was not fitted to.

The residual of a recording is measured − modelled voltage: the DPR model of the cell file
with the recording's SOC (its ``soc_true`` or counted charge), on the midline OCV with the
slow branch, exactly as the estimators run it. Its moving average over ``SLOW_WINDOW_S`` is
the slow part — what the estimators' voltage-bias state must carry (hysteresis, OCV-table
error, diffusion the RC branches miss) — the rest is the fast part. From the pooled
residuals of the scored recordings:

- ``bias_tau_s`` and ``bias_soc_length``: how the slow part decorrelates with time and
  with charge throughput, as the estimators' bias state does (correlation
  exp(−Δt/τ − ΔQ/L), ΔQ the throughput between two samples in units of capacity): fitted
  by least squares to its autocorrelation about zero (not about its mean: an offset that
  persists, such as hysteresis on one side for a whole discharge, is error the bias must
  hold as long), binned by lag and throughput over the pooled recordings;
- ``current_tau_s``: the e-fold time of the slow part's autocorrelation about each
  recording's mean: how long the error's excursions last (after a high-rate stretch, say);
- ``bias_std_v``: the RMS of the slow part (about zero, not its mean: the bias state's prior
  is zero-mean) per SOC band × effective-current band (|I| low-passed over
  ``current_tau_s``, :func:`bms_node.model.error.effective_current_c`). A band with less
  than ``MIN_BAND_S`` of data takes the next lower current band of its SOC band (or, with
  none, the nearest SOC band's at that current); each row is then made non-decreasing in
  current (a model is no better at a higher rate than it was measured to be at a lower one);
- ``voltage_std_v``: the RMS of the fast part.

Out of sample: the pipeline scores each dynamic test with the cell identified without it
where the rest still identifies a cell, and the ``--check`` recordings with the full cell;
a test that cannot be left out is scored in sample and listed so (see :data:`Scored`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bms_node.identification.segments import IdentificationError
from bms_node.model import simulate_voltage_given_soc
from bms_node.model.error import effective_current_c
from bms_node.model.params import CellParams, ModelError
from bms_node.recording import Recording

SLOW_WINDOW_S = 30.0  # the slow part: the residual's moving average over this (s)
SOC_EDGES = (0.0, 0.1, 0.2, 0.8, 0.9, 1.0)  # the ends apart from the plateau
CURRENT_EDGES_C = (0.0, 0.1, 0.5, 1.0, 2.0)  # effective |I| bands (C); the last is open
MIN_BAND_S = 120.0  # a band is measured with at least this much data (s)
AUTOCORR_GRID_S = 1.0  # the autocorrelation is taken on a grid of this step (s)
FIT_LAGS_S = tuple(float(v) for v in np.geomspace(10.0, 20000.0, 28))  # lags fitted (s)
FIT_Q_EDGES = (0.0, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)  # throughput bins (of Q)
FIT_TAUS_S = tuple(float(v) for v in np.geomspace(60.0, 86400.0, 64))  # τ searched (s)
FIT_LENGTHS = tuple(float(v) for v in np.geomspace(0.01, 10.0, 48))  # L searched (of Q)


@dataclass(frozen=True)
class Scored:
    """One recording scored by a cell: its residual (V), SOC (fraction) and time (s)."""

    source: str
    kind: str
    out_of_sample: bool
    time_s: np.ndarray
    soc: np.ndarray
    current_a: np.ndarray
    residual_v: np.ndarray

    @property
    def label(self) -> str:
        """``kind source (out of sample|in sample)``."""
        return (f"{self.kind} {self.source} "
                f"({'out of sample' if self.out_of_sample else 'in sample'})")


def score(cell: CellParams, rec: Recording, soc: np.ndarray, kind: str,
          out_of_sample: bool) -> Scored:
    """The residual of ``rec`` under ``cell`` with SOC series ``soc``."""
    sim = simulate_voltage_given_soc(cell, rec.time_s, rec.current_a, soc, "dpr")
    return Scored(rec.source, kind, out_of_sample, np.asarray(rec.time_s, dtype=float),
                  np.asarray(soc, dtype=float), np.asarray(rec.current_a, dtype=float),
                  np.asarray(rec.voltage_v, dtype=float) - sim.voltage_v)


def moving_average(time_s: np.ndarray, values: np.ndarray, window_s: float) -> np.ndarray:
    """Centred moving average over ``window_s`` (s) on an irregular time base: the
    time-integral of the (sample-and-hold) values over the window around each sample,
    divided by the window (shortened at the recording's ends)."""
    t = np.asarray(time_s, dtype=float)
    x = np.asarray(values, dtype=float)
    if len(t) < 2:
        return x.copy()
    dt = np.diff(t)
    integral = np.concatenate(([0.0], np.cumsum(x[:-1] * dt)))
    lo = np.maximum(t - 0.5 * window_s, t[0])
    hi = np.minimum(t + 0.5 * window_s, t[-1])
    span = hi - lo
    out = x.copy()
    ok = span > 0
    out[ok] = (np.interp(hi[ok], t, integral) - np.interp(lo[ok], t, integral)) / span[ok]
    return out


def decorrelation_time(time_s: np.ndarray, slow_v: np.ndarray,
                       about_mean: bool = False) -> float | None:
    """The first lag (s) at which the autocorrelation of ``slow_v`` about zero (or about its
    mean; on a uniform grid; the biased estimator, sums over the overlap divided by the
    length) falls below 1/e; None if it does not within half the recording."""
    t = np.asarray(time_s, dtype=float)
    grid = np.arange(t[0], t[-1], AUTOCORR_GRID_S)
    if len(grid) < 16:
        return None
    x = np.interp(grid, t, slow_v)
    if about_mean:
        x = x - x.mean()
    n = len(x)
    spectrum = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
    if ac[0] <= 0.0:
        return None
    below = np.flatnonzero(ac / ac[0] < np.exp(-1.0))
    if not below.size or below[0] > n // 2:
        return None
    return float(below[0] * AUTOCORR_GRID_S)


def measure(scored: list[Scored], capacity_ah: float) -> ModelError:
    """The :class:`ModelError` of the pooled ``scored`` recordings (see the module
    docstring). :raises IdentificationError: nothing to measure on."""
    if not scored:
        raise IdentificationError("model error: no recording to score the cell on")
    slows = [moving_average(s.time_s, s.residual_v, SLOW_WINDOW_S) for s in scored]
    tau_s, soc_length = _decorrelation_fit(scored, slows, capacity_ah)
    current_tau_s = _pooled_time(scored, slows)
    soc_edges, current_edges = np.array(SOC_EDGES), np.array(CURRENT_EDGES_C)
    shape = (len(soc_edges) - 1, len(current_edges))
    sum_sq, seconds = np.zeros(shape), np.zeros(shape)
    fast_sq = fast_s = 0.0
    for s, slow in zip(scored, slows, strict=True):
        dt = np.diff(s.time_s, prepend=s.time_s[0])
        if len(dt) > 1:
            dt[0] = dt[1]
        rate = effective_current_c(s.time_s, s.current_a, capacity_ah, current_tau_s)
        rows = np.clip(np.searchsorted(soc_edges, s.soc, side="right") - 1, 0, shape[0] - 1)
        cols = np.clip(np.searchsorted(current_edges, rate, side="right") - 1, 0,
                       shape[1] - 1)
        np.add.at(sum_sq, (rows, cols), dt * slow * slow)
        np.add.at(seconds, (rows, cols), dt)
        fast = s.residual_v - slow
        fast_sq += float(np.dot(dt, fast * fast))
        fast_s += float(dt.sum())
    measured = seconds >= MIN_BAND_S
    if not measured.any():
        raise IdentificationError(f"model error: no SOC and current band holds "
                                  f"{MIN_BAND_S:g} s of scored data")
    rms = np.where(measured, np.sqrt(sum_sq / np.maximum(seconds, 1e-300)), np.nan)
    table = _fill(rms)
    return ModelError(bias_std_v=table, soc_edges=soc_edges, current_edges_c=current_edges,
                      bias_tau_s=tau_s, bias_soc_length=soc_length,
                      current_tau_s=current_tau_s,
                      voltage_std_v=float(np.sqrt(fast_sq / fast_s)),
                      window_s=SLOW_WINDOW_S, scored=tuple(s.label for s in scored))


def _decorrelation_fit(scored: list[Scored], slows: list[np.ndarray],
                       capacity_ah: float) -> tuple[float, float]:
    """(τ in s, L in units of capacity) of exp(−Δt/τ − ΔQ/L) fitted to the slow parts'
    autocorrelation about zero (see the module docstring), on :data:`FIT_TAUS_S` ×
    :data:`FIT_LENGTHS`. :raises IdentificationError: no recording long enough."""
    shape = (len(FIT_LAGS_S), len(FIT_Q_EDGES))
    products, counts, q_sums = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    power = samples = 0.0
    for s, slow in zip(scored, slows, strict=True):
        grid = np.arange(s.time_s[0], s.time_s[-1], AUTOCORR_GRID_S)
        if len(grid) < 16:
            continue
        x = np.interp(grid, s.time_s, slow)
        dt = np.diff(s.time_s, prepend=s.time_s[0])
        charge = np.cumsum(np.abs(s.current_a) * dt) / (3600.0 * capacity_ah)
        q = np.interp(grid, s.time_s, charge)
        power += float(np.dot(x, x))
        samples += len(x)
        for i, lag_s in enumerate(FIT_LAGS_S):
            k = round(lag_s / AUTOCORR_GRID_S)
            if k >= len(x) // 2:
                break
            dq = q[k:] - q[:-k]
            col = np.searchsorted(FIT_Q_EDGES, dq, side="right") - 1
            np.add.at(products[i], col, x[:-k] * x[k:])
            np.add.at(counts[i], col, 1.0)
            np.add.at(q_sums[i], col, dq)
    if not samples or not counts.any():
        raise IdentificationError("model error: no recording long enough to show how the "
                                  "slow error decorrelates")
    used = counts > 0
    rho = products[used] / counts[used] / (power / samples)
    lag = np.broadcast_to(np.asarray(FIT_LAGS_S)[:, None], shape)[used]
    dq = q_sums[used] / counts[used]
    weight = counts[used]
    # the longest L first: where the data hold no throughput, L cannot be told and the
    # first of the equal fits, no decorrelation with throughput, is kept
    best = min(((float(np.dot(weight, (rho - np.exp(-lag / tau - dq / length)) ** 2)), tau,
                 length) for tau in FIT_TAUS_S for length in FIT_LENGTHS[::-1]),
               key=lambda fit: fit[0])
    return best[1], best[2]


def _pooled_time(scored: list[Scored], slows: list[np.ndarray]) -> float:
    """:func:`decorrelation_time` about each recording's mean, duration-weighted (s, at
    least ``SLOW_WINDOW_S``). :raises IdentificationError: no recording shows it."""
    times, spans = [], []
    for s, slow in zip(scored, slows, strict=True):
        tau = decorrelation_time(s.time_s, slow, about_mean=True)
        if tau is not None:
            times.append(tau)
            spans.append(float(s.time_s[-1] - s.time_s[0]))
    if not times:
        raise IdentificationError("model error: no recording long enough to show how the "
                                  "slow error decorrelates")
    return max(float(np.average(times, weights=spans)), SLOW_WINDOW_S)


def _fill(rms: np.ndarray) -> np.ndarray:
    """Fill the unmeasured (NaN) bands of ``rms`` (SOC rows × current columns) as the module
    docstring says, then make each row non-decreasing in current."""
    out = rms.copy()
    rows, cols = out.shape
    for i in range(rows):  # along current: the next lower measured band, else the next higher
        for j in range(cols):
            if np.isnan(out[i, j]):
                lower = [k for k in range(j - 1, -1, -1) if not np.isnan(rms[i, k])]
                higher = [k for k in range(j + 1, cols) if not np.isnan(rms[i, k])]
                if lower or higher:
                    out[i, j] = rms[i, (lower or higher)[0]]
    for i in range(rows):  # a SOC band with nothing measured: the nearest measured band
        if np.isnan(out[i]).all():
            nearest = min((k for k in range(rows) if not np.isnan(out[k]).all()),
                          key=lambda k: (abs(k - i), k))
            out[i] = out[nearest]
    return np.maximum.accumulate(out, axis=1)
