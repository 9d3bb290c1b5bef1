"""Which temperature each cell's parameters are looked up at, from its sensor readings.

Pure function of the readings (no clocks: ages come in), for the daemon and recordings
alike: a reading is used when it is fresh, finite and plausible; otherwise the cell gets a
status saying why and a substitute temperature — the median of the pack's good readings
(series cells share the air), else its own last good reading, else the cell file's
reference temperature — with the substitute's 1σ :attr:`TemperatureRules.substitute_std_k`.
A sensor never silently selects a wrong parameter set: the status is reported with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OK, STALE, RANGE, MISSING = range(4)
STATUS_NAMES = ("ok", "stale", "out_of_range", "missing")


@dataclass(frozen=True)
class TemperatureRules:
    """Plausibility of a cell temperature reading.

    :param min_c: lowest plausible reading (°C, exclusive: −40 is many sensors' open-circuit
        code).
    :param max_c: highest plausible reading (°C, exclusive).
    :param stale_s: a reading older than this (s) is stale.
    :param substitute_std_k: 1σ (K) of a substitute temperature.
    """

    min_c: float = -40.0
    max_c: float = 85.0
    stale_s: float = 1.0
    substitute_std_k: float = 5.0


@dataclass(frozen=True)
class TemperatureChoice:
    """Per cell: the temperature used (°C), its status code (:data:`STATUS_NAMES`) and 1σ
    (K; 0 for a good reading)."""

    temperature_c: np.ndarray
    status: np.ndarray
    std_k: np.ndarray


def choose(readings_c: np.ndarray, ages_s: np.ndarray, last_good_c: np.ndarray,
           reference_c: float, rules: TemperatureRules = TemperatureRules()
           ) -> TemperatureChoice:
    """The temperature of each of C cells for this step.

    :param readings_c: the latest reading per cell (°C; NaN: none ever received).
    :param ages_s: how old each reading is (s; inf: none).
    :param last_good_c: each cell's last good reading (°C; NaN: none yet).
    :param reference_c: the cell file's reference temperature (°C), the last resort.
    """
    readings = np.asarray(readings_c, dtype=float)
    ages = np.asarray(ages_s, dtype=float)
    status = np.full(readings.shape, OK, dtype=np.int8)
    status[~np.isfinite(readings)] = MISSING
    plausible = (readings > rules.min_c) & (readings < rules.max_c)
    status[np.isfinite(readings) & ~plausible] = RANGE
    status[(status == OK) & ~(ages <= rules.stale_s)] = STALE
    good = status == OK
    used = np.where(good, readings, np.nan)
    if not good.all():
        fallback = np.asarray(last_good_c, dtype=float)
        if good.any():
            fallback = np.full(readings.shape, float(np.median(readings[good])))
        fallback = np.where(np.isfinite(fallback), fallback, reference_c)
        used = np.where(good, readings, fallback)
    std = np.where(good, 0.0, rules.substitute_std_k)
    return TemperatureChoice(used, status, std)

