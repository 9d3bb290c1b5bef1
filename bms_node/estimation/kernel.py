"""The filter: SOC of C series cells × M particles in one batch; one cell is C = 1.

:class:`PackEstimator` is the EKF (M = 1) or the EKPF (M particles, each an EKF) over the
DPR or Thevenin model for every cell of a series pack at once (:class:`.Estimator` is its
front for one cell). The batch is C × M rows of :mod:`.gaussian`'s state layout, cell c
owning rows c·M … c·M + M − 1. Every cell sees the pack current (series: one current in A,
charge > 0; ``dt_s`` from the measurement's own time base) and its own voltage (V); cells
differ in their capacity and resistance factors (× the shared cell file's capacity; × Rb
and Rp, ÷ Cp) and in their state. w_p (Eq. 6) is one for the pack: the pack current in C
of the file's capacity; the improved-Euler step (Eqs. 8–10) takes the previous sample's
current. Weights, resampling, the shared impedance SOC, the innovation-fed bias, online
ohmic tracking (one tracker per cell) and the estimates are per cell; the numpy calls of
one step are paid once for the whole pack. With ``rest_check`` configured every cell is
checked at every rest against its own rested voltage (:mod:`.rest`, one check for all
cells): a contradicted SOC restarts on the voltage's range, one the voltage says more
about is conditioned on it; the step's :class:`PackEstimate` carries the verdicts.

A pack of one cell with factors 1 takes the scalar paths of :mod:`.gaussian` (one
impedance, Python floats), so it is bit for bit the single-cell filter. No clocks, no I/O.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bms_node.estimation import gaussian, noise, power, resampling
from bms_node.estimation.capacity import CapacityLearner
from bms_node.estimation.config import SPLIT_PASSES, EstimatorConfig, ParticleConfig
from bms_node.estimation.gaussian import (
    BIAS,
    P00,
    P01,
    P02,
    P11,
    P12,
    P22,
    ROWS,
    SOC,
    UP,
    ModelTables,
)
from bms_node.estimation.ohmic import OhmicTracker
from bms_node.estimation.rest import NARROW, RESTART, RestCheck, RestVerdicts
from bms_node.model import slow
from bms_node.model.params import CellParams
from bms_node.model.temperature import CP, RB, RP, RPC
from bms_node.model.wp import WpTracker

SNAPSHOT_VERSION = 1
MAX_SUBSTEP_S = 1.0
MAX_DT_S = 3600.0
TINY_STD = 1e-150  # stands in for a zero Cholesky pivot (a state with no variance)
UNIFORM_SOC_VAR = 1.0 / 12.0  # SOC uniform on [0, 1]: knowing nothing

Values = float | Sequence[float] | np.ndarray


@dataclass
class PackEstimate:
    """Per-cell filter output after one sample (arrays of C, cell order).

    :param soc: SOC of each cell, fraction in [0, 1] (weighted mean over its particles).
    :param soc_std: 1σ SOC uncertainty (mixture: particle covariances plus spread).
    :param up_v: polarization voltage Up of each cell, V.
    :param innovation_v: measured minus predicted cell voltage, V (NaN without a voltage).
    :param model_mismatch_v: how far the voltage bias estimate lies beyond what the model
        allows for (``mismatch_bias_sigma`` × ``bias_std_v``), V; 0 while the voltage is
        consistent with the model; with online ohmic tracking at least
        |``rb_scale`` − 1|·Rp·|I| (the polarization error a cell with a moved resistance
        may have). When > 0, ``soc_std`` includes the farthest SOC shift whose OCV change
        stays within it (capped at the σ of a uniform SOC, 1/√12).
    :param wp: DPR polarization weight of the pack current in [0, 1] (0 for Thevenin).
    :param rp_ohm: polarization resistance of each cell used in the step, Ω.
    :param voltage_pred_v: predicted terminal voltage before the correction, V.
    :param rb_scale: factor on each cell's Rb from online ohmic tracking (1 without).
    :param rest: the rest check made before this sample's update (None: none was due);
        cells with outcome restart were restarted on their band, narrow ones conditioned
        on it (:func:`act_on_rest`).
    :param capacity_ah: each cell's capacity the step used, A·h (learned with
        ``capacity_learning``, else the cell file's × its factor).
    :param capacity_std_ah: its 1σ, A·h (None: not learned).
    """

    soc: np.ndarray
    soc_std: np.ndarray
    up_v: np.ndarray
    innovation_v: np.ndarray
    model_mismatch_v: np.ndarray
    wp: float
    rp_ohm: np.ndarray
    voltage_pred_v: np.ndarray
    rb_scale: np.ndarray
    rest: RestVerdicts | None = None
    capacity_ah: np.ndarray | None = None
    capacity_std_ah: np.ndarray | None = None


def per_cell(values: Values | None, cells: int, default: float, what: str) -> np.ndarray:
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

    The configuration enters the filter here, in the constructor, and nowhere else:
    :attr:`config` is the one it runs.

    :param cells: number of series cells C (1: a single cell).
    :param soc0: start SOC, one for all cells or one per cell (default ``initial.soc``).
    :param capacity_factors: per cell, × the cell file's capacity (default 1).
    :param resistance_factors: per cell, × Rb and Rp, ÷ Cp (default 1).
    :param seed: RNG seed of the particle filter (default: the configuration's ``seed``).
    :raises ValueError: bad cell count, factors or start SOC.
    """

    def __init__(self, config: EstimatorConfig, cell: CellParams, cells: int = 1,
                 soc0: Values | None = None, capacity_factors: Values | None = None,
                 resistance_factors: Values | None = None, seed: int | None = None) -> None:
        if cells < 1:
            raise ValueError(f"a pack needs at least 1 cell, got {cells}")
        config = noise.resolve(config, cell)  # the cell file's model error, if configured
        self.config, self.cell, self.cells = config, cell, cells
        self._noise = noise.SlowError(config, cell, cells)
        self._particles = part = config.particles
        self._m = m = part.count if part is not None else 1
        capacity = per_cell(capacity_factors, cells, 1.0, "capacity_factors")
        resistance = per_cell(resistance_factors, cells, 1.0, "resistance_factors")
        if np.any(capacity <= 0.0) or np.any(resistance <= 0.0):
            raise ValueError("capacity and resistance factors must be > 0")
        self.capacity_ah = cell.capacity_ah * capacity
        self._factors = capacity, resistance
        self._slow_scale: float | np.ndarray = 1.0  # × the slow branch voltage per cell
        self._tables = ModelTables(cell, config.model)
        # one cell as its file has it: scalar factors, one impedance (the single-cell paths)
        self._one = cells == 1 and capacity[0] == 1.0 and resistance[0] == 1.0
        self._row_capacity_c: float | np.ndarray = cell.capacity_c
        if not self._one:
            self._tables.capacity_factor = np.repeat(capacity, m)
            self._tables.resistance_factor = np.repeat(resistance, m)
            self._row_capacity_c = cell.capacity_c * self._tables.capacity_factor
            self._slow_scale = resistance
        self._cell_id = cell_fingerprint(cell)
        self._rng = np.random.default_rng(config.seed if seed is None else seed)
        self._state = np.zeros((ROWS, cells * m))
        self._log_w, self._w = equal_weights(cells, m)
        self._tracker = (WpTracker(cell.wp_law, cell.capacity_ah)
                         if config.model == "dpr" else None)
        self._ohmic = ([OhmicTracker(config.ohmic, cell.rb_step_ratio) for _ in range(cells)]
                       if config.ohmic is not None else None)
        self._previous_current_a: float | None = None
        self._transient_a = 0.0
        self._slow_v = 0.0  # the cell file's slow branch voltage (V) at factor 1
        self._excess = np.zeros((2, cells))  # smoothed innovation² and its variance S (V²)
        self._rb_scale = np.ones(cells)  # each cell's Rb scale from its ohmic tracker
        self._rb_moved = False  # some cell's Rb scale is not 1
        self._resamples = 0
        self._rest = RestCheck(config.rest, cell, cells) if config.rest is not None else None
        self.temperature_c: np.ndarray | None = None  # each cell's, as last used (°C)
        if cell.temperature is not None:
            self._at_temperature(cell.temperature.reference_c)
        start = per_cell(soc0, cells, config.soc0, "soc0")
        if np.any((start < 0.0) | (start > 1.0)):
            raise ValueError(f"initial SOC outside [0, 1]: {start.tolist()}")
        self._learner = (CapacityLearner(config.capacity, self.capacity_ah,
                                         cell.coulombic_efficiency, config.soc_var_per_s,
                                         config.soc_var_per_as)
                         if config.capacity is not None else None)
        self._draw(start, np.full(cells, config.soc0_std), config.up0_v)
        self.last: PackEstimate | None = None

    # -- public API ---------------------------------------------------------------------

    @property
    def particle_count(self) -> int:
        """Particles per cell (1 for the EKF)."""
        return self._m

    @property
    def resample_count(self) -> int:
        """How many times some cell's particle cloud was resampled."""
        return self._resamples

    def step(self, current_a: float, voltages_v: Values, dt_s: float,
             temperatures_c: Values | None = None) -> PackEstimate:
        """Time update over ``dt_s`` (s) with the pack current (A, charge > 0), then correct
        each cell with its voltage (V, C values; NaN: that cell's voltage is missing in
        this sample, its cell is only predicted), after the rest check if one is due.
        ``temperatures_c``: each cell's temperature (°C, one for all or C finite values;
        None: as at the last step) where the cell file has a temperature axis."""
        current_a, dt_s = check_inputs(current_a, dt_s)
        voltages = np.asarray(voltages_v, dtype=float)
        if voltages.shape != (self.cells,) or np.any(np.isinf(voltages)):
            raise ValueError(f"voltages_v: expected {self.cells} finite values or NaN, got "
                             f"{voltages.tolist() if voltages.size <= 8 else voltages.shape}")
        missing = np.isnan(voltages)
        return self.correct(current_a, voltages, dt_s, missing if missing.any() else None,
                            temperatures_c)

    def correct(self, current_a: float, voltages: np.ndarray, dt_s: float,
                missing: np.ndarray | None = None,
                temperatures_c: Values | None = None) -> PackEstimate:
        """:meth:`step` for inputs already checked (:func:`check_inputs`; ``voltages`` C
        floats, ``missing`` the cells without one, None: every cell has its voltage)."""
        self._at_temperature(temperatures_c)
        slow_v = slow_after(self.cell, self._slow_v, self._previous_current_a, current_a, dt_s)
        if slow_v:  # the rest of the model sees the cells without their slow branch
            voltages = voltages - slow_v * self._slow_scale
        verdicts = None
        if (self._rest is not None and self._rest.observe(current_a, voltages, dt_s)
                and self.last is not None):
            verdicts = self._rest.judge(self.last.soc, self.last.soc_std)
            if (verdicts is not None and verdicts.final and self._learner is not None
                    and self._learner.anchor(verdicts.voltage_low, verdicts.voltage_high).any()):
                self._set_capacity()
            if verdicts is not None:
                state, self._w, self._log_w = act_on_rest(
                    self._state.reshape(ROWS, self.cells, self._m), self._w, verdicts,
                    uniform_count(self._particles) if self._particles else 0,
                    self.config.bias0_std_v)
                self._state = state.reshape(ROWS, self.cells * self._m)
        out = self._advance(current_a, dt_s, voltages, missing, slow_v, verdicts)
        self._slow_v = slow_v
        return out

    def predict_only(self, current_a: float, dt_s: float,
                     temperatures_c: Values | None = None) -> PackEstimate:
        """Time update without a measurement (stale or invalid voltages): σ grows
        (``temperatures_c`` as in :meth:`step`)."""
        current_a, dt_s = check_inputs(current_a, dt_s)
        self._at_temperature(temperatures_c)
        slow_v = slow_after(self.cell, self._slow_v, self._previous_current_a, current_a, dt_s)
        if self._rest is not None:
            self._rest.follow(current_a, dt_s)
        out = self._advance(current_a, dt_s, None, None, 0.0, None)
        self._slow_v = slow_v
        return out

    def init_from_voltage(self, voltages_v: Values) -> PackEstimate:
        """Restart knowing only that the next :meth:`step` brings these voltages (V, C).

        With the exact-moment update (``quadrature_soc_std`` set) the filter restarts from
        its configured wide prior (SOC ``initial.soc`` ± ``initial.soc_std``, Up and bias
        unknown as at the start) and leaves the SOC to the sample's own update, which
        takes the current and an unknown polarization into account (a start under load
        is not a rest). Otherwise (tangent update) SOC = Uocv⁻¹(voltage), Up = 0, as after
        rest, with σ ``rest_voltage_std_v`` divided by the OCV slope there (large on the
        flat plateau), capped at the configured initial σ.
        """
        voltages = np.asarray(voltages_v, dtype=float)
        if voltages.shape != (self.cells,) or not np.all(np.isfinite(voltages)):
            raise ValueError(f"voltage_v must be {self.cells} finite values, got "
                             f"{voltages.tolist() if voltages.size <= 8 else voltages.shape}")
        t, cfg, c = self._tables, self.config, self.cells
        if cfg.quadrature_soc_std is not None:
            soc, std, up_v = np.full(c, cfg.soc0), np.full(c, cfg.soc0_std), cfg.up0_v
        else:
            soc = np.interp(voltages, t.ocv, t.soc_axis)
            _, slope = t.for_rows(slice(None, None, self._m)).output(soc, 0.0)
            std = cfg.rest_voltage_std_v / np.maximum(slope, 1e-9)
            std, up_v = np.minimum(np.maximum(std, 1e-3), cfg.soc0_std), 0.0
        self._draw(soc, std, up_v)
        self._log_w, self._w = equal_weights(c, self._m)
        self._transient_a = 0.0
        self._excess = np.zeros((2, c))
        self._slow_v = 0.0  # its history is unknown: the bias state covers what is left
        for tracker in self._ohmic or ():
            tracker.gap()
        if self._rest is not None:
            self._rest.forget()
        if self._learner is not None:
            self._learner.gap()
        rp_ohm = np.interp(soc, t.soc_axis, t.rpt) * self._factors[1]
        self.last = self._estimate(rp_ohm, voltages, np.full(c, np.nan), None, None)
        return self.last

    def widen_soc(self, extra_std: float) -> None:
        """Widen every cell's SOC by ``extra_std`` (1σ, SOC fraction): it may have moved by
        that much unobserved (e.g. while the daemon was off). Split as the start σ is:
        ``initial_spread`` of the variance moves the particles (random shifts, clipped to
        [0, 1]), the rest is added to each particle's SOC variance; Up and bias are kept.
        Unclipped, the mixture's SOC variance grows by ``extra_std``². A rest in progress
        is broken (the time in between was not observed)."""
        extra_std = float(extra_std)
        if not (math.isfinite(extra_std) and extra_std >= 0.0):
            raise ValueError(f"extra_std must be finite and >= 0, got {extra_std!r}")
        s = self._state
        spread = self._spread()
        if spread > 0.0:
            shift = math.sqrt(spread) * extra_std * self._rng.standard_normal(s.shape[1])
            s[SOC] = np.clip(s[SOC] + shift, 0.0, 1.0)
        s[P00] += (1.0 - spread) * extra_std * extra_std
        if self._rest is not None:
            self._rest.forget()
        if self._learner is not None:
            self._learner.gap()

    def restrict_soc(self, soc_low: Values, soc_high: Values) -> None:
        """Only SOC in [``soc_low``, ``soc_high``] (fractions; one for all cells or one per
        cell) is possible now (e.g. a rested voltage said so): the SOC is restarted uniform
        on that band — particles evenly over it with equal weights, each with the variance
        of its share (one Gaussian: the band's mean and variance) and no SOC correlations;
        Up is kept, the bias restarts at 0 with σ ``initial.bias_std_v`` (what it held
        explained the old SOC)."""
        low, high = (np.broadcast_to(np.asarray(v, dtype=float), (self.cells,))
                     for v in (soc_low, soc_high))
        if not np.all((low >= 0.0) & (low <= high) & (high <= 1.0)):
            raise ValueError(f"SOC band [{_show(low)}, {_show(high)}] is not inside [0, 1]")
        self._state = uniform_on_band(
            self._state.reshape(ROWS, self.cells, self._m), np.arange(self.cells), low, high,
            self.config.bias0_std_v).reshape(ROWS, self.cells * self._m)
        self._log_w, self._w = equal_weights(self.cells, self._m)

    def power_view(self) -> power.FilterView:
        """The state the state of power predicts from (:func:`.power.view_of`), as of the
        last step (before any: the start)."""
        c, m = self.cells, self._m
        last = self.last
        soc_std = last.soc_std if last is not None else np.zeros(c)
        effective = (self._noise.current_c if self._noise.started
                     else np.full(c, abs(self._previous_current_a or 0.0) / self.cell.capacity_ah))
        return power.view_of(
            self._state.reshape(ROWS, c, m), self._w, soc_std, self.capacity_ah,
            self._factors[1] * self._rb_scale, self._factors[1],
            np.broadcast_to(self._slow_v * self._slow_scale, (c,)), effective,
            0.0 if self._tracker is None else self._tracker.wp, self.config.voltage_std_v,
            self.config.bias_std_v)

    def snapshot(self) -> dict[str, Any]:
        """JSON-serializable state that :meth:`restore` resumes exactly. Per-cell entries
        run cell by cell: ``state`` (9, C·M), ``log_weights`` (C·M), ``excess_v2`` (2·C:
        every cell's smoothed innovation², then every cell's S), ``ohmic_tracker`` (one
        state, or a list of C)."""
        capacity, resistance = self._factors
        ohmic = None if self._ohmic is None else [t.state() for t in self._ohmic]
        return {
            "version": SNAPSHOT_VERSION,
            "config": self.config.name,
            "cell": self._cell_id,
            "cell_name": self.cell.name,
            "model": self.config.model,
            "cells": self.cells,
            "capacity_factors": capacity.tolist(),
            "resistance_factors": resistance.tolist(),
            "particles": self._m,
            "state": self._state.tolist(),
            "log_weights": self._log_w.ravel().tolist(),
            "previous_current_a": self._previous_current_a,
            "transient_a": self._transient_a,
            "excess_v2": self._excess.ravel().tolist(),
            "slow_v": self._slow_v,
            "resamples": self._resamples,
            "wp_tracker": None if self._tracker is None else self._tracker.state(),
            "ohmic_tracker": ohmic[0] if ohmic is not None and self.cells == 1 else ohmic,
            "rest_check": None if self._rest is None else self._rest.state(),
            "slow_error": self._noise.state(),
            "capacity": None if self._learner is None else self._learner.state(),
            "rng": self._rng.bit_generator.state,
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Resume from :meth:`snapshot` output; raises ValueError (state unchanged) if the
        snapshot does not fit this estimator (model, particles, cell file, cell count or
        factors) or is malformed."""
        def bad(message: str) -> ValueError:
            return ValueError(f"estimator snapshot: {message}")

        c, m = self.cells, self._m
        try:
            if snapshot["version"] != SNAPSHOT_VERSION:
                raise bad(f"version {snapshot['version']!r}, expected {SNAPSHOT_VERSION}")
            if snapshot["model"] != self.config.model or snapshot["particles"] != m:
                raise bad(f"made for model {snapshot['model']!r} with {snapshot['particles']!r} "
                          f"particles, this estimator is {self.config.model!r} with {m}")
            cells = snapshot.get("cells", 1)  # absent in single-cell state files
            if cells != c:
                raise bad(f"made for {cells!r} cells, this estimator has {c}")
            factors = [np.array(snapshot.get(key, [1.0] * c), dtype=float)
                       for key in ("capacity_factors", "resistance_factors")]
            if not all(np.array_equal(a, b) for a, b in zip(factors, self._factors,
                                                            strict=True)):
                raise bad(f"made for cell factors {[f.tolist() for f in factors]}, this "
                          f"estimator has {[f.tolist() for f in self._factors]}")
            state = np.array(snapshot["state"], dtype=float)
            log_w = np.array(snapshot["log_weights"], dtype=float)
            prev = snapshot["previous_current_a"]
            prev = None if prev is None else float(prev)
            transient = float(snapshot["transient_a"])
            excess = np.array(snapshot["excess_v2"], dtype=float)
            if excess.shape != (2 * c,):
                raise bad(f"excess_v2 must hold {2 * c} numbers")
            slow_v = float(snapshot.get("slow_v", 0.0))  # absent in older state files
            if not math.isfinite(slow_v):
                raise bad(f"slow_v not finite: {slow_v!r}")
            resamples = int(snapshot["resamples"])
            rng = np.random.default_rng()
            rng.bit_generator.state = snapshot["rng"]
            tracker_state = snapshot["wp_tracker"]
            ohmic_state = snapshot.get("ohmic_tracker")  # absent in older state files
            cell_id = snapshot.get("cell", self._cell_id)  # absent in older state files
            if cell_id != self._cell_id:
                raise bad(f"made for another cell ({snapshot.get('cell_name')!r}, parameters "
                          f"{cell_id}); this estimator runs {self.cell.name!r} ({self._cell_id})")
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith("estimator snapshot"):
                raise
            raise bad(f"malformed ({exc!r})") from None
        if state.shape != (ROWS, c * m) or log_w.shape != (c * m,):
            raise bad(f"state shape {state.shape} / weights {log_w.shape}, expected "
                      f"({ROWS}, {c * m}) / ({c * m},)")
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(log_w))
                and np.all(np.isfinite(excess))):
            raise bad("non-finite values")
        if np.any((state[SOC] < 0) | (state[SOC] > 1)):
            raise bad("SOC outside [0, 1]")
        if not _positive_semidefinite(state):
            raise bad("covariance not positive definite")
        tracker = None
        if self._tracker is not None:
            if tracker_state is None:
                raise bad("missing wp_tracker state for the DPR model")
            tracker = WpTracker(self.cell.wp_law, self.cell.capacity_ah)
            tracker.set_state(tracker_state)
        ohmic = self._ohmic
        if ohmic is not None and ohmic_state is not None:
            states = ohmic_state if isinstance(ohmic_state, list) else [ohmic_state]
            if len(states) != c:
                raise bad(f"ohmic tracker state for {len(states)} cells, expected {c}")
            ohmic = [OhmicTracker(t.settings, t.reference) for t in ohmic]
            try:
                for t, s in zip(ohmic, states, strict=True):
                    t.set_state(s)
            except ValueError as exc:
                raise bad(str(exc)) from None
        rest = self._rest
        if rest is not None:
            rest = RestCheck(rest.settings, self.cell, c)
            if snapshot.get("rest_check") is not None:  # absent in older state files
                try:
                    rest.set_state(snapshot["rest_check"])
                except ValueError as exc:
                    raise bad(str(exc)) from None
        slow_error = noise.SlowError(self.config, self.cell, c)
        if snapshot.get("slow_error") is not None:  # absent in older state files
            try:
                slow_error.set_state(snapshot["slow_error"])
            except ValueError as exc:
                raise bad(str(exc)) from None
        learner = self._learner
        if learner is not None:
            learner = learner.fresh()
            if snapshot.get("capacity") is not None:  # absent in older state files
                try:
                    learner.set_state(snapshot["capacity"])
                except ValueError as exc:
                    raise bad(str(exc)) from None
        self._noise = slow_error
        self._learner = learner
        if learner is not None:
            self._set_capacity()
        self._state, self._log_w, self._rng = state, log_w.reshape(c, m), rng
        self._w = resampling.normalize_log_weights(self._log_w)
        self._previous_current_a, self._transient_a = prev, transient
        self._excess = excess.reshape(2, c)
        self._slow_v = slow_v
        self._resamples, self._tracker = resamples, tracker
        self._ohmic = ohmic
        self._rest = rest
        if ohmic is not None:
            self._set_rb_scale()
        if self.temperature_c is not None:  # the new slow error at the cells' temperatures
            self._noise.at_temperature(self.temperature_c.tolist())

    # -- internals ------------------------------------------------------------------------

    def _at_temperature(self, temperatures_c: Values | None) -> None:
        """The per-cell parameters of the next step at each cell's temperature (°C; None:
        the last ones, at first the axis's reference): the Rb, Rp and Cp factors of the
        cell file's temperature axis into the tables, its model error's σ table into the
        slow error. A cell file without a temperature axis: nothing (today's filter)."""
        axis = self.cell.temperature
        if axis is None or temperatures_c is None:
            return
        if self._one and isinstance(temperatures_c, float | int):  # no numpy for one cell
            one = float(temperatures_c)
            if not math.isfinite(one):
                raise ValueError(f"temperatures_c must be finite, got {one!r}")
            self.temperature_c = np.array([one])
            rb, rpt, cp, *rpc = axis.factors_at(one)
            self._tables.thermal = rb, np.array((*rpc, rpt)), cp
            self._noise.at_temperature([one])
            return
        temperature = per_cell(temperatures_c, self.cells, axis.reference_c, "temperatures_c")
        self.temperature_c = temperature
        f = axis.factors(temperature)
        if self._one:
            self._tables.thermal = float(f[RB, 0]), np.append(f[RPC:, 0], f[RP, 0]), float(
                f[CP, 0])
        else:
            rows = np.repeat(f, self._m, axis=1)
            self._tables.thermal = rows[RB], np.vstack((rows[RPC:], rows[RP])), rows[CP]
        self._noise.at_temperature(temperature.tolist())

    def _spread(self) -> float:
        """Share of the SOC and Up variance the particle cloud carries (0 for the EKF)."""
        part = self._particles
        return part.initial_spread if part is not None and self._m > 1 else 0.0

    def _draw(self, soc0: np.ndarray, soc_std: np.ndarray, up_v: float) -> None:
        """Place every cell's particles around its ``soc0`` ± ``soc_std`` (C each):
        ``initial_spread`` of the SOC and Up variance in the cloud, the rest in each
        particle's covariance; a share ``initial_uniform`` of them evenly over [0, 1]
        instead (the start may be wrong by anything); the bias starts at 0 with σ
        ``initial.bias_std_v`` (with the cell file's model error: the table's at each
        particle's SOC, set at the first step) and grows toward its stationary σ by its
        process noise."""
        cfg, part, c, m = self.config, self._particles, self.cells, self._m
        spread = self._spread()
        s = self._state
        s[:] = 0.0
        soc = np.repeat(soc0, m).reshape(c, m)
        up = np.full((c, m), up_v)
        if spread > 0.0:
            assert part is not None  # spread > 0 only with particles
            z = self._rng.standard_normal((2, c, m))
            soc = np.clip(soc + math.sqrt(spread) * soc_std[:, None] * z[0], 0.0, 1.0)
            up = up + math.sqrt(spread) * cfg.up0_std_v * z[1]
            even = uniform_count(part)
            soc[:, :even] = (np.arange(even) + 0.5) / max(even, 1)
        s[SOC], s[UP] = soc.ravel(), up.ravel()
        s[P00] = np.repeat((1.0 - spread) * soc_std**2, m)
        s[P11] = (1.0 - spread) * cfg.up0_std_v**2
        s[P22] = cfg.bias0_std_v**2
        self._noise.restart()

    def _mean(self, weights: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Weighted mean per cell (C) of one state row (C·M): one BLAS product for a single
        cell, the pack's per-cell sums otherwise."""
        if self.cells == 1:
            return weights.dot(row)
        return np.einsum("cm,cm->c", weights, row.reshape(self.cells, self._m))

    def _advance(self, current_a: float, dt_s: float, voltages: np.ndarray | None,
                 missing: np.ndarray | None, slow_v: float, verdicts: RestVerdicts | None
                 ) -> PackEstimate:
        """Time update to this sample, correction with ``voltages`` (None: none for any
        cell; ``missing``: cells without one), weights; commits only if all is finite."""
        cfg, part, m, c = self.config, self._particles, self._m, self.cells
        previous = current_a if self._previous_current_a is None else self._previous_current_a
        wp = 0.0 if self._tracker is None else self._tracker.wp
        state = self._state.copy()  # commit only at the end: a failure leaves state intact
        prior_w, tables = self._w, self._tables
        if m > 1 and part is not None and part.shared_impedance:
            soc_mean = self._mean(prior_w, state[SOC])
            tables.impedance_soc = soc_mean.item() if self._one else np.repeat(soc_mean, m)
        excess = self._excess
        if cfg.bias_adapt_tau_s > 0.0:
            gap = np.maximum(excess[0] - excess[1], 0.0)
            bias_excess: float | np.ndarray = gap.item() if self._one else np.repeat(gap, m)
        else:
            bias_excess = 0.0
        bias_std: float | np.ndarray | None = None
        rise: float | np.ndarray = 0.0
        if self._noise.varies:
            if not self._noise.started:  # a fresh draw: each particle's σ at its own SOC
                state[P22] = self._noise.start_std(state[SOC], current_a) ** 2
                state[P02] = state[P12] = 0.0
            std, rises = self._noise.step(current_a, dt_s, self._mean(prior_w, state[SOC]),
                                          self._mean(prior_w, state[BIAS]))
            if self._one:
                bias_std, rise = float(std[0]), float(rises[0])
            else:
                bias_std, rise = np.repeat(std, m), np.repeat(rises, m)
        rp = time_update_over(state, tables, cfg, previous, current_a, dt_s, wp,
                              self._row_capacity_c, bias_excess, bias_std, rise,
                              self._noise.cap_std_v)
        learner = self._learner
        if learner is not None:  # the capacity's σ: SOC drifts with the net charge
            growth = learner.soc_variance_growth(learner.stored_ah(current_a, dt_s))
            state[P00] += growth.item() if self._one else np.repeat(growth, m)
        transient = (self._transient_a * math.exp(-dt_s / cfg.transient_tau_s)
                     + abs(current_a - previous))
        log_w, weights = self._log_w, self._w
        if voltages is None:
            value, _ = tables.output(state[SOC], current_a)
            predicted = value + state[UP] + state[BIAS]
            e_mean = np.full(c, np.nan)
        else:
            r_v2 = measurement_variance(cfg, current_a, transient, dt_s)
            rows = None if missing is None else np.repeat(missing, m)
            volts: float | np.ndarray
            if missing is not None:  # those rows' update is undone: give them their own
                # prediction, so it costs what a consistent voltage costs (no split passes)
                own, _ = tables.output(state[SOC], current_a)
                volts = np.where(np.repeat(missing, m), own + state[UP] + state[BIAS],
                                 np.repeat(voltages, m))
            else:
                volts = float(voltages[0]) if c == 1 else np.repeat(voltages, m)
            prior = state.copy() if rows is not None else state
            predicted, innovation, s_var, r_used = gaussian.measurement_update(
                state, tables, current_a, volts, r_v2, cfg.gate_sigma, cfg.split_soc_step,
                SPLIT_PASSES, cfg.bias_floor_std_v**2, cfg.quadrature_soc_std)
            if rows is not None:  # no voltage: those rows keep their prediction, weights
                state[:, rows] = prior[:, rows]
                innovation[rows] = 0.0
            e_mean = self._mean(prior_w, innovation)
            if missing is not None:
                e_mean = np.where(missing, np.nan, e_mean)
            if cfg.bias_adapt_tau_s > 0.0:
                lam = min(1.0, dt_s / cfg.bias_adapt_tau_s)
                s_mean = self._mean(prior_w, s_var - r_used) + r_v2  # S before gating
                fresh = (1.0 - lam) * excess
                fresh[0] += lam * e_mean * e_mean
                fresh[1] += lam * s_mean
                excess = fresh if missing is None else np.where(missing, excess, fresh)
            if part is not None:
                state, log_w, weights = self._reweight(state, log_w, innovation, s_var, rows)
        if not math.isfinite(np.add.reduce(state, axis=None)):  # NaN/inf propagates into it
            raise FloatingPointError("estimator produced non-finite state; step discarded")
        self._state, self._log_w, self._w = state, log_w, weights
        self._previous_current_a = current_a
        self._transient_a = transient
        self._excess = excess
        if learner is not None:
            assert cfg.rest is not None  # capacity learning needs rest checks
            learner.count(current_a, dt_s, cfg.rest.current_c * self.cell.capacity_ah)
        if self._tracker is not None:
            self._tracker.update(current_a, dt_s)
        if self._ohmic is not None:
            self._track_ohmic(current_a, voltages, missing, dt_s)
        rp_ohm = np.array([rp]) if isinstance(rp, float) else self._mean(prior_w, rp)
        # a cell whose ohmic resistance moved (tracked) is not the cell file's cell: its
        # polarization may be off by as much, a voltage error the SOC must allow for
        moved = (np.abs(self._rb_scale - 1.0) * rp_ohm * abs(current_a) if self._rb_moved
                 else None)
        pred_v = self._mean(prior_w, predicted)
        if slow_v:
            pred_v = pred_v + slow_v * self._slow_scale
        self.last = self._estimate(rp_ohm, pred_v, e_mean, moved, verdicts)
        return self.last

    def _set_capacity(self) -> None:
        """Step every cell with its learned capacity (the per-row paths from now on)."""
        assert self._learner is not None
        self.capacity_ah = self._learner.capacity_ah.copy()
        t, m = self._tables, self._m
        if self._one and np.array_equal(self.capacity_ah, [self.cell.capacity_ah]):
            return
        self._one = False
        t.capacity_factor = np.repeat(self.capacity_ah / self.cell.capacity_ah, m)
        t.resistance_factor = np.repeat(self._factors[1], m)
        self._row_capacity_c = self.cell.capacity_c * t.capacity_factor
        self._slow_scale = self._factors[1]
        if self._ohmic is not None:
            self._set_rb_scale()
        if self.temperature_c is not None:  # its factors per row from now on
            self._at_temperature(self.temperature_c)

    def _set_rb_scale(self) -> None:
        """Take the ohmic trackers' Rb scales (C) and give them to the tables (a float for
        one cell, else one per row)."""
        assert self._ohmic is not None
        scales = [t.scale for t in self._ohmic]
        self._rb_moved = any(scale != 1.0 for scale in scales)
        self._rb_scale = np.array(scales)
        self._tables.rb_scale = scales[0] if self._one else np.repeat(self._rb_scale, self._m)

    def _track_ohmic(self, current_a: float, voltages: np.ndarray | None,
                     missing: np.ndarray | None, dt_s: float) -> None:
        """Feed each cell's ohmic tracker this sample (cells without a voltage: a gap); the
        next steps use their Rb scales. A cell whose scale moved past the dead band keeps
        its means, its SOC reopens to the initial σ and its bias restarts (the model
        changed: what the old one concluded no longer holds)."""
        assert self._ohmic is not None
        t, m = self._tables, self._m
        if voltages is None:
            for tracker in self._ohmic:
                tracker.gap()
            return
        rb = np.interp(self._mean(self._w, self._state[SOC]), t.soc_axis, t.rb)
        rb *= self._factors[1]
        if t.thermal is not None:  # at each cell's temperature
            rb *= np.asarray(t.thermal[0]).reshape(-1)[::m]
        for k, (tracker, rb_ohm, voltage_v) in enumerate(zip(self._ohmic, rb.tolist(),
                                                             voltages.tolist(), strict=True)):
            if missing is not None and missing[k]:
                tracker.gap()
                continue
            tracker.update(current_a, voltage_v, rb_ohm, dt_s)
            if tracker.rescaled():
                st, cfg, rows = self._state, self.config, slice(k * m, (k + 1) * m)
                np.maximum(st[P00, rows], cfg.soc0_std**2, out=st[P00, rows])
                st[BIAS, rows] = 0.0
                st[P22, rows] = cfg.bias0_std_v**2
                st[P01, rows] = st[P02, rows] = st[P12, rows] = 0.0
        self._set_rb_scale()

    def _reweight(self, post: np.ndarray, log_w: np.ndarray, innovation: np.ndarray,
                  s_var: np.ndarray, missing_rows: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """EKPF: weight each particle (kept at its EKF posterior mean) by its predictive
        likelihood N(y; ŷ⁻, S) (prior × likelihood / proposal integrates to it: the
        Gaussian-sum weight), and resample (systematic) the cells whose N_eff fell below
        the threshold. Rows of cells without a voltage keep their weights."""
        part, c, m = self._particles, self.cells, self._m
        assert part is not None
        log_lik = innovation * innovation
        log_lik /= s_var
        log_lik += np.log(s_var)
        log_lik *= -0.5
        if missing_rows is not None:
            log_lik[missing_rows] = 0.0
        log_w = log_w + log_lik.reshape(c, m)
        log_w -= np.maximum.reduce(log_w, axis=1, keepdims=True)
        weights = np.exp(log_w)
        weights /= np.add.reduce(weights, axis=1, keepdims=True)
        # N_eff = 1 / Σ w² per cell (Eq. 23)
        n_eff = 1.0 / self._mean(weights, weights.ravel())
        if min(n_eff.tolist()) < part.resample_threshold * m:
            low = (n_eff < part.resample_threshold * m).nonzero()[0]
            picked = resampling.systematic_resample(weights[low], self._rng.random(low.size))
            index = np.arange(c * m).reshape(c, m)
            index[low] = picked + (low * m)[:, None]
            post = post[:, index.ravel()]
            log_w = log_w.copy()
            weights = weights.copy()
            log_w[low] = -math.log(m)
            weights[low] = 1.0 / m
            self._resamples += 1
        return post, log_w, weights

    def _estimate(self, rp_ohm: np.ndarray, voltage_pred_v: np.ndarray,
                  innovation_v: np.ndarray, model_error_v: np.ndarray | None,
                  verdicts: RestVerdicts | None) -> PackEstimate:
        """Per-cell mixture moments; a bias beyond ``mismatch_bias_sigma`` × its σ (or a
        moved Rb, ``model_error_v``, V per cell; None: none) widens the SOC σ by the SOC
        shift its excess could hide. (Few numpy calls: for one cell each costs more than
        its arithmetic.)"""
        w, s, cfg = self._w, self._state, self.config
        soc = np.minimum(np.maximum(self._mean(w, s[SOC]), 0.0), 1.0)
        spread = s[SOC] - soc.repeat(self._m)
        spread *= spread
        spread += s[P00]
        var = self._mean(w, spread)  # >= 0: non-negative weights and terms
        bias_std: float | np.ndarray = cfg.bias_std_v
        positive = bias_std > 0.0
        if self._noise.varies:
            bias_std = self._noise.table_std_v
            positive = bool(np.all(bias_std > 0.0))
        if cfg.mismatch_bias_sigma > 0.0 and positive:
            beyond = abs(self._mean(w, s[BIAS])) - cfg.mismatch_bias_sigma * bias_std
            mismatch = np.maximum(0.0 if model_error_v is None else model_error_v, beyond)
        else:
            mismatch = np.zeros(self.cells) if model_error_v is None else model_error_v
        if max(mismatch.tolist()) > 0.0:  # a list: cheaper than a numpy reduction of one
            var = np.where(mismatch > 0.0, widened_soc_var(self._tables, soc, var, mismatch),
                           var)
        return PackEstimate(
            soc=soc, soc_std=np.sqrt(var), up_v=self._mean(w, s[UP]), innovation_v=innovation_v,
            model_mismatch_v=mismatch, wp=0.0 if self._tracker is None else self._tracker.wp,
            rp_ohm=rp_ohm, voltage_pred_v=voltage_pred_v, rb_scale=self._rb_scale,
            rest=verdicts, capacity_ah=self.capacity_ah,
            capacity_std_ah=(None if self._learner is None
                             else np.sqrt(self._learner.capacity_var_ah2)))


def check_inputs(current_a: float, dt_s: float) -> tuple[float, float]:
    """``current_a`` (A) and ``dt_s`` (s) as floats; ValueError unless the current is finite
    and 0 < dt ≤ ``MAX_DT_S``."""
    current_a, dt_s = float(current_a), float(dt_s)
    if not math.isfinite(current_a):
        raise ValueError(f"current_a must be finite, got {current_a!r}")
    if not (math.isfinite(dt_s) and 0.0 < dt_s <= MAX_DT_S):
        raise ValueError(f"dt_s must be in (0, {MAX_DT_S}] s, got {dt_s!r}")
    return current_a, dt_s


def _show(values: np.ndarray) -> str:
    """One number as itself, several as a list (for messages)."""
    return repr(float(values[0])) if values.size == 1 else str(values.tolist())


def slow_after(cell: CellParams, slow_v: float, previous_a: float | None, current_a: float,
               dt_s: float) -> float:
    """The cell file's slow branch voltage (V) after a step of ``dt_s`` (s) from ``slow_v``
    with the current from ``previous_a`` (None: the first sample, ``current_a`` throughout)
    to ``current_a`` (A); 0 without a slow branch."""
    if cell.slow_branch is None:
        return 0.0
    previous = current_a if previous_a is None else previous_a
    return slow.step(slow_v, previous, current_a, dt_s, cell.slow_branch)


def cell_fingerprint(cell: CellParams) -> str:
    """16 hex digits of SHA-256 over the cell's model parameters (not its name or source):
    a state saved for one cell file is refused by an estimator on another."""
    digest = hashlib.sha256()
    for value in (cell.capacity_ah, cell.coulombic_efficiency, cell.soc_axis, cell.ocv_v,
                  cell.rb_ohm, cell.rpt_ohm, cell.cp_f, cell.rpc_current_axis_a, cell.rpc_ohm):
        digest.update(np.asarray(value, dtype=float).tobytes())
    digest.update(repr(cell.wp_law).encode())
    if cell.slow_branch is not None:
        digest.update(repr(cell.slow_branch).encode())
    if cell.temperature is not None:
        axis = cell.temperature
        for value in (axis.axis_c, axis.rb_factor, axis.rp_factor, axis.tau_factor,
                      axis.rpc_factor):
            digest.update(np.asarray(value, dtype=float).tobytes())
    return digest.hexdigest()[:16]


def equal_weights(cells: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(log weights, weights), (C, M) each, of ``count`` particles per cell weighted
    equally."""
    return np.full((cells, count), -math.log(count)), np.full((cells, count), 1.0 / count)


def uniform_on_band(state: np.ndarray, cells: np.ndarray, soc_low: np.ndarray,
                    soc_high: np.ndarray, bias0_std_v: float) -> np.ndarray:
    """Restart the SOC of ``cells`` uniform on their bands, in place: ``state`` is
    (ROWS, C, M), each listed cell's M particles evenly over [``soc_low``, ``soc_high``]
    (fractions, one per listed cell), each with the variance of its share and no SOC
    correlations; Up kept, the bias at 0 with σ ``bias0_std_v`` (V). (The caller sets
    those cells' weights equal.) Returns ``state``."""
    m = state.shape[2]
    width = np.maximum(soc_high - soc_low, 1e-6)[:, None]
    state[SOC, cells] = soc_low[:, None] + width * (np.arange(m) + 0.5) / m
    state[P00, cells] = (width / m) ** 2 / 12.0
    state[BIAS, cells] = 0.0
    state[P22, cells] = bias0_std_v**2
    state[P01, cells] = state[P02, cells] = state[P12, cells] = 0.0
    return state


def condition_on_band(state: np.ndarray, weights: np.ndarray, cells: np.ndarray,
                      soc_low: np.ndarray, soc_high: np.ndarray, uniform: int,
                      bias0_std_v: float) -> np.ndarray:
    """Condition the SOC of ``cells`` on their bands [``soc_low``, ``soc_high``] (one per
    listed cell), ``state`` (ROWS, C, M) in place; returns the new normalized weights
    (C, M; other cells unchanged). Each particle's Gaussian is truncated to its cell's band
    (:func:`gaussian.truncate_soc`) and its weight multiplied by its mass inside; as at a
    start, the ``uniform`` lightest particles of each cell are then made even over the band
    (:func:`uniform_on_band`) with ``uniform``/M of the weight, so the cloud stays open to
    anything the band allows. A cell whose particles hold no mass in the band restarts
    uniform on it with equal weights."""
    weights = weights.copy()
    if not cells.size:
        return weights
    m = state.shape[2]
    sub = state[:, cells, :].reshape(ROWS, -1)
    mass = gaussian.truncate_soc(sub, np.repeat(soc_low, m), np.repeat(soc_high, m))
    state[:, cells, :] = sub.reshape(ROWS, cells.size, m)
    w = weights[cells] * mass.reshape(cells.size, m)
    total = w.sum(axis=1)
    dead = ~(total > 0.0)
    w[dead] = 1.0 / m
    w /= w.sum(axis=1, keepdims=True)
    if dead.any():
        uniform_on_band(state, cells[dead], soc_low[dead], soc_high[dead], bias0_std_v)
    k = uniform if 0 < uniform < m else 0
    open_cells = np.flatnonzero(~dead) if k else np.array([], dtype=int)
    if open_cells.size:
        light = np.argsort(w[open_cells], axis=1)[:, :k]  # (L, k) particle indices
        even = state[:, cells[open_cells][:, None], light]  # (ROWS, L, k)
        uniform_on_band(even, np.arange(open_cells.size), soc_low[open_cells],
                        soc_high[open_cells], bias0_std_v)
        state[:, cells[open_cells][:, None], light] = even
        kept = 1.0 - np.take_along_axis(w[open_cells], light, axis=1).sum(axis=1)
        w[open_cells] *= ((1.0 - k / m) / kept)[:, None]
        rows = np.arange(open_cells.size)[:, None]
        w[open_cells[rows], light] = 1.0 / m
    weights[cells] = w
    return weights


def act_on_rest(state: np.ndarray, weights: np.ndarray, verdicts: RestVerdicts,
                uniform: int, bias0_std_v: float) -> tuple[np.ndarray, ...]:
    """What a rest check of C cells does to their SOC: ``state`` (ROWS, C, M) and
    ``weights`` (C, M) are left as they are; returns the new state, weights and log
    weights. Cells it contradicts restart uniform on their band with equal weights
    (:func:`uniform_on_band`, as :meth:`PackEstimator.restrict_soc`), cells it narrows are
    conditioned on theirs (:func:`condition_on_band`, ``uniform`` particles each made even
    over it). :raises FloatingPointError: the result is not finite."""
    state, weights = state.copy(), weights.copy()
    restart = np.flatnonzero(verdicts.outcome == RESTART)
    if restart.size:
        uniform_on_band(state, restart, verdicts.band_low[restart],
                        verdicts.band_high[restart], bias0_std_v)
        weights[restart] = 1.0 / state.shape[2]
    narrow = np.flatnonzero(verdicts.outcome == NARROW)
    if narrow.size:
        weights = condition_on_band(state, weights, narrow, verdicts.band_low[narrow],
                                    verdicts.band_high[narrow], uniform, bias0_std_v)
    if not math.isfinite(np.add.reduce(state, axis=None)):
        raise FloatingPointError("acting on a rest check gave a non-finite state")
    return state, weights, np.log(np.maximum(weights, 1e-300))  # finite: snapshots refuse inf


def uniform_count(particles: ParticleConfig) -> int:
    """How many particles of each cell :meth:`PackEstimator._draw` places evenly over SOC
    [0, 1]."""
    return round(particles.initial_uniform * particles.count)


def time_update_over(state: np.ndarray, tables: ModelTables, cfg: EstimatorConfig,
                     previous_a: float, current_a: float, dt_s: float, wp: float,
                     capacity_c: float | np.ndarray,
                     bias_excess_v2: float | np.ndarray = 0.0,
                     bias_std_v: float | np.ndarray | None = None,
                     bias_rise_v2: float | np.ndarray = 0.0,
                     bias_cap_std_v: float | None = None) -> float | np.ndarray:
    """:func:`gaussian.time_update` over ``dt_s`` (s) in sub-steps of at most
    ``MAX_SUBSTEP_S``, the current (A) ramping from ``previous_a`` to ``current_a``, with
    this configuration's process noise: the bias, of stationary σ ``bias_std_v`` (V; one
    per row for a pack; None: the configuration's), decorrelates with time and with charge
    throughput over ``capacity_c`` (C; one per row for a pack), gains ``bias_rise_v2`` (V²,
    the rise of its stationary variance since the last step, :mod:`.noise`) once, grows by
    ``bias_step_ohm`` × the current step and, with ``bias_adapt_tau_s``, by the persistent
    innovation excess ``bias_excess_v2`` (V²; one per row for a pack) per
    ``bias_adapt_tau_s``; its variance is capped at (2·``bias_cap_std_v``)² (None: twice
    the stationary σ). Returns the last sub-step's Rp (Ω)."""
    substeps = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
    h = dt_s / substeps
    q_soc = (cfg.soc_var_per_s + cfg.soc_var_per_as * abs(current_a)) * h
    q_up = cfg.up_var_v2_per_s * h
    throughput = (tables.cell.coulombic_efficiency * 0.5 * abs(previous_a + current_a) * h
                  / capacity_c)
    decay = -h / cfg.bias_tau_s - throughput / cfg.bias_soc_length
    beta = math.exp(decay) if isinstance(decay, float) else np.exp(decay)
    sigma_b = cfg.bias_std_v if bias_std_v is None else bias_std_v
    cap_v2 = 4.0 * cfg.bias_std_v**2 if bias_cap_std_v is None else 4.0 * bias_cap_std_v**2
    q_bias = sigma_b**2 * (1.0 - beta * beta)
    if cfg.bias_adapt_tau_s > 0.0:  # covariance matching: persistent excess → bias
        q_bias = q_bias + bias_excess_v2 * h / cfg.bias_adapt_tau_s
    step_var = (cfg.bias_step_ohm * (current_a - previous_a)) ** 2 / substeps
    rp: float | np.ndarray = 0.0
    for n in range(substeps):
        i0 = previous_a + (current_a - previous_a) * n / substeps
        i1 = previous_a + (current_a - previous_a) * (n + 1) / substeps
        rise = bias_rise_v2 if n == 0 else 0.0  # the new error enters once
        rp = gaussian.time_update(state, tables, i0, i1, h, wp, q_soc, q_up, beta,
                                  q_bias + rise + step_var, cap_v2)
    return rp


def widened_soc_var(tables: ModelTables, soc: float | np.ndarray, var: float | np.ndarray,
                    mismatch_v: float | np.ndarray) -> np.ndarray:
    """SOC variance (fraction²) widened where the bias exceeds what the model allows by
    ``mismatch_v`` (V, > 0): plus the square of the farthest SOC shift whose OCV change
    stays within it, capped at knowing nothing (uniform SOC) unless already wider."""
    ocv = np.interp(soc, tables.soc_axis, tables.ocv)
    low = np.interp(ocv - mismatch_v, tables.ocv, tables.soc_axis)
    high = np.interp(ocv + mismatch_v, tables.ocv, tables.soc_axis)
    shift = np.maximum(soc - low, high - soc)
    return np.minimum(var + shift * shift, np.maximum(var, UNIFORM_SOC_VAR))


def measurement_variance(cfg: EstimatorConfig, current_a: float, transient_a: float,
                         dt_s: float) -> float:
    """Voltage measurement variance (V²) of one sample ``dt_s`` after the previous one.

    σ² = voltage_std_v² + (current_ohm·I)² + (transient_ohm·transient)², per
    ``correlation_time_s`` of data: model error is correlated over that time, so samples
    closer together are not independent evidence and each counts as dt/τ of one (the
    variance is multiplied by τ/dt when dt < τ). The voltage then tells the filter as much
    per second at 10 Hz as at 1 Hz.
    """
    r_v2 = (cfg.voltage_std_v**2 + (cfg.current_ohm * current_a) ** 2
            + (cfg.transient_ohm * transient_a) ** 2)
    return r_v2 * max(1.0, cfg.correlation_time_s / dt_s)


def _positive_semidefinite(state: np.ndarray) -> bool:
    """True where every row's covariance is PSD with positive SOC and Up variances."""
    p00, p01, p02, p11, p12, p22 = (state[i] for i in (P00, P01, P02, P11, P12, P22))
    minor2 = p00 * p11 - p01 * p01
    det = (p00 * (p11 * p22 - p12 * p12) - p01 * (p01 * p22 - p12 * p02)
           + p02 * (p01 * p12 - p11 * p02))
    tol = 1e-12 * (p00 * p11 * np.maximum(p22, 1e-30))
    return bool(np.all(p00 > 0) and np.all(p11 > 0) and np.all(p22 >= 0)
                and np.all(minor2 > 0) and np.all(det >= -tol))
