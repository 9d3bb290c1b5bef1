"""Scenarios: a profile run through the simulated cell and the sensors, as a Recording.

The CSV form is :mod:`bms_node.recording`'s: ``time_s, current_a, voltage_v, soc_true,
up_true_v, segment`` (10 Hz; current positive = charge; measured current and voltage when
``noise`` is on, exact otherwise; ``soc_true`` and ``up_true_v`` always the cell's truth).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bms_node.recording import Recording, write_csv
from sim import profiles
from sim.cell import SimCellParams, simulate
from sim.profiles import Profile
from sim.sensor import Sensor, SensorParams


def make_recording(profile: str | Profile, soc0: float | None = None, seed: int = 0,
                   noise: bool = True, cell_params: SimCellParams | None = None,
                   sensor_params: SensorParams | None = None, **options: Any) -> Recording:
    """Simulate ``profile`` (a :class:`Profile` or a name for :func:`sim.profiles.build`,
    with ``options``) from a rested cell at ``soc0``.

    :param soc0: start SOC; default the profile's design start (``profiles.DEFAULT_SOC0``:
        0.1 for ``validation``, 1.0 for the ``ident-*`` tests), 0.1 for a Profile object.
    :param seed: sensor noise seed.
    :param noise: apply the sensor model (noise, offset, quantization) to current and voltage.
    """
    if isinstance(profile, str):
        if soc0 is None:
            soc0 = profiles.DEFAULT_SOC0.get(profile, 0.1)
        profile = profiles.build(profile, **options)
    elif options:
        raise ValueError(f"profile options {sorted(options)} need a profile name")
    truth = simulate(profile, 0.1 if soc0 is None else soc0, cell_params)
    return Sensor(sensor_params, seed).apply(truth) if noise else truth


def export_csv(name: str | Profile, path: str | Path, soc0: float | None = None,
               seed: int = 0, noise: bool = True, **options: Any) -> Recording:
    """Write :func:`make_recording`'s result to ``path`` in the recording CSV form."""
    recording = make_recording(name, soc0, seed, noise, **options)
    write_csv(recording, path)
    return recording
