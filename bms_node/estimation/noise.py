"""Where a filter's model-error figures come from: the cell file's identified
``model_error`` (:class:`~bms_node.model.params.ModelError`) or, for a cell file without one
or a configuration with ``noise_source: config``, the configuration's own constants.

With the cell file's figures, the voltage-bias state decorrelates over the identified
``bias_tau_s`` and ``bias_soc_length``, the measurement σ is the identified fast RMS, and
the bias state's stationary σ follows the operating point: at each step it is the
identified slow-error RMS of the band holding the estimate's SOC and the effective current
(|I| low-passed over ``current_tau_s``). When the operating point moves to a band the
model is worse in, the increase of the variance is added to the bias at once (new error
the bias could not have held before); when it moves back, the bias variance relaxes by its
Gauss–Markov decay. At a start (a new draw, not a resumed state) each particle's bias σ is
the table's at its own SOC and the first sample's current, in place of the configuration's
``initial.bias_std_v``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, cast

import numpy as np

from bms_node.estimation.config import EstimatorConfig
from bms_node.model.error import bias_band, bias_std_at, effective_current_step
from bms_node.model.params import CellParams, ModelError

CELL = "cell"
TABLE_STEP_K = 0.5  # the σ table's temperature resolution


def model_error(config: EstimatorConfig, cell: CellParams) -> ModelError | None:
    """The cell file's model error if ``config`` takes its noise from it (``noise_source:
    cell``, a DPR model: the error was identified for the DPR model) and the file has one."""
    if config.noise_source != CELL or config.model != "dpr":
        return None
    return cell.model_error


def resolve(config: EstimatorConfig, cell: CellParams) -> EstimatorConfig:
    """``config`` with the cell file's identified figures in place of its own (the bias's
    decorrelation time and throughput length, measurement σ) where :func:`model_error`
    gives them; else as is."""
    error = model_error(config, cell)
    if error is None:
        return config
    return replace(config, bias_tau_s=error.bias_tau_s, bias_soc_length=error.bias_soc_length,
                   voltage_std_v=error.voltage_std_v)


def describe(config: EstimatorConfig, cell: CellParams) -> str:
    """One line: which noise figures a run uses (for logs and reports)."""
    error = model_error(config, cell)
    if error is not None:
        table = error.bias_std_v
        return (f"noise from the cell file's model_error ({cell.name}): slow error "
                f"{1e3 * table.min():.1f}–{1e3 * table.max():.1f} mV by SOC and current, "
                f"decorrelating in {error.bias_tau_s:.0f} s and "
                f"{100 * error.bias_soc_length:.0f} % SOC, fast {1e3 * error.voltage_std_v:.1f}"
                " mV")
    why = ("noise_source: config" if config.noise_source != CELL
           else "the Thevenin model" if config.model != "dpr"
           else f"cell file {cell.name!r} has no model_error")
    return (f"noise from the estimator configuration ({why}): slow error "
            f"{1e3 * config.bias_std_v:.1f} mV, fast {1e3 * config.voltage_std_v:.1f} mV")


class SlowError:
    """The bias state's stationary σ (V) at each step, per cell (see the module docstring).

    :param cells: number of cells C (1 for a single cell).
    """

    def __init__(self, config: EstimatorConfig, cell: CellParams, cells: int = 1) -> None:
        self._error = model_error(config, cell)
        self._table_max_v = None if self._error is None else float(self._error.bias_std_v.max())
        axis = cell.temperature if self._error is not None else None
        self._axis = axis if axis is not None and axis.bias_std_v else None
        if self._axis is not None:
            self._table_max_v = max(float(t.max()) for t in self._axis.bias_std_v)
        self._tables: np.ndarray | None = None  # (C, rows, columns) at each cell's temperature
        self._key: list[float] = []  # the temperatures (°C) they are at
        self._index = np.arange(cells)
        self._capacity_ah = cell.capacity_ah
        self._sigmas = config.mismatch_bias_sigma
        self.current_c = np.zeros(cells)  # effective current (C-rate)
        self.std_v = np.full(cells, config.bias_std_v)  # the bias σ in use (V)
        self.table_std_v = self.std_v  # the identified σ at the operating point (V)
        self._started = False

    @property
    def varies(self) -> bool:
        """True when the σ follows the operating point (the cell file's table)."""
        return self._error is not None

    @property
    def cap_std_v(self) -> float | None:
        """The σ (V) whose double caps the bias σ: the table's largest or the widened σ in
        use, whichever is larger (a bias that held a large error keeps its variance when
        the operating point improves; it decays); None with the configuration's constant
        (twice that constant caps it)."""
        if self._table_max_v is None:
            return None
        return max(self._table_max_v, float(self.std_v.max()))

    @property
    def started(self) -> bool:
        """False until the first :meth:`step` after construction or :meth:`restart`."""
        return self._started

    def restart(self) -> None:
        """A new start (the filter was drawn again): the next step begins afresh."""
        self._started = False

    def at_temperature(self, temperature_c: list[float]) -> None:
        """Take the σ table at each cell's temperature (°C, C values, rounded to
        :data:`TABLE_STEP_K`: the axis points lie tens of K apart) from the cell file's
        temperature axis for the next steps (nothing without one)."""
        if self._axis is None:
            return
        key = [round(t / TABLE_STEP_K) * TABLE_STEP_K for t in temperature_c]
        if key == self._key:
            return
        axis = self._axis
        tables = np.stack([cast(np.ndarray, axis.bias_table(t)) for t in key])
        self._tables, self._key = tables, key
        assert self._table_max_v is not None
        self._table_max_v = max(self._table_max_v, float(tables.max()))

    def _lookup(self, soc: np.ndarray | float, current_c: np.ndarray | float,
                cell: np.ndarray) -> np.ndarray:
        """σ (V) at each (SOC, effective current) of cells ``cell`` (indices)."""
        assert self._error is not None
        if self._tables is None:
            return bias_std_at(self._error, soc, current_c)
        rows, cols = bias_band(self._error, soc, current_c)
        return np.asarray(self._tables[cell, rows, cols], dtype=float)

    def start_std(self, soc: np.ndarray, current_a: float) -> np.ndarray:
        """The bias σ (V) of rows at SOC ``soc`` (fractions; C·M rows, cell by cell) at a
        start with a first sample of ``current_a`` (A): the table's at each row's SOC
        (only where :attr:`varies`)."""
        cell = np.arange(len(soc)) * len(self._index) // len(soc)
        return self._lookup(soc, abs(current_a) / self._capacity_ah, cell)

    def step(self, current_a: float, dt_s: float, soc: float | np.ndarray,
             bias_v: float | np.ndarray = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Advance by a sample of ``current_a`` (A) ``dt_s`` (s) on, at SOC ``soc`` and bias
        estimate ``bias_v`` (V; one each per cell); returns (σ now in V, the rise of σ²
        since the last step in V², >= 0), C each (only where :attr:`varies`). Where the
        bias estimate lies beyond ``mismatch_bias_sigma`` times the identified σ, the cell
        is not the cell file's (aged, another temperature): σ is widened to that bias over
        ``mismatch_bias_sigma``, so the bias can hold the larger error instead of the SOC."""
        error = self._error
        assert error is not None
        if self._started:
            self.current_c = np.asarray(effective_current_step(
                self.current_c, current_a, self._capacity_ah, dt_s, error.current_tau_s))
        else:
            self.current_c = np.full_like(self.current_c, abs(current_a) / self._capacity_ah)
        self.table_std_v = self._lookup(soc, self.current_c, self._index)
        std = self.table_std_v
        if self._sigmas > 0.0:
            std = np.maximum(std, np.abs(bias_v) / self._sigmas)
        previous = self.std_v if self._started else std
        rise = np.maximum(std * std - previous * previous, 0.0)
        self.std_v, self._started = std, True
        return std, rise

    def state(self) -> dict[str, Any]:
        """JSON-serializable state for :meth:`set_state`."""
        return {"current_c": self.current_c.tolist(), "std_v": self.std_v.tolist(),
                "started": self._started}

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state`; raises ValueError (state unchanged) if malformed."""
        try:
            current = np.array(state["current_c"], dtype=float)
            std = np.array(state["std_v"], dtype=float)
            started = state["started"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"slow_error state malformed ({exc!r})") from None
        if (current.shape != self.current_c.shape or std.shape != self.std_v.shape
                or not isinstance(started, bool)):
            raise ValueError("slow_error state does not fit this estimator")
        if not (np.all(np.isfinite(current)) and np.all(current >= 0.0)
                and np.all(current <= 1e3) and np.all(np.isfinite(std))
                and np.all(std >= 0.0) and np.all(std <= 1.0)):
            raise ValueError("slow_error state out of range")
        self.current_c, self.std_v, self._started = current, std, started
