"""Score the pack estimator on a CAN log of a pack (``bms-node evaluate --cells N LOG``).

The log's PACK_Measurement and PACK_CellVoltage frames go through the daemon's own
:class:`~bms_node.service.node.Node` (the same sample assembly, checks
and steps as ``bms-node run`` with ``pack.cells``), so evaluating a recorded pack and
running the daemon on a ``canplayer`` replay of it give the same estimates. Each stepped
sample's estimate is matched by alive counter to the truth frames that follow it in the
log (``SIM_CellTruth``: each cell's true SOC; ``SIM_Truth``: the pack's true usable SOC),
and every cell and the pack are scored with :func:`bms_node.evaluation.metrics.compute`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from bms_node.can.codec import TRUTH, FrameError, counter_signal
from bms_node.can.pack_codec import CELL_TRUTH, CELL_VOLTAGE, PackCodec
from bms_node.estimation.config import EstimatorConfig
from bms_node.estimation.kernel import PackEstimator
from bms_node.evaluation import metrics
from bms_node.io.canlog import log_frames
from bms_node.model.params import CellParams
from bms_node.recording import RecordingError
from bms_node.service.config import NodeConfig, PackConfig
from bms_node.service.node import Node


@dataclass(frozen=True)
class PackEvaluation:
    """Per stepped sample (T rows): time (s, sample index × period), each cell's estimate
    and σ (T, C), the pack's; the truths where the log has them (NaN where not)."""

    time_s: np.ndarray
    soc: np.ndarray
    soc_std: np.ndarray
    pack_soc: np.ndarray
    pack_soc_std: np.ndarray
    soc_true: np.ndarray
    pack_soc_true: np.ndarray
    min_cell: np.ndarray

    def within_2sigma(self) -> tuple[np.ndarray, float | None]:
        """Share of all samples (converged or not) with |e| ≤ 2σ: per cell (NaN without
        its truth), and the pack's (None without SIM_Truth)."""
        cells = np.mean(np.abs(self.soc - self.soc_true) <= 2.0 * self.soc_std, axis=0)
        cells = np.where(np.all(np.isfinite(self.soc_true), axis=0), cells, np.nan)
        if not np.all(np.isfinite(self.pack_soc_true)):
            return cells, None
        return cells, float(np.mean(np.abs(self.pack_soc - self.pack_soc_true)
                                    <= 2.0 * self.pack_soc_std))

    def cell_metrics(self, band_pct: float = metrics.BAND_PCT,
                     hold_s: float = metrics.HOLD_S) -> list[metrics.Metrics]:
        """Metrics of every cell against its true SOC (all None without SIM_CellTruth)."""
        return [metrics.compute(self.time_s, self.soc[:, c], self.soc_true[:, c],
                                self.soc_std[:, c], band_pct, hold_s)
                if np.all(np.isfinite(self.soc_true[:, c])) else metrics.Metrics(
                    *([None] * len(dataclasses.fields(metrics.Metrics))))
                for c in range(self.soc.shape[1])]

    def pack_metrics(self, band_pct: float = metrics.BAND_PCT,
                     hold_s: float = metrics.HOLD_S) -> metrics.Metrics | None:
        """Metrics of the pack SOC against SIM_Truth's (None without it)."""
        if not np.all(np.isfinite(self.pack_soc_true)):
            return None
        return metrics.compute(self.time_s, self.pack_soc, self.pack_soc_true,
                               self.pack_soc_std, band_pct, hold_s)


def evaluate_pack_log(path: Path, config: EstimatorConfig, cell: CellParams, cells: int,
                      node_cfg: NodeConfig, soc0: float | None = None, seed: int = 0,
                      dbc: Path | None = None) -> PackEvaluation:
    """Run the pack estimator over the log at ``path`` (see the module docstring).

    :raises RecordingError: unreadable log, or no complete sample of a ``cells`` pack in it.
    :raises ValueError: a start SOC outside [0, 1].
    """
    codec = PackCodec(cells, dbc)
    cfg = dataclasses.replace(node_cfg, pack=PackConfig(cells), initial_soc=node_cfg.initial_soc
                              if soc0 is None else soc0)  # given: no start from the voltages
    estimator = PackEstimator(config, cell, cells, soc0=soc0, seed=seed)
    node = Node(estimator, codec, cfg, 0.0)
    inputs = {codec.input_frame_id, codec.frame_id(CELL_VOLTAGE)}
    truth_ids = {codec.frame_id(CELL_TRUTH): CELL_TRUTH, codec.frame_id(TRUTH): TRUTH}
    period = cfg.timing.sample_period_s
    # per step: counter, sample index, soc, std, pack soc, pack std, min cell, truths
    rows: list[list] = []
    measured = np.zeros(cells, dtype=bool)  # cells that had a voltage in some sample
    index = -1
    for frame in log_frames(path):
        if frame.arbitration_id in inputs:
            stepped_before = node.diag.rx_accepted
            if node.on_frame(frame, frame.timestamp) and node.diag.rx_accepted > stepped_before:
                index += node.last_periods
                e, p = node.estimate, node.last_pack
                rows.append([node.last_counter, index, e.soc.copy(), e.soc_std.copy(), p.soc,
                             p.soc_std, p.min_cell, np.full(cells, np.nan), np.nan])
                measured |= ~np.isnan(e.innovation_v)  # NaN: no voltage of that cell used
        elif frame.arbitration_id in truth_ids:
            _match_truth(codec, frame, truth_ids[frame.arbitration_id], rows)
    if not rows:
        raise RecordingError(f"{path}: no complete sample of a {cells}-cell pack "
                             "(PACK_Measurement with PACK_CellVoltage frames)")
    if not measured.all():
        missing = (np.flatnonzero(~measured) + 1).tolist()
        raise RecordingError(f"{path}: cells {missing} have no valid voltage in any sample: "
                             f"is the pack {cells} cells?")
    return PackEvaluation(
        time_s=np.array([r[1] for r in rows]) * period,
        soc=np.array([r[2] for r in rows]), soc_std=np.array([r[3] for r in rows]),
        pack_soc=np.array([r[4] for r in rows]), pack_soc_std=np.array([r[5] for r in rows]),
        soc_true=np.array([r[7] for r in rows]), pack_soc_true=np.array([r[8] for r in rows]),
        min_cell=np.array([r[6] for r in rows]))


def _match_truth(codec: PackCodec, frame: can.Message, name: str, rows: list[list]) -> None:
    """Give the latest stepped sample with this truth frame's counter its truth."""
    try:
        if name == TRUTH:
            _, signals = codec.decode(frame)
            counter, values = int(signals[counter_signal(TRUTH)]), signals["SOC_True"] / 100
        else:
            group = codec.decode_cell_truth(frame)
            counter = group.counter
    except FrameError:
        return
    row = next((r for r in reversed(rows[-3:]) if r[0] == counter), None)
    if row is None:
        return
    if name == TRUTH:
        row[8] = values
    else:
        row[7][group.first:group.first + len(group.values)] = group.values
