"""One input end to end as ``bms-node evaluate`` runs it: load, run, and the ``--json`` form.

``bms-node evaluate`` and ``bms-node fleet`` (one Dask task per log) both call these, so a
fleet's figures are a single run's figures by construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bms_node import resources
from bms_node.calibration import CurrentSensor
from bms_node.can.signal_map import load_signal_map
from bms_node.estimation import EstimatorConfig
from bms_node.evaluation import metrics
from bms_node.evaluation.evaluate import PieceSink, Result, evaluate_pieces, to_json
from bms_node.evaluation.inputs import PROFILE_PREFIX, Pieces, load_recording, open_recording
from bms_node.evaluation.pack import PackEvaluation
from bms_node.evaluation.power import Plant
from bms_node.model import load_cell
from bms_node.recording import Recording


@dataclass(frozen=True)
class Settings:
    """How ``evaluate`` scores an input: cell file, estimator start SOC (fraction), seed,
    current-sensor calibration, convergence band (SOC %), hold time (s) and the cell
    temperature (°C) of a recording without one."""

    cell: Path
    soc0_est: float = 0.5
    seed: int = 0
    sensor: CurrentSensor = field(default_factory=CurrentSensor)
    band_pct: float = metrics.BAND_PCT
    hold_s: float = metrics.HOLD_S
    temperature_c: float | None = None  # °C for a recording without a temperature_c column


def evaluate_source(source: str | Path, configs: Sequence[str | EstimatorConfig],
                    settings: Settings, *, soc0_true: float | None = None, noise: bool = True,
                    dbc: Path | None = None, signal_map: Path | None = None,
                    on_piece: PieceSink | None = None, keep: bool = False
                    ) -> tuple[Pieces, list[Result]]:
    """Open ``source`` (a file or ``profile:NAME``; CAN logs decoded with ``signal_map``
    and/or ``dbc``) and run every configuration over it, piece by piece (a recording CSV
    streamed: memory of a piece and of the metrics, not of the file); ``on_piece`` sees
    each piece's trace, ``keep`` keeps the whole traces in the results. Returns the
    (calibrated) input's pieces and the results.

    :raises SignalMapError, DbcError: unusable map or DBC (configuration).
    :raises RecordingError, CellFileError, EstimatorConfigError: bad input or settings.
    """
    smap = load_signal_map(signal_map) if signal_map is not None else None
    raw = open_recording(source, soc0_true=soc0_true, seed=settings.seed, noise=noise,
                         dbc=dbc, signal_map=smap)
    temperature_c = settings.temperature_c

    def prepared(piece: Recording) -> Recording:
        """The piece calibrated, with ``--temperature-c`` where it has no temperature."""
        if temperature_c is not None and piece.temperature_c is None:
            piece = replace(piece, temperature_c=np.full(len(piece), temperature_c))
        return settings.sensor.apply(piece)

    pieces = Pieces(lambda: (prepared(p) for p in raw))
    cell = load_cell(settings.cell)
    results = evaluate_pieces(configs, cell, lambda: iter(pieces), settings.soc0_est,
                              seed=settings.seed, band_pct=settings.band_pct,
                              hold_s=settings.hold_s, on_piece=on_piece, keep=keep,
                              plant=simulated_plant(source, soc0_true, settings.seed))
    return pieces, results


def simulated_plant(source: str | Path, soc0_true: float | None, seed: int) -> Plant | None:
    """The simulated cell a ``profile:`` input came from (its exact current), for the state
    of power's closed loop; None for recorded inputs."""
    if not str(source).startswith(PROFILE_PREFIX):
        return None
    from sim.cell import load_params

    truth = load_recording(source, soc0_true=soc0_true, seed=seed, noise=False)
    assert truth.soc_true is not None  # a simulated recording has its truth
    return Plant(load_params(), truth.time_s, truth.current_a, float(truth.soc_true[0]))


def report(source: str | Path, settings: Settings, results: Sequence[Result],
           soc0_true: float | None) -> dict[str, Any]:
    """What ``evaluate --json`` prints for a run of :func:`evaluate_source`."""
    return {"source": str(source), "cell": str(settings.cell), "soc0_est": settings.soc0_est,
            "soc0_true": soc0_true, "seed": settings.seed,
            "current_offset_a": settings.sensor.offset_a, "current_gain": settings.sensor.gain,
            "band_pct": settings.band_pct, "hold_s": settings.hold_s,
            "results": to_json(results)}


def evaluate_pack_source(log: Path, config: str | Path, cells: int, settings: Settings,
                         dbc: Path | None = None) -> PackEvaluation:
    """``evaluate --cells N LOG``: the daemon's pack node over a CAN log of ``cells``
    series cells, with the shipped node.yaml.

    :raises DbcError: unusable DBC (configuration).
    :raises RecordingError, CellFileError, EstimatorConfigError, ValueError: bad input.
    """
    from bms_node.estimation import load_config
    from bms_node.evaluation.pack import evaluate_pack_log
    from bms_node.service.config import load_config as load_node_config

    return evaluate_pack_log(log, load_config(config), load_cell(settings.cell), cells,
                             load_node_config(resources.node_yaml_path()),
                             soc0=settings.soc0_est, seed=settings.seed, dbc=dbc)


def pack_report(log: str | Path, config: str | Path, cells: int, settings: Settings,
                result: PackEvaluation) -> dict[str, Any]:
    """What ``evaluate --cells N --json`` prints for a run of :func:`evaluate_pack_source`."""
    cell_metrics = result.cell_metrics(settings.band_pct, settings.hold_s)
    pack = result.pack_metrics(settings.band_pct, settings.hold_s)
    cells_2sigma, pack_2sigma = result.within_2sigma()
    return {"source": str(log), "config": str(config), "cells": cells,
            "samples": len(result.time_s),
            "cell_metrics": [m.to_dict() for m in cell_metrics],
            "pack_metrics": None if pack is None else pack.to_dict(),
            "cell_within_2sigma_all": [None if np.isnan(v) else float(v) for v in cells_2sigma],
            "pack_within_2sigma_all": pack_2sigma,
            "final_pack_soc": float(result.pack_soc[-1]),
            "final_min_cell": int(result.min_cell[-1]) + 1}
