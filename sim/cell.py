"""The simulated cell: the stand-in for the real battery (not the estimator's model).

An equivalent circuit richer than the estimator's one-RC DPR model: an ohmic resistance,
several RC branches with time constants from seconds to many minutes, resistances that
depend on SOC, on the current's direction and (charge transfer) on its magnitude, and a
flat LiFePO4 OCV with one-state hysteresis::

    V = OCV(SOC) + M·h + Σ u_i + R0(SOC, I)·I
    du_i/dt = (R_i(SOC, I)·I − u_i) / τ_i
    dh/dt   = γ·|I|/Q·(sign(I) − h)
    dSOC/dt = η·I/Q          (η = charge_efficiency for I > 0, 1 for I ≤ 0)

Sign: current positive = charge. SI units.

Sampling convention: sample ``k``'s current flowed over ``(t[k−1], t[k]]`` (zero-order
hold) and ``voltage_v[k]`` is the terminal voltage at ``t[k]`` with that current flowing.
For piecewise-constant current the RC and hysteresis states are integrated exactly
(exponential update, the limit of arbitrarily fine sub-steps); the SOC-dependent
resistances are frozen at each interval's mid-point SOC.

SOC outside [0, 1] (off the OCV table) raises :class:`SimCellError`; it never clamps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from bms_node import resources
from bms_node.identification.recursion import linear_recursion
from bms_node.recording import Recording

if TYPE_CHECKING:
    from sim.profiles import Profile

DEFAULT_PARAMS = resources.sim_cell_path()
_SOC_TOLERANCE = 1e-9


class SimCellError(ValueError):
    """The simulated cell was driven outside its tables (or given bad parameters)."""


@dataclass(frozen=True)
class Resistance:
    """A resistance law: ``r_ohm·shape(SOC)·(discharge_factor if I<0)/(1 + k·|I|/C)``."""

    r_ohm: float
    discharge_factor: float = 1.0
    current_coeff_per_c: float = 0.0


@dataclass(frozen=True)
class Branch(Resistance):
    """One RC branch: a :class:`Resistance` with a fixed time constant ``tau_s`` (s)."""

    tau_s: float = 1.0


@dataclass(frozen=True)
class SimCellParams:
    """Parameters of the simulated cell (see module docstring and the YAML file)."""

    name: str
    capacity_ah: float
    charge_efficiency: float
    soc_axis: np.ndarray
    ocv_v: np.ndarray
    hysteresis_v: float
    hysteresis_rate_per_soc: float
    soc_shape: dict[str, float]
    ohmic: Resistance
    branches: tuple[Branch, ...]

    @property
    def capacity_c(self) -> float:
        """Capacity in coulombs (A·s)."""
        return self.capacity_ah * 3600.0


def load_params(path: str | Path = DEFAULT_PARAMS) -> SimCellParams:
    """Read simulated-cell parameters from YAML; errors name the file and key."""
    path = Path(path)
    try:
        raw: dict[str, Any] = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SimCellError(f"{path}: cannot read: {exc}") from None

    def get(key: str) -> Any:
        if key not in raw:
            raise SimCellError(f"{path}: missing key {key!r}")
        return raw[key]

    try:
        params = SimCellParams(
            name=str(get("name")),
            capacity_ah=float(get("capacity_ah")),
            charge_efficiency=float(get("charge_efficiency")),
            soc_axis=np.array(get("soc_axis"), dtype=float),
            ocv_v=np.array(get("ocv_v"), dtype=float),
            hysteresis_v=float(get("hysteresis_v")),
            hysteresis_rate_per_soc=float(get("hysteresis_rate_per_soc")),
            soc_shape={k: float(v) for k, v in get("soc_shape").items()},
            ohmic=Resistance(**get("ohmic")),
            branches=tuple(Branch(**b) for b in get("branches")),
        )
    except (TypeError, ValueError, AttributeError) as exc:
        raise SimCellError(f"{path}: bad value: {exc}") from None
    axis, ocv = params.soc_axis, params.ocv_v
    if axis.shape != ocv.shape or axis.size < 2:
        raise SimCellError(f"{path}: key 'ocv_v' must match 'soc_axis' in length (>= 2)")
    if axis[0] != 0.0 or axis[-1] != 1.0 or np.any(np.diff(axis) <= 0):
        raise SimCellError(f"{path}: key 'soc_axis' must increase strictly from 0 to 1")
    if np.any(np.diff(ocv) <= 0):
        raise SimCellError(f"{path}: key 'ocv_v' must increase strictly")
    if params.capacity_ah <= 0 or not 0 < params.charge_efficiency <= 1:
        raise SimCellError(f"{path}: keys 'capacity_ah' > 0, 'charge_efficiency' in (0, 1]")
    for i, b in enumerate((params.ohmic, *params.branches)):
        if b.r_ohm <= 0 or b.discharge_factor <= 0 or b.current_coeff_per_c < 0:
            raise SimCellError(f"{path}: resistance {i} (ohmic=0, branches from 1) invalid")
        if isinstance(b, Branch) and b.tau_s <= 0:
            raise SimCellError(f"{path}: key 'branches'[{i - 1}].tau_s must be > 0")
    return params


def _shape(p: SimCellParams, soc: np.ndarray) -> np.ndarray:
    s = p.soc_shape
    return (1.0 + s["low_gain"] * np.exp(-soc / s["low_width"])
            + s["high_gain"] * np.exp(-(1.0 - soc) / s["high_width"]))


def resistance_ohm(p: SimCellParams, law: Resistance, soc: np.ndarray,
                   current_a: np.ndarray) -> np.ndarray:
    """Value of one resistance law at ``soc`` and ``current_a`` (A, charge > 0), in Ω."""
    direction = np.where(current_a < 0, law.discharge_factor, 1.0)
    magnitude = 1.0 + law.current_coeff_per_c * np.abs(current_a) / p.capacity_ah
    return law.r_ohm * _shape(p, soc) * direction / magnitude


@dataclass(frozen=True)
class _State:
    soc: float
    h: float
    u_v: tuple[float, ...]


def _integrate(p: SimCellParams, time_s: np.ndarray, current_a: np.ndarray,
               state: _State, dt0_s: float = 0.0,
               factors: tuple[np.ndarray, np.ndarray] | None = None
               ) -> tuple[dict[str, np.ndarray], _State]:
    """Integrate from ``state``; sample 0's current flows for ``dt0_s`` before it.

    ``factors``: per-sample multipliers on the ohmic and on every branch resistance
    (:mod:`sim.thermal`); with them the arrays also hold ``heat_w``, the dissipation
    R0·I² + Σ u_i²/R_i (W) of each sample."""
    dt = np.diff(time_s, prepend=time_s[0] - dt0_s)
    gain = np.where(current_a > 0, p.charge_efficiency, 1.0) / p.capacity_c
    soc = state.soc + np.cumsum(gain * current_a * dt)
    out_of_range = np.flatnonzero((soc < -_SOC_TOLERANCE) | (soc > 1 + _SOC_TOLERANCE))
    if out_of_range.size:
        k = out_of_range[0]
        raise SimCellError(
            f"simulated cell SOC {soc[k]:.4f} outside [0, 1] (off the OCV table) at "
            f"t = {time_s[k]:.1f} s (sample {k}); choose a different start SOC or profile")
    soc = np.clip(soc, 0.0, 1.0)
    soc_mid = np.clip(soc - 0.5 * gain * current_a * dt, 0.0, 1.0)

    sign = np.sign(current_a)
    log_e = -p.hysteresis_rate_per_soc * np.abs(current_a) * dt / p.capacity_c
    h = linear_recursion(log_e, -np.expm1(log_e) * sign, state.h)

    up = np.zeros_like(soc)
    u_end = []
    heat_w = np.zeros_like(soc)
    for branch, u0 in zip(p.branches, state.u_v, strict=True):
        log_a = -dt / branch.tau_s
        r_ohm = resistance_ohm(p, branch, soc_mid, current_a)
        if factors is not None:
            r_ohm = r_ohm * factors[1]
        u = linear_recursion(log_a, -np.expm1(log_a) * (r_ohm * current_a), u0)
        up += u
        u_end.append(float(u[-1]))
        if factors is not None:
            heat_w += u * u / r_ohm
    ocv = np.interp(soc, p.soc_axis, p.ocv_v)
    r0_ohm = resistance_ohm(p, p.ohmic, soc, current_a)
    if factors is not None:
        r0_ohm = r0_ohm * factors[0]
    ohmic = r0_ohm * current_a
    ocv_h = ocv + p.hysteresis_v * h
    arrays = {"soc": soc, "h": h, "ocv_v": ocv_h, "up_v": up, "voltage_v": ocv_h + up + ohmic}
    if factors is not None:
        arrays["heat_w"] = heat_w + ohmic * current_a
    return arrays, _State(float(soc[-1]), float(h[-1]), tuple(u_end))


class SimCell:
    """A steppable simulated cell (for the real-time pack node).

    :param params: cell parameters (default: ``sim/cells/lfp-8ah-sim.yaml``).
    :param soc0: initial SOC (fraction); the cell starts rested (no polarization).
    :param h0: initial hysteresis state in [−1, 1] (+1 after charging, −1 after discharge).
    """

    def __init__(self, params: SimCellParams | None = None, soc0: float = 0.5,
                 h0: float = 0.0) -> None:
        self.params = params or load_params()
        if not 0.0 <= soc0 <= 1.0 or not -1.0 <= h0 <= 1.0:
            raise SimCellError(f"soc0 {soc0} must be in [0, 1] and h0 {h0} in [-1, 1]")
        self._state = _State(soc0, h0, (0.0,) * len(self.params.branches))
        self._last = self._output(0.0)

    def _output(self, current_a: float) -> dict[str, np.ndarray]:
        arrays, _ = _integrate(self.params, np.zeros(1), np.array([current_a]), self._state)
        return arrays

    def step(self, current_a: float, dt_s: float) -> float:
        """Apply ``current_a`` (A, charge > 0) for ``dt_s`` (s); return terminal voltage (V).

        Raises :class:`SimCellError` (state unchanged) if SOC would leave [0, 1].
        """
        if dt_s < 0:
            raise SimCellError(f"dt_s must be >= 0, got {dt_s}")
        arrays, state = _integrate(self.params, np.zeros(1), np.array([float(current_a)]),
                                   self._state, dt0_s=dt_s)
        self._state, self._last = state, arrays
        return float(arrays["voltage_v"][0])

    @property
    def soc(self) -> float:
        """State of charge (fraction)."""
        return self._state.soc

    @property
    def up_v(self) -> float:
        """Total polarization voltage Σ u_i (V)."""
        return float(sum(self._state.u_v))

    @property
    def ocv_v(self) -> float:
        """Open-circuit voltage including hysteresis (V)."""
        return float(self._last["ocv_v"][0])


def simulate(profile: Profile, soc0: float, cell_params: SimCellParams | None = None,
             h0: float = 0.0) -> Recording:
    """Simulate a whole profile (exact voltages, no sensor noise) from a rested cell.

    :returns: a :class:`Recording` with ``voltage_v`` (exact), ``soc_true``, ``up_true_v``
        (total polarization voltage) and ``segment`` from the profile.
    """
    p = cell_params or load_params()
    if not 0.0 <= soc0 <= 1.0 or not -1.0 <= h0 <= 1.0:
        raise SimCellError(f"soc0 {soc0} must be in [0, 1] and h0 {h0} in [-1, 1]")
    time_s = np.asarray(profile.time_s, dtype=float)
    current_a = np.asarray(profile.current_a, dtype=float)
    arrays, _ = _integrate(p, time_s, current_a, _State(soc0, h0, (0.0,) * len(p.branches)))
    return Recording(time_s, current_a, arrays["voltage_v"], arrays["soc"], arrays["up_v"],
                     profile.segment, source=f"sim:{p.name}")
