"""SOC of every cell of a series pack in one batched filter, and the pack's usable SOC.

:class:`PackEstimator` runs the single-cell filter of :class:`.Estimator` (EKF, or EKPF
with each particle an EKF; state layout :mod:`.gaussian`) for C cells at once: the batch
is C × M rows, cell c owning rows c·M … c·M + M − 1. Every cell sees the pack current
(series: one current, charge > 0) and its own voltage; cells differ in their capacity and
resistance factors (× the shared cell file's capacity; × Rb and Rp, ÷ Cp) and in their
state. w_p (Eq. 6) is one for the pack: the pack current in C of the file's capacity.
Weights, resampling, the shared impedance SOC and the estimates are per cell; the numpy
calls of one step are paid once for the whole pack.

Supported: the configurations ``Estimator`` runs, without online ohmic tracking,
proposal sampling, Eq. 21 weighting or innovation-fed bias (each would need per-cell
bookkeeping this module does not keep); :class:`PackEstimator` refuses them by name.
With ``rest_check`` configured, every cell is checked at every rest of the pack against
its own rested voltage (:mod:`.rest`, one check for all cells) and restarted or narrowed
as :class:`.Estimator` does; the step's :class:`PackEstimate` carries the verdicts.

:func:`pack_soc` is the pack's usable SOC: charge the pack can still deliver over the
charge it can deliver plus take, both limited by the weakest cell in that direction.
No clocks, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from bms_node.estimation import gaussian
from bms_node.estimation.config import SPLIT_PASSES, EstimatorConfig
from bms_node.estimation.estimator import (
    MAX_DT_S,
    act_on_rest,
    measurement_variance,
    slow_after,
    time_update_over,
    uniform_count,
    widened_soc_var,
)
from bms_node.estimation.gaussian import BIAS, P00, P11, P22, ROWS, SOC, UP, ModelTables
from bms_node.estimation.rest import RestCheck, RestVerdicts
from bms_node.model.params import CellParams
from bms_node.model.wp import WpTracker


@dataclass(frozen=True)
class PackEstimate:
    """Per-cell filter output after one sample (arrays of C, cell order).

    :param soc: SOC of each cell, fraction in [0, 1].
    :param soc_std: 1σ SOC uncertainty of each cell.
    :param up_v: polarization voltage of each cell, V.
    :param innovation_v: measured minus predicted cell voltage, V (NaN without a voltage).
    :param model_mismatch_v: bias beyond what the model allows for, V (see
        :class:`.Estimate`), 0 where it is within.
    :param wp: DPR polarization weight of the pack current (one for all cells).
    :param rest: the rest check made before this sample's update (None: none was due);
        cells with outcome restart were restarted on their band, narrow ones conditioned
        on it.
    """

    soc: np.ndarray
    soc_std: np.ndarray
    up_v: np.ndarray
    innovation_v: np.ndarray
    model_mismatch_v: np.ndarray
    wp: float
    rest: RestVerdicts | None = None


@dataclass(frozen=True)
class PackSoc:
    """The pack's usable SOC (fraction), its 1σ, and the limiting cells (0-based index):
    ``min_cell`` empties first on discharge, ``max_cell`` fills first on charge."""

    soc: float
    soc_std: float
    min_cell: int
    max_cell: int


def pack_soc(soc: np.ndarray, soc_std: np.ndarray, capacity_ah: np.ndarray) -> PackSoc:
    """Usable pack SOC of series cells with SOC ``soc``, 1σ ``soc_std`` and capacities
    ``capacity_ah`` (A·h, per cell): with D = min_c SOC_c·Q_c (charge until the first cell
    is empty) and R = min_c (1 − SOC_c)·Q_c (room until the first cell is full), SOC =
    D / (D + R). Equal cells give their common SOC. σ by first-order propagation from the
    two limiting cells' σ (one cell limiting both ways: its own σ)."""
    soc, std, q = (np.asarray(v, dtype=float) for v in (soc, soc_std, capacity_ah))
    delivered, room = soc * q, (1.0 - soc) * q
    low, high = int(np.argmin(delivered)), int(np.argmin(room))
    d, r = float(delivered[low]), float(room[high])
    total = d + r
    if total <= 0.0:
        return PackSoc(float(soc[low]), float(std[low]), low, high)
    if low == high:
        return PackSoc(d / total, float(std[low]), low, high)
    # ∂SOC/∂SOC_low = r·Q_low / T², ∂SOC/∂SOC_high = d·Q_high / T²
    g_low, g_high = r * q[low] / total**2, d * q[high] / total**2
    sigma = math.hypot(g_low * std[low], g_high * std[high])
    return PackSoc(d / total, float(sigma), low, high)


