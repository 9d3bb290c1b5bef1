"""Find the parts of a test recording: rests, pulses and constant-current runs (the low-rate
OCV branches among them: :func:`bms_node.identification.ocv.branch_runs`).

Works from the current alone (no labels), so it reads data this project did not make. A
*run* is a stretch of samples whose current stays within a tolerance of its neighbours and
within ``drift_tolerance`` of the level it started at (so the constant-voltage taper after
a constant-current charge, where the current falls smoothly, is not part of the
constant-current run); its current is the median. Sign: current positive = charge.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from bms_node.recording import Recording


class IdentificationError(ValueError):
    """The test data cannot give what was asked; the message names the file and why."""


@dataclass(frozen=True)
class Run:
    """Samples ``start:stop`` of a recording at a near-constant ``current_a`` (A)."""

    start: int
    stop: int
    current_a: float
    duration_s: float

    def is_rest(self, rest_a: float) -> bool:
        """True if the run's current magnitude is below ``rest_a``."""
        return abs(self.current_a) < rest_a


@dataclass(frozen=True)
class Detection:
    """Thresholds for :func:`find_runs` and the run classifiers (A, s, C-rates)."""

    step_tolerance: float = 0.02       # relative current change that starts a new run
    drift_tolerance: float = 0.05      # ... or relative drift from the run's opening level
    noise_factor: float = 8.0          # ... or above this many σ of the sample-to-sample noise
    rest_c: float = 0.01               # |I| below this is a rest
    pulse_min_s: float = 5.0
    pulse_max_s: float = 120.0
    pulse_rest_before_s: float = 60.0  # a pulse needs a rest this long before it
    cc_min_s: float = 600.0
    cc_min_c: float = 0.2
    low_rate_max_c: float = 0.1
    low_rate_min_s: float = 3 * 3600.0


def find_runs(recording: Recording, detection: Detection) -> list[Run]:
    """Split a recording into runs of near-constant current: a new run starts where the
    current changes by more than ``step_tolerance`` of its size or ``noise_factor`` times
    the robust σ of the sample-to-sample change (at least 1 mA), or drifts more than
    ``drift_tolerance`` (or that floor) from where the run started."""
    current = np.asarray(recording.current_a, float)
    if len(current) < 2:
        raise IdentificationError(f"{recording.source}: fewer than 2 samples")
    step = np.abs(np.diff(current))
    noise = 1.4826 * np.median(np.abs(step - np.median(step)))
    floor = max(detection.noise_factor * noise, 1e-3)
    level = np.maximum(np.abs(current[1:]), np.abs(current[:-1]))
    tolerance = np.maximum(detection.step_tolerance * level, floor)
    breaks = np.flatnonzero(step > tolerance) + 1
    edges = np.concatenate(([0], breaks, [len(current)]))
    time = np.asarray(recording.time_s, float)
    dt = np.median(np.diff(time))
    runs = []
    for start, stop in itertools.pairwise(edges):
        for a, b in _drift_split(current, int(start), int(stop), detection.drift_tolerance,
                                 floor):
            runs.append(Run(a, b, float(np.median(current[a:b])),
                            float(time[b - 1] - time[a] + dt)))
    return runs


_OPENING = 5  # samples whose median is a run's opening level (and the drift smoothing)


def _drift_split(current: np.ndarray, start: int, stop: int, relative: float,
                 floor_a: float) -> list[tuple[int, int]]:
    """Split ``start:stop`` where the current (a running mean of ``_OPENING`` samples, so
    single noisy samples do not split) leaves the opening level by more than ``relative``
    of it or ``floor_a``."""
    out = []
    while stop - start > _OPENING:
        segment = current[start:stop]
        level = float(np.median(segment[:_OPENING]))
        smooth = np.convolve(segment, np.full(_OPENING, 1.0 / _OPENING), mode="valid")
        away = np.flatnonzero(np.abs(smooth - level) > max(relative * abs(level), floor_a))
        if not away.size:
            break
        cut = start + max(int(away[0]), 1)
        out.append((start, cut))
        start = cut
    out.append((start, stop))
    return out


def pulses(runs: list[Run], capacity_ah: float, d: Detection) -> list[tuple[Run, Run]]:
    """(pulse, following rest) pairs: a short non-rest run between two rests, the one
    before at least ``pulse_rest_before_s`` long."""
    rest_a = d.rest_c * capacity_ah
    out = []
    for before, run, after in zip(runs, runs[1:], runs[2:], strict=False):
        if (not run.is_rest(rest_a) and d.pulse_min_s <= run.duration_s <= d.pulse_max_s
                and before.is_rest(rest_a) and before.duration_s >= d.pulse_rest_before_s
                and after.is_rest(rest_a)):
            out.append((run, after))
    return out


def constant_current_runs(runs: list[Run], capacity_ah: float, d: Detection) -> list[Run]:
    """Runs at or above ``cc_min_c`` lasting at least ``cc_min_s``."""
    return [r for r in runs if abs(r.current_a) >= d.cc_min_c * capacity_ah
            and r.duration_s >= d.cc_min_s]


def soc_series(recording: Recording, capacity_ah: float, soc0: float | None,
               efficiency: float = 1.0, offset_a: float = 0.0) -> np.ndarray:
    """SOC per sample: trapezoidal ampere-hour counting from ``soc0`` (of the current
    less a known sensor ``offset_a``) if given, else the recording's ``soc_true`` column."""
    if soc0 is None:
        if recording.soc_true is None:
            raise IdentificationError(
                f"{recording.source}: no soc_true column; give the start SOC (--soc0) so "
                "SOC can be counted from the current")
        return np.asarray(recording.soc_true, float)
    time = np.asarray(recording.time_s, float)
    current = np.asarray(recording.current_a, float) - offset_a
    steps = 0.5 * (current[1:] + current[:-1]) * np.diff(time)
    gain = np.where(current[1:] + current[:-1] > 0, efficiency, 1.0) / (capacity_ah * 3600)
    return soc0 + np.concatenate(([0.0], np.cumsum(gain * steps)))
