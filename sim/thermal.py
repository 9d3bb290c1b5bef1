"""The simulated cell's temperature: a lumped thermal model and Arrhenius resistances.

One temperature T per cell, heated by the cell's own dissipation and cooled to the air::

    C_th·dT/dt = Q − hA·(T − T_ambient)        (W; C_th in J/K, hA in W/K)
    Q = R0·I² + Σ u_i²/R_i                       (irreversible heat: ohmic + polarization)

Every resistance of :mod:`sim.cell` is multiplied by ``exp(Ea/R_gas·(1/T − 1/T_ref))`` (T in
K, 1 at ``reference_c``): the ohmic one with :attr:`ThermalParams.ohmic_activation_j_per_mol`,
the RC branches with :attr:`ThermalParams.branch_activation_j_per_mol`; time constants are
kept (each branch's capacitance scales inversely), capacity and OCV do not change.

Integration: sample k's resistances are those at the temperature at the start of its
interval (T[k−1]; the thermal time constant is ~45 min, a sample 0.1 s); T is integrated
exactly for the heat held over each interval. The coupled system is solved by fixed-point
iteration over the whole profile (each pass one vectorized run of the cell), until the
temperatures move by less than :data:`CONVERGED_K`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bms_node.identification.recursion import linear_recursion
from bms_node.recording import Recording
from sim.cell import SimCellError, SimCellParams, _integrate, _State

if TYPE_CHECKING:
    from sim.profiles import Profile

KELVIN = 273.15
GAS_CONSTANT_J_PER_MOL_K = 8.314462618
CONVERGED_K = 1e-9  # fixed-point iteration stops when no temperature moves more (K)
MAX_PASSES = 50
#: ``bms-sim --ambient-c`` range (°C): a vehicle's −20…45 °C with margin; beyond it the
#: activation energies (from 0…45 °C data) would be extrapolated far
AMBIENT_RANGE_C = (-30.0, 60.0)


@dataclass(frozen=True)
class ThermalParams:
    """Lumped thermal model and temperature dependence of the simulated 8 Ah cell.

    Defaults: the thermal DFN cell's lumped model (``dfn-lfp-thermal`` README: 2.3 Ah,
    m·c_p = 77.6 J/K = 70 g × 1108 J/(kg·K), A = 6.37·10⁻³ m², h = 7 W/(m²·K) still air)
    scaled to 8 Ah with mass ∝ capacity and area ∝ mass^(2/3): C_th = 270 J/K,
    hA = 0.102 W/K (time constant 44 min). Activation energies from the same model: its
    electrolyte conductivity (17.1 kJ/mol) for the ohmic resistance, and for the RC
    branches (reaction and diffusion) 35 kJ/mol, within its 30.3…53.4 kJ/mol of
    diffusivities and exchange currents: ohmic × 1.88, branches × 3.64 at 0 °C.

    :param heat_capacity_j_per_k: C_th (J/K).
    :param cooling_w_per_k: hA, heat transfer coefficient × area to the ambient (W/K).
    :param ohmic_activation_j_per_mol: Ea of the ohmic resistance (J/mol).
    :param branch_activation_j_per_mol: Ea of every RC branch resistance (J/mol).
    :param reference_c: the temperature the cell file's resistances hold at (°C).
    """

    heat_capacity_j_per_k: float = 270.0
    cooling_w_per_k: float = 0.102
    ohmic_activation_j_per_mol: float = 17.1e3
    branch_activation_j_per_mol: float = 35.0e3
    reference_c: float = 25.0

    def __post_init__(self) -> None:
        if not (self.heat_capacity_j_per_k > 0 and self.cooling_w_per_k > 0
                and self.ohmic_activation_j_per_mol >= 0
                and self.branch_activation_j_per_mol >= 0):
            raise SimCellError(f"thermal parameters must be positive (C_th, hA) and "
                               f"non-negative (Ea): {self}")


def arrhenius(temperature_c: np.ndarray | float, activation_j_per_mol: float,
              reference_c: float) -> np.ndarray:
    """The factor on a resistance at ``temperature_c`` (°C): 1 at ``reference_c``."""
    t_k = np.asarray(temperature_c, dtype=float) + KELVIN
    return np.exp(activation_j_per_mol / GAS_CONSTANT_J_PER_MOL_K
                  * (1.0 / t_k - 1.0 / (reference_c + KELVIN)))


def simulate_thermal(profile: Profile, soc0: float, params: SimCellParams, ambient_c: float,
                     thermal: ThermalParams = ThermalParams(), start_c: float | None = None,
                     h0: float = 0.0) -> tuple[Recording, np.ndarray]:
    """Simulate a whole profile with self-heating from a rested cell at ``start_c`` (°C;
    default the ambient, soaked).

    :returns: the recording (exact voltages, as :func:`sim.cell.simulate`) and the true
        cell temperature at each sample (°C).
    :raises SimCellError: SOC off the table, or the iteration does not converge.
    """
    if not 0.0 <= soc0 <= 1.0 or not -1.0 <= h0 <= 1.0:
        raise SimCellError(f"soc0 {soc0} must be in [0, 1] and h0 {h0} in [-1, 1]")
    time_s = np.asarray(profile.time_s, dtype=float)
    current_a = np.asarray(profile.current_a, dtype=float)
    state = _State(soc0, h0, (0.0,) * len(params.branches))
    t0_c = ambient_c if start_c is None else start_c
    dt = np.diff(time_s, prepend=time_s[0])
    log_a = -dt * thermal.cooling_w_per_k / thermal.heat_capacity_j_per_k
    temperature = np.full(len(time_s), t0_c)
    for _ in range(MAX_PASSES):
        before = np.concatenate(([t0_c], temperature[:-1]))  # each interval's start
        factors = (arrhenius(before, thermal.ohmic_activation_j_per_mol, thermal.reference_c),
                   arrhenius(before, thermal.branch_activation_j_per_mol, thermal.reference_c))
        arrays, _ = _integrate(params, time_s, current_a, state, factors=factors)
        rise = linear_recursion(log_a, -np.expm1(log_a) * arrays["heat_w"]
                                / thermal.cooling_w_per_k, t0_c - ambient_c)
        new = ambient_c + rise
        moved = float(np.max(np.abs(new - temperature))) if len(new) else 0.0
        temperature = new
        if moved < CONVERGED_K:
            break
    else:
        raise SimCellError(f"thermal model did not converge in {MAX_PASSES} passes "
                           f"(last change {moved:.3g} K)")
    rec = Recording(time_s, current_a, arrays["voltage_v"], arrays["soc"], arrays["up_v"],
                    profile.segment, source=f"sim:{params.name} at {ambient_c:g} C ambient")
    return rec, temperature


@dataclass(frozen=True)
class TemperatureSensorParams:
    """A cell temperature sensor: a fixed per-cell offset drawn uniformly within
    ± ``offset_k`` (K; an NTC's typical ±0.5 K tolerance) and the bus's 0.1 K resolution."""

    offset_k: float = 0.5
    resolution_k: float = 0.1


def measure_temperatures(true_c: np.ndarray, seed: int,
                         sensor: TemperatureSensorParams = TemperatureSensorParams()
                         ) -> np.ndarray:
    """Sensor readings (°C) of true cell temperatures ``true_c`` (T, N): seeded offsets
    (their own stream, so other draws of ``seed`` are unchanged), quantized."""
    true_c = np.asarray(true_c, dtype=float)
    rng = np.random.default_rng([seed, 24])
    offset = sensor.offset_k * rng.uniform(-1.0, 1.0, true_c.shape[-1])
    return np.round((true_c + offset) / sensor.resolution_k) * sensor.resolution_k
