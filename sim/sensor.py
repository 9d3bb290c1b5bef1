"""Sensor model: what the pack node measures, given the cell's true current and voltage.

Current: ``(1 + gain_error)·true + offset + N(0, σ_I)``, voltage: ``true + N(0, σ_V)``,
each then quantized to its CAN signal resolution. Seeded (``numpy.random.Generator``): the
same seed gives the same numbers whether samples are measured one at a time or as a whole
recording.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from bms_node.recording import Recording


@dataclass(frozen=True)
class SensorParams:
    """Noise (1σ), offset, gain error and resolution of the current (A) and voltage (V)
    sensors. ``current_gain_error`` is fractional (0.01: reads 1 % high in both directions)."""

    current_noise_a: float = 10e-3
    current_offset_a: float = 5e-3
    current_gain_error: float = 0.0
    current_resolution_a: float = 1e-3
    voltage_noise_v: float = 1e-3
    voltage_resolution_v: float = 1e-3


def quantize(value: np.ndarray | float, resolution: float) -> np.ndarray:
    """Round to the nearest multiple of ``resolution`` (0 means no quantization)."""
    value = np.asarray(value, dtype=float)
    return value if resolution == 0 else np.round(value / resolution) * resolution


class Sensor:
    """A seeded current/voltage sensor pair."""

    def __init__(self, params: SensorParams | None = None, seed: int = 0) -> None:
        self.params = params or SensorParams()
        self._rng = np.random.default_rng(seed)

    def _measure(self, current_a: np.ndarray, voltage_v: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        noise = self._rng.standard_normal((len(current_a), 2))
        current = ((1.0 + p.current_gain_error) * current_a + p.current_offset_a
                   + p.current_noise_a * noise[:, 0])
        voltage = voltage_v + p.voltage_noise_v * noise[:, 1]
        return (quantize(current, p.current_resolution_a),
                quantize(voltage, p.voltage_resolution_v))

    def measure(self, current_a: float, voltage_v: float) -> tuple[float, float]:
        """Measure one sample: true current (A, charge > 0) and voltage (V)."""
        i, v = self._measure(np.array([current_a], float), np.array([voltage_v], float))
        return float(i[0]), float(v[0])

    def apply(self, recording: Recording) -> Recording:
        """Return the recording as measured: noisy, quantized current and voltage; the
        truth columns (``soc_true``, ``up_true_v``, ``segment``) are kept."""
        current, voltage = self._measure(np.asarray(recording.current_a, float),
                                         np.asarray(recording.voltage_v, float))
        return dataclasses.replace(recording, current_a=current, voltage_v=voltage)
