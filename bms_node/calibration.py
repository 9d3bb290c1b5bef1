"""Current-sensor calibration: what the estimator is fed instead of the raw reading.

A pack current sensor (shunt or Hall) reads ``measured = gain · true + offset``; a zero
offset of 0.1–0.5 A is common on a Hall sensor. Coulomb counting integrates any offset
(0.1 A on 8 Ah: 1.25 % SOC per hour), and the estimator's process noise only allows for
what is left after calibration. ``bms-node identify`` reports the offset it measures in a
low-rate run; where the same sensor measures on the vehicle, that is the value to set.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import overload

import numpy as np

from bms_node.recording import Recording

GAIN_MIN, GAIN_MAX = 0.5, 2.0  # a plausible calibration; outside it, a wiring/config error


@dataclass(frozen=True)
class CurrentSensor:
    """``true = (measured − offset_a) / gain``; currents in A, charge > 0.

    :param offset_a: the sensor's reading at zero current (A).
    :param gain: measured / true current (1.0: exact).
    """

    offset_a: float = 0.0
    gain: float = 1.0

    @property
    def identity(self) -> bool:
        """True if the calibration changes nothing."""
        return self.offset_a == 0.0 and self.gain == 1.0

    @overload
    def true_current_a(self, measured_a: float) -> float: ...
    @overload
    def true_current_a(self, measured_a: np.ndarray) -> np.ndarray: ...

    def true_current_a(self, measured_a: float | np.ndarray) -> float | np.ndarray:
        """The calibrated current (A) of one reading or an array of them."""
        return (measured_a - self.offset_a) / self.gain

    def apply(self, recording: Recording) -> Recording:
        """``recording`` with calibrated currents (unchanged if :attr:`identity`)."""
        if self.identity:
            return recording
        return replace(recording,
                       current_a=self.true_current_a(np.asarray(recording.current_a, float)))
