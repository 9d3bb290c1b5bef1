"""Cell parameters over temperature: per-point factors on the cell file's reference tables.

A cell file's ``temperature`` section (:class:`TemperatureAxis`) holds, at each point of a
temperature axis (°C), the factor on the reference temperature's Rb, Rp,t, each Rp,c row
(the polarization under a sustained current, diffusion-limited: it grows with cold far more
than Rp,t) and the polarization time constant τ = Rp,t·Cp (factor 1 at ``reference_c``),
and the slow-error σ table of the model error identified there. Between points each factor is a
monotone cubic Hermite interpolant (PCHIP) of its logarithm in 1/T (K): Arrhenius
kinetics are a straight line there, so three points of a thermally activated resistance are
followed exactly and the curve never overshoots between points. Outside the axis the end
slope continues (Arrhenius extrapolation) for at most :data:`EXTRAPOLATE_K`, then the
factor is held; the slow-error σ outside is the end point's table times the Rb factor's
growth beyond that point (the model error scales with the resistance the model is off by).
The estimator reads the factors at each cell's temperature every step
(:meth:`TemperatureAxis.factors`, a table lookup); :func:`cell_at` gives the plain
:class:`~bms_node.model.params.CellParams` of one temperature (simulation, identification).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from bms_node.model.params import CellParams, ModelError

KELVIN = 273.15
#: How far beyond the axis (K) the end slope extrapolates before the factor is held.
EXTRAPOLATE_K = 25.0
#: Spacing (K) of the table the lookups interpolate linearly (the PCHIP sampled on it).
GRID_STEP_K = 0.05
#: Rows of :meth:`TemperatureAxis.factors`: multipliers on Rb, Rp,t, Cp, then one per
#: Rp,c row.
RB, RP, CP, RPC = range(4)
#: Accepted cell temperatures (°C) of a temperature axis and of the lookups' input.
AXIS_RANGE_C = (-60.0, 100.0)


def _log_curve(axis_c: np.ndarray, factor: np.ndarray, grid_c: np.ndarray) -> np.ndarray:
    """ln(factor) on ``grid_c`` (°C): PCHIP in 1/T inside the axis, the end tangents
    outside (2 points: the straight Arrhenius line)."""
    from scipy.interpolate import PchipInterpolator  # only for files with an axis: ~15 MB

    x = 1.0 / (axis_c + KELVIN)
    order = np.argsort(x)
    y = np.log(factor)
    curve = PchipInterpolator(x[order], y[order], extrapolate=True)
    slope = curve.derivative()
    xg = 1.0 / (grid_c + KELVIN)
    out = curve(xg)
    for end in (0, -1):  # beyond the axis: the tangent at its end (Arrhenius)
        xe = x[order][end]
        beyond = xg < xe if end == 0 else xg > xe
        out[beyond] = curve(xe) + slope(xe) * (xg[beyond] - xe)
    return np.asarray(out, dtype=float)


@dataclass(frozen=True)
class TemperatureAxis:
    """The ``temperature`` section of a cell file (module docstring); arrays read-only.

    :param axis_c: the identified temperatures (°C, strictly increasing, >= 2 points).
    :param reference_c: the axis point the cell file's own tables were identified at.
    :param rb_factor: × Rb at each axis point (> 0; 1 at the reference).
    :param rp_factor: × Rp,t and every Rp,c row (> 0; 1 at the reference).
    :param tau_factor: × τ = Rp·Cp (> 0; 1 at the reference): Cp × tau/rp factor.
    :param rpc_factor: (axis points, Rp,c rows) × each Rp,c row (> 0; 1 at the reference).
    :param bias_std_v: per axis point the model error's slow-error σ table (V; the cell
        file's ``model_error`` bands), or () where the file has no model error.
    """

    axis_c: np.ndarray
    reference_c: float
    rb_factor: np.ndarray
    rp_factor: np.ndarray
    tau_factor: np.ndarray
    rpc_factor: np.ndarray
    bias_std_v: tuple[np.ndarray, ...] = ()
    _grid: np.ndarray = field(init=False, repr=False, compare=False)
    _low_c: float = field(init=False, repr=False, compare=False)
    _last: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("axis_c", "rb_factor", "rp_factor", "tau_factor", "rpc_factor"):
            array = np.array(getattr(self, name), dtype=float)
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        tables = tuple(np.array(t, dtype=float) for t in self.bias_std_v)
        for t in tables:
            t.flags.writeable = False
        object.__setattr__(self, "bias_std_v", tables)
        low, high = self.axis_c[0] - EXTRAPOLATE_K, self.axis_c[-1] + EXTRAPOLATE_K
        n = round((high - low) / GRID_STEP_K) + 1
        grid_c = np.linspace(low, high, n)
        logs = [_log_curve(self.axis_c, f, grid_c)
                for f in (self.rb_factor, self.rp_factor, self.tau_factor, *self.rpc_factor.T)]
        rb, rp, tau, *rpc = np.exp(logs)
        grid = np.stack((rb, rp, tau / rp, *rpc))  # rows RB, RP, CP, RPC...
        grid.flags.writeable = False
        object.__setattr__(self, "_grid", grid)
        object.__setattr__(self, "_low_c", float(low))
        object.__setattr__(self, "_last", n - 1)

    def factors(self, temperature_c: np.ndarray) -> np.ndarray:
        """(3 + Rp,c rows, C) multipliers on Rb, Rp,t, Cp and each Rp,c row (rows
        :data:`RB`, :data:`RP`, :data:`CP`, :data:`RPC` …) at each temperature (°C, C
        finite values; held beyond :data:`EXTRAPOLATE_K` outside the axis)."""
        position = (np.asarray(temperature_c, dtype=float) - self._low_c) / GRID_STEP_K
        np.clip(position, 0.0, self._last - 1e-9, out=position)
        index = position.astype(np.intp)
        frac = position - index
        low = self._grid.take(index, axis=1)
        low += (self._grid.take(index + 1, axis=1) - low) * frac
        return low

    def factors_at(self, temperature_c: float) -> list[float]:
        """:meth:`factors` at one temperature, as Python floats (the one-cell path)."""
        position = (temperature_c - self._low_c) / GRID_STEP_K
        position = min(max(position, 0.0), self._last - 1e-9)
        index = int(position)
        frac = position - index
        a, b = self._grid[:, index].tolist(), self._grid[:, index + 1].tolist()
        return [x + (y - x) * frac for x, y in zip(a, b, strict=True)]

    def bias_table(self, temperature_c: float) -> np.ndarray | None:
        """The slow-error σ table (V) at one temperature (°C): linear between axis
        points; outside, the end point's times the Rb factor's growth beyond it (>= 1)."""
        if not self.bias_std_v:
            return None
        axis = self.axis_c
        if temperature_c <= axis[0] or temperature_c >= axis[-1]:
            end = 0 if temperature_c <= axis[0] else -1
            growth = self.factors_at(temperature_c)[RB] / self.factors_at(float(axis[end]))[RB]
            return self.bias_std_v[end] * max(1.0, growth)
        j = int(np.searchsorted(axis, temperature_c, side="right")) - 1
        frac = (temperature_c - axis[j]) / (axis[j + 1] - axis[j])
        return self.bias_std_v[j] * (1.0 - frac) + self.bias_std_v[j + 1] * frac


def cell_at(cell: CellParams, temperature_c: float) -> CellParams:
    """``cell`` as a plain (single-temperature) cell at ``temperature_c`` (°C): its tables
    times the factors there, its model error's σ table the one there; a cell without a
    temperature axis is returned as is."""
    axis = cell.temperature
    if axis is None:
        return cell
    rb, rp, cp, *rpc = axis.factors_at(float(temperature_c))
    error = cell.model_error
    table = axis.bias_table(float(temperature_c))
    if error is not None and table is not None:
        error = replace(error, bias_std_v=table)
    return replace(cell, rb_ohm=cell.rb_ohm * rb, rpt_ohm=cell.rpt_ohm * rp,
                   rpc_ohm=cell.rpc_ohm * np.array(rpc)[:, None], cp_f=cell.cp_f * cp,
                   model_error=error,
                   temperature=None)


def check_error_tables(axis: TemperatureAxis, error: ModelError | None) -> str | None:
    """Why ``axis``'s σ tables do not fit ``error`` (None: they do)."""
    if not axis.bias_std_v:
        return None
    if error is None:
        return "temperature.bias_std_v needs a model_error section (its bands)"
    if len(axis.bias_std_v) != len(axis.axis_c):
        return (f"temperature.bias_std_v: expected {len(axis.axis_c)} tables (one per "
                f"temperature.axis_c point), got {len(axis.bias_std_v)}")
    for k, table in enumerate(axis.bias_std_v):
        if table.shape != error.bias_std_v.shape:
            return (f"temperature.bias_std_v[{k}]: shape {table.shape}, the model_error bands "
                    f"are {error.bias_std_v.shape}")
    return None
