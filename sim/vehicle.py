"""A longitudinal vehicle model: drive-cycle speed → battery power → cell current.

Tractive force ``F = m·a + ½·ρ·Cd·A·v² + m·g·Crr`` (no grade); wheel power ``P = F·v``.
Battery power: traction ``P/η`` when ``P > 0``, limited to ``traction_max_w`` (motor
power limit; the car then falls slightly behind the trace, which is not modelled);
regeneration ``P·η·regen_fraction`` when braking above ``regen_min_speed_m_per_s``,
limited to ``regen_max_w`` (the friction brakes take the rest); plus a constant
auxiliary load. Cell current is battery power
divided by a per-cell power scale (see :func:`cell_current_a`). Sign: charge positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bms_node import resources

CYCLES = ("udds", "us06", "hwfet")


@dataclass(frozen=True)
class Vehicle:
    """A small passenger EV (SI units)."""

    mass_kg: float = 1500.0
    drag_coefficient: float = 0.30
    frontal_area_m2: float = 2.2
    rolling_resistance: float = 0.010
    air_density_kg_per_m3: float = 1.2
    drivetrain_efficiency: float = 0.90
    regen_fraction: float = 0.6
    regen_max_w: float = 15e3
    regen_min_speed_m_per_s: float = 2.0
    traction_max_w: float = 25e3
    auxiliary_w: float = 5000.0  # climate control and accessories (keeps peak/mean ≈ 3.7)


def load_cycle(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(time_s, speed_m_per_s)`` of a drive cycle in ``sim/data`` (1 Hz)."""
    if name not in CYCLES:
        raise ValueError(f"unknown drive cycle {name!r} (have {', '.join(CYCLES)})")
    table = np.loadtxt(resources.drive_cycle_path(name), delimiter=",", skiprows=1)
    return table[:, 0], table[:, 1]


def battery_power_w(vehicle: Vehicle, time_s: np.ndarray, speed_m_per_s: np.ndarray
                    ) -> np.ndarray:
    """Battery power (W) drawn by the vehicle along a speed trace; discharge positive."""
    v = speed_m_per_s
    accel = np.gradient(v, time_s)
    force = (vehicle.mass_kg * accel
             + 0.5 * vehicle.air_density_kg_per_m3 * vehicle.drag_coefficient
             * vehicle.frontal_area_m2 * v**2
             + np.where(v > 0.0, vehicle.mass_kg * 9.81 * vehicle.rolling_resistance, 0.0))
    wheel = force * v
    traction = np.minimum(np.where(wheel > 0, wheel / vehicle.drivetrain_efficiency, 0.0),
                          vehicle.traction_max_w)
    regen = np.where((wheel < 0) & (v > vehicle.regen_min_speed_m_per_s),
                     np.maximum(wheel * vehicle.drivetrain_efficiency
                                * vehicle.regen_fraction, -vehicle.regen_max_w), 0.0)
    return traction + regen + vehicle.auxiliary_w


def drive_cycle_power_w(name: str, vehicle: Vehicle | None = None, rate_hz: float = 10.0
                        ) -> np.ndarray:
    """Battery power (W, discharge positive) of a drive cycle resampled to ``rate_hz``.

    Speed is interpolated linearly from 1 Hz; the last second of the cycle is its end.
    """
    time_s, speed = load_cycle(name)
    t = np.arange(0.0, time_s[-1], 1.0 / rate_hz)
    return battery_power_w(vehicle or Vehicle(), t, np.interp(t, time_s, speed))


def cell_current_a(power_w: np.ndarray, watts_per_amp: float) -> np.ndarray:
    """Cell current (A, charge positive) for battery power (W, discharge positive).

    ``watts_per_amp`` is pack power per ampere of one cell (pack voltage × parallel
    strings); :func:`sim.profiles.build` picks it so one UDDS removes a set share of charge.
    """
    return -power_w / watts_per_amp