def _per_cell(values: float | Sequence[float] | np.ndarray | None, cells: int, default: float,
              what: str) -> np.ndarray:
    """``values`` as C finite numbers (one number: every cell; None: ``default``)."""
    array = np.asarray(default if values is None else values, dtype=float)
    if array.ndim != 0 and array.shape != (cells,):
        raise ValueError(f"{what}: expected one number or {cells}, got shape {array.shape}")
    out = np.broadcast_to(array, (cells,)).copy()
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{what} must be finite, got {out.tolist()}")
    return out


class PackEstimator:
    """C cells × M particles of one configuration on one cell file (module docstring).

    :param cells: number of series cells C.
    :param soc0: start SOC, one for all cells or one per cell (default ``initial.soc``).
    :param capacity_factors: per cell, × the cell file's capacity (default 1).
    :param resistance_factors: per cell, × Rb and Rp, ÷ Cp (default 1).
    :raises ValueError: a configuration feature the pack does not support, or bad factors.
    """

    def __init__(self, config: EstimatorConfig, cell: CellParams, cells: int,
                 soc0: float | Sequence[float] | np.ndarray | None = None,
                 capacity_factors: Sequence[float] | np.ndarray | None = None,
                 resistance_factors: Sequence[float] | np.ndarray | None = None,
                 seed: int | None = None) -> None:
        if cells < 1:
            raise ValueError(f"a pack needs at least 1 cell, got {cells}")
        part = config.particles
        unsupported = [name for name, on in (
            ("ohmic_tracking", config.ohmic is not None),
            ("process_noise.bias_adapt_tau_s > 0", config.bias_adapt_tau_s > 0.0),
            ("particles.proposal_scale > 0", part is not None and part.proposal_scale > 0.0),
            ("particles.weighting other than 'full'",
             part is not None and part.weighting != "full")) if on]
        if unsupported:
            raise ValueError(f"estimator {config.name!r}: pack estimation does not support "
                             f"{', '.join(unsupported)}")
        # the cell file's identified model error (noise_source: cell) covers the cell it was
        # identified on, not the spread between a pack's cells: a pack takes the
        # configuration's constants (measured: a weak cell, -15 % Ah / +30 % R, read 23 points
        # low with σ 9 % under the identified noise)
        config = replace(config, noise_source="config")
        self.config, self.cell, self.cells = config, cell, cells
        self._m = part.count if part is not None else 1
        capacity = _per_cell(capacity_factors, cells, 1.0, "capacity_factors")
        resistance = _per_cell(resistance_factors, cells, 1.0, "resistance_factors")
        if np.any(capacity <= 0.0) or np.any(resistance <= 0.0):
            raise ValueError("capacity and resistance factors must be > 0")
        self.capacity_ah = cell.capacity_ah * capacity
        self._tables = ModelTables(cell, config.model)
        self._tables.capacity_factor = np.repeat(capacity, self._m)
        self._tables.resistance_factor = np.repeat(resistance, self._m)
        self._row_capacity_c = cell.capacity_c * self._tables.capacity_factor  # C, per row
        self._rng = np.random.default_rng(config.seed if seed is None else seed)
        self._tracker = (WpTracker(cell.wp_law, cell.capacity_ah)
                         if config.model == "dpr" else None)
        self._previous_current_a: float | None = None
        self._resistance = resistance  # per cell (C): also × the slow branch's r
        self._slow_v = 0.0  # the cell file's slow branch voltage (V) at factor 1
        self._transient_a = 0.0
        start = _per_cell(soc0, cells, config.soc0, "soc0")
        if np.any((start < 0.0) | (start > 1.0)):
            raise ValueError(f"initial SOC outside [0, 1]: {start.tolist()}")
        self._state = np.zeros((ROWS, cells * self._m))
        self._w = np.full((cells, self._m), 1.0 / self._m)
        self._log_w = np.log(self._w)
        self._draw(start)
        self._rest = RestCheck(config.rest, cell, cells) if config.rest is not None else None
        self.last: PackEstimate | None = None

    @property
    def particle_count(self) -> int:
        """Particles per cell (1 for the EKF)."""
        return self._m

    def step(self, current_a: float, voltages_v: Sequence[float] | np.ndarray,
             dt_s: float) -> PackEstimate:
        """Time update over ``dt_s`` (s) with the pack current (A, charge > 0), then correct
        each cell with its voltage (V, C values; NaN: that cell's voltage is missing in
        this sample, its cell is only predicted)."""
        current_a, dt_s = float(current_a), float(dt_s)
        if not math.isfinite(current_a):
            raise ValueError(f"current_a must be finite, got {current_a!r}")
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= MAX_DT_S):
            raise ValueError(f"dt_s must be in (0, {MAX_DT_S}] s, got {dt_s!r}")
        voltages = np.asarray(voltages_v, dtype=float)
        if voltages.shape != (self.cells,) or np.any(np.isinf(voltages)):
            raise ValueError(f"voltages_v: expected {self.cells} finite values or NaN, got "
                             f"{voltages.tolist() if voltages.size <= 8 else voltages.shape}")
        slow_v = slow_after(self.cell, self._slow_v, self._previous_current_a, current_a, dt_s)
        voltages = voltages - slow_v * self._resistance
        verdicts = None
        if (self._rest is not None and self._rest.observe(current_a, voltages, dt_s)
                and self.last is not None):
            verdicts = self._rest.judge(self.last.soc, self.last.soc_std)
            if verdicts is not None:
                part = self.config.particles
                state, self._w, self._log_w = act_on_rest(
                    self._state.reshape(ROWS, self.cells, self._m), self._w, verdicts,
                    uniform_count(part) if part is not None else 0, self.config.bias0_std_v)
                self._state = state.reshape(ROWS, self.cells * self._m)
        out = self._advance(current_a, dt_s, voltages)
        self._slow_v = slow_v
        if verdicts is not None:
            self.last = out = replace(out, rest=verdicts)
        return out

    # -- internals ------------------------------------------------------------------------

    def _draw(self, soc0: np.ndarray) -> None:
        """:meth:`.Estimator._draw` for every cell: start SOC ``soc0`` (C)."""
        cfg, part, c, m = self.config, self.config.particles, self.cells, self._m
        spread = part.initial_spread if part is not None and m > 1 else 0.0
        s = self._state
        s[:] = 0.0
        soc = np.repeat(soc0, m).reshape(c, m)
        up = np.full((c, m), cfg.up0_v)
        if spread > 0.0:
            assert part is not None
            z = self._rng.standard_normal((2, c, m))
            soc = np.clip(soc + math.sqrt(spread) * cfg.soc0_std * z[0], 0.0, 1.0)
            up = up + math.sqrt(spread) * cfg.up0_std_v * z[1]
            even = uniform_count(part)
            soc[:, :even] = (np.arange(even) + 0.5) / max(even, 1)
        s[SOC], s[UP] = soc.ravel(), up.ravel()
        s[P00] = (1.0 - spread) * cfg.soc0_std**2
        s[P11] = (1.0 - spread) * cfg.up0_std_v**2
        s[P22] = cfg.bias0_std_v**2

    def _cell_mean(self, weights: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Weighted mean per cell (C) of one state row (C·M)."""
        return np.einsum("cm,cm->c", weights, row.reshape(self.cells, self._m))

    def _advance(self, current_a: float, dt_s: float, voltages: np.ndarray) -> PackEstimate:
        cfg, part, m = self.config, self.config.particles, self._m
        previous = current_a if self._previous_current_a is None else self._previous_current_a
        wp = 0.0 if self._tracker is None else self._tracker.wp
        state = self._state.copy()  # commit only at the end: a failure leaves state intact
        prior_w = self._w
        tables = self._tables
        if m > 1 and part is not None and part.shared_impedance:
            tables.impedance_soc = np.repeat(self._cell_mean(prior_w, state[SOC]), m)
        else:
            tables.impedance_soc = None
        time_update_over(state, tables, cfg, previous, current_a, dt_s, wp,
                         self._row_capacity_c)
        transient = (self._transient_a * math.exp(-dt_s / cfg.transient_tau_s)
                     + abs(current_a - previous))
        r_v2 = measurement_variance(cfg, current_a, transient, dt_s)
        missing = np.isnan(voltages)
        rows = np.repeat(missing, m)
        predicted = state.copy() if missing.any() else state
        _, innovation, s_var, _ = gaussian.measurement_update(
            state, tables, current_a, np.repeat(np.where(missing, 0.0, voltages), m), r_v2,
            cfg.gate_sigma, cfg.split_soc_step, SPLIT_PASSES, cfg.bias_floor_std_v**2,
            cfg.quadrature_soc_std)
        if missing.any():  # no voltage: those rows keep their prediction, their weights
            state[:, rows] = predicted[:, rows]
            innovation[rows] = 0.0
        e_mean = np.where(missing, np.nan, self._cell_mean(prior_w, innovation))
        log_w, weights = self._log_w, self._w
        if part is not None:
            state, log_w, weights = self._reweight(state, log_w, innovation, s_var, dt_s,
                                                   rows)
        if not math.isfinite(np.add.reduce(state, axis=None)):
            raise FloatingPointError("pack estimator produced non-finite state; step discarded")
        self._state, self._log_w, self._w = state, log_w, weights
        self._previous_current_a = current_a
        self._transient_a = transient
        if self._tracker is not None:
            self._tracker.update(current_a, dt_s)
        self.last = self._estimate(e_mean)
        return self.last

    def _reweight(self, post: np.ndarray, log_w: np.ndarray, innovation: np.ndarray,
                  s_var: np.ndarray, dt_s: float, missing_rows: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each cell's particles × their predictive likelihood N(y; ŷ⁻, S) (none for the
        rows of cells without a voltage); systematic resampling of the cells whose N_eff
        fell below the threshold."""
        part, c, m = self.config.particles, self.cells, self._m
        assert part is not None
        temper = 1.0 if part.likelihood_tau_s <= 0.0 else min(1.0, dt_s / part.likelihood_tau_s)
        q_s = s_var + part.likelihood_std_v**2 if part.likelihood_std_v > 0.0 else s_var
        log_lik = innovation * innovation
        log_lik /= q_s
        log_lik += np.log(q_s)
        log_lik *= -0.5 * temper
        log_lik[missing_rows] = 0.0
        log_w = log_w + log_lik.reshape(c, m)
        log_w -= log_w.max(axis=1, keepdims=True)
        weights = np.exp(log_w)
        weights /= weights.sum(axis=1, keepdims=True)
        low = np.flatnonzero(1.0 / np.einsum("cm,cm->c", weights, weights)
                             < part.resample_threshold * m)
        if low.size:
            # systematic resampling of those cells at once: pointers (u_c + i)/M on each
            # cell's cumulative weights, offset by the cell's index to search one sorted array
            cumulative = np.cumsum(weights[low], axis=1)
            cumulative[:, -1] = 1.0
            pointers = (self._rng.random(low.size)[:, None] + np.arange(m)) / m
            offset = np.arange(low.size)[:, None]
            picked = np.searchsorted((cumulative + offset).ravel(),
                                     (pointers + offset).ravel(), side="right")
            picked = picked.reshape(low.size, m) - offset * m + (low * m)[:, None]
            index = np.arange(c * m).reshape(c, m)
            index[low] = picked
            post = post[:, index.ravel()]
            log_w = log_w.copy()
            weights = weights.copy()
            log_w[low] = -math.log(m)
            weights[low] = 1.0 / m
        return post, log_w, weights

    def _estimate(self, innovation_v: np.ndarray) -> PackEstimate:
        """Per-cell mixture moments; a bias beyond ``mismatch_bias_sigma`` × its σ widens
        the SOC σ by the SOC shift its excess could hide (as :meth:`.Estimator._estimate`)."""
        w, s, cfg, t = self._w, self._state, self.config, self._tables
        soc = np.clip(self._cell_mean(w, s[SOC]), 0.0, 1.0)
        spread = s[SOC].reshape(self.cells, self._m) - soc[:, None]
        var = np.maximum(np.einsum("cm,cm->c", w, s[P00].reshape(spread.shape) + spread**2),
                         0.0)
        mismatch = np.zeros(self.cells)
        if cfg.mismatch_bias_sigma > 0.0 and cfg.bias_std_v > 0.0:
            mismatch = np.maximum(np.abs(self._cell_mean(w, s[BIAS]))
                                  - cfg.mismatch_bias_sigma * cfg.bias_std_v, 0.0)
            if np.any(mismatch > 0.0):
                var = np.where(mismatch > 0.0, widened_soc_var(t, soc, var, mismatch), var)
        return PackEstimate(
            soc=soc, soc_std=np.sqrt(var), up_v=self._cell_mean(w, s[UP]),
            innovation_v=innovation_v, model_mismatch_v=mismatch,
            wp=0.0 if self._tracker is None else self._tracker.wp)
