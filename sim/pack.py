"""A simulated series pack: N simulated cells that differ, driven by one current.

Cell i is the simulated cell (:mod:`sim.cell`) with its capacity, every resistance (ohmic
and RC branches; time constants kept) and its start SOC scaled by seeded factors drawn
uniformly within ± the spread (:class:`PackSpread`: capacity ±3 %, resistance ±10 %,
start SOC ±3 points by default); a *weak* cell, if asked, has further × ``weak_capacity``
and × ``weak_resistance``. The pack current is the profile's (series: every cell carries
it); each cell voltage gets its own sensor noise, the current one sensor for all.
Given an ambient temperature, every cell heats itself (:mod:`sim.thermal`) in its own local
air: the ambient plus a seeded offset within ± ``PackSpread.ambient_k`` (a cell near the
inlet is cooler), and each cell's temperature sensor has its own seeded offset. Without
one the pack is isothermal at 25 °C (the cell file's resistances) and has no temperatures.
Current positive = charge; SI units.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import cast

import numpy as np

from bms_node.recording import Recording
from sim import profiles
from sim.cell import SimCellParams, load_params, simulate
from sim.profiles import Profile
from sim.sensor import Sensor, SensorParams
from sim.thermal import ThermalParams, measure_temperatures, simulate_thermal


@dataclass(frozen=True)
class PackSpread:
    """Cell-to-cell spread: uniform within ± each value; ``weak_cell`` (0-based, None for
    none) also gets × ``weak_capacity`` and × ``weak_resistance``."""

    capacity_frac: float = 0.03
    resistance_frac: float = 0.10
    soc_frac: float = 0.03
    weak_cell: int | None = None
    weak_capacity: float = 0.85
    weak_resistance: float = 1.3
    ambient_k: float = 2.0  # each cell's local air: the ambient ± this (K)


@dataclass(frozen=True)
class PackCells:
    """Per-cell factors (arrays of N) of a simulated pack, and each cell's start SOC."""

    capacity_factor: np.ndarray
    resistance_factor: np.ndarray
    soc0: np.ndarray
    ambient_offset_k: np.ndarray  # each cell's local air above the ambient (K)


@dataclass(frozen=True)
class PackRecording:
    """One run of a pack: ``time_s`` (T), pack ``current_a`` (T, measured), cell voltages
    ``voltage_v`` (T, N, measured) and ``soc_true`` (T, N); with an ambient temperature
    (°C) the cell temperatures (T, N, °C): ``temperature_c`` measured and
    ``temperature_true_c``."""

    time_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    soc_true: np.ndarray
    cells: PackCells
    ambient_c: float | None = None
    temperature_c: np.ndarray | None = None
    temperature_true_c: np.ndarray | None = None

    def cell(self, index: int) -> Recording:
        """Cell ``index`` as a single-cell recording (pack current, its own voltage)."""
        return Recording(self.time_s, self.current_a, self.voltage_v[:, index],
                         self.soc_true[:, index], source=f"pack cell {index}")


def draw_cells(count: int, soc0: float, seed: int, spread: PackSpread = PackSpread()
               ) -> PackCells:
    """Seeded factors of ``count`` cells around the start SOC ``soc0`` (fraction)."""
    if count < 1:
        raise ValueError(f"a pack needs at least 1 cell, got {count}")
    if spread.weak_cell is not None and not 0 <= spread.weak_cell < count:
        raise ValueError(f"weak cell {spread.weak_cell} outside 0..{count - 1}")
    rng = np.random.default_rng(seed)
    capacity = 1.0 + spread.capacity_frac * rng.uniform(-1.0, 1.0, count)
    resistance = 1.0 + spread.resistance_frac * rng.uniform(-1.0, 1.0, count)
    start = np.clip(soc0 + spread.soc_frac * rng.uniform(-1.0, 1.0, count), 0.0, 1.0)
    if spread.weak_cell is not None:
        capacity[spread.weak_cell] *= spread.weak_capacity
        resistance[spread.weak_cell] *= spread.weak_resistance
    ambient = spread.ambient_k * rng.uniform(-1.0, 1.0, count)  # drawn last: the rest unchanged
    return PackCells(capacity, resistance, start, ambient)


def cell_params(base: SimCellParams, capacity_factor: float,
                resistance_factor: float) -> SimCellParams:
    """``base`` with capacity and every resistance scaled (RC time constants kept)."""
    return dataclasses.replace(
        base, name=f"{base.name} x{capacity_factor:.3f}Q x{resistance_factor:.3f}R",
        capacity_ah=base.capacity_ah * capacity_factor,
        ohmic=dataclasses.replace(base.ohmic, r_ohm=base.ohmic.r_ohm * resistance_factor),
        branches=tuple(dataclasses.replace(b, r_ohm=b.r_ohm * resistance_factor)
                       for b in base.branches))


def simulate_pack(profile: str | Profile, cells: PackCells, seed: int = 0, noise: bool = True,
                  base: SimCellParams | None = None,
                  sensor_params: SensorParams | None = None,
                  samples: int | None = None, ambient_c: float | None = None,
                  thermal: ThermalParams | None = None) -> PackRecording:
    """Run ``profile`` (a name for :func:`sim.profiles.build` or a :class:`Profile`; its
    first ``samples`` samples if given) through every cell of ``cells``; sensor seeds
    ``seed`` (current, cell 0's voltage), seed + i. With ``ambient_c`` (°C) each cell
    self-heats (``thermal``, default :class:`ThermalParams`) from its local air, soaked."""
    if isinstance(profile, str):
        profile = profiles.build(profile)
    if samples is not None:
        profile = Profile(profile.time_s[:samples], profile.current_a[:samples],
                          profile.segment[:samples])
    base = base or load_params()
    runs, temperatures = [], []
    for i in range(len(cells.soc0)):
        params = cell_params(base, float(cells.capacity_factor[i]),
                             float(cells.resistance_factor[i]))
        if ambient_c is None:
            truth = simulate(profile, float(cells.soc0[i]), params)
        else:
            truth, temperature = simulate_thermal(
                profile, float(cells.soc0[i]), params,
                ambient_c + float(cells.ambient_offset_k[i]), thermal or ThermalParams())
            temperatures.append(temperature)
        runs.append(Sensor(sensor_params, seed + i).apply(truth) if noise else truth)
    true_c = np.stack(temperatures, axis=1) if temperatures else None
    return PackRecording(runs[0].time_s, runs[0].current_a,
                         np.stack([r.voltage_v for r in runs], axis=1),
                         # simulate() sets soc_true, and the sensor keeps it
                         np.stack([cast(np.ndarray, r.soc_true) for r in runs], axis=1), cells,
                         ambient_c,
                         None if true_c is None else (measure_temperatures(true_c, seed)
                                                      if noise else true_c),
                         true_c)
