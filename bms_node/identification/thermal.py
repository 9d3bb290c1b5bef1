"""Identification across temperatures: one cell file with a temperature axis.

The tests are grouped by temperature (each recording's median ``temperature_c``; groups
closer than :data:`GROUP_TOLERANCE_K` merge); the low-rate OCV branches apply at every
temperature. Each group is identified on its own as a single-temperature cell
(:func:`bms_node.identification.pipeline.identify`); the group nearest
:data:`REFERENCE_C` gives the cell file's tables, and every group's Rb, Rp,t and τ = Rp,t·Cp
tables divided by the reference's (the median over the SOC points in :data:`FACTOR_SOC`)
give its factors (:class:`~bms_node.model.temperature.TemperatureAxis`). The model error at
each temperature is measured on that group's tests by the cell with the axis, at the
group's temperature (:func:`~bms_node.model.temperature.cell_at`): what the estimator
runs there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from bms_node.identification import model_error as error_mod
from bms_node.identification.pipeline import Identification, Options, identify
from bms_node.identification.pulse import PulseWindow
from bms_node.identification.segments import IdentificationError, soc_series
from bms_node.model.params import CellParams, ModelError
from bms_node.model.simulate import simulate_voltage_given_soc
from bms_node.model.temperature import KELVIN, TemperatureAxis, cell_at
from bms_node.recording import Recording

GROUP_TOLERANCE_K = 3.0
REFERENCE_C = 25.0
FACTOR_SOC = (0.2, 0.9)
PULSE_RESISTANCE_S = 10.0  # the pulse resistance compared: ΔV/ΔI after this long
PULSE_SOC = 0.5  # ... at the pulse nearest this SOC
KINDS = ("pulse", "cc", "drive")


def recording_temperature(rec: Recording) -> float | None:
    """The median of ``rec``'s ``temperature_c`` (°C), None without the column."""
    if rec.temperature_c is None:
        return None
    return float(np.median(rec.temperature_c))


def groups(recs: dict[str, list[Recording]]) -> list[tuple[float, dict[str, list[Recording]]]]:
    """The recordings of each kind (:data:`KINDS`) grouped by temperature, coldest first:
    (the group's temperature in °C, its recordings by kind); empty if none has a
    temperature. The group's temperature is its pulse tests' median (else all its
    recordings'). :raises IdentificationError: some have a temperature and some not."""
    rated = [(recording_temperature(r), kind, r) for kind in KINDS for r in recs.get(kind, [])]
    missing = [r.source for t, _, r in rated if t is None]
    if len(missing) == len(rated):
        return []
    if missing:
        raise IdentificationError(f"{missing[0]}: no temperature_c column while other tests "
                                  "have one: give --temperature-c for files without it")
    known = sorted(((t, kind, r) for t, kind, r in rated if t is not None),
                   key=lambda x: x[0])
    out: list[list[tuple[float, str, Recording]]] = []
    for item in known:
        if out and item[0] - out[-1][-1][0] <= GROUP_TOLERANCE_K:
            out[-1].append(item)
        else:
            out.append([item])
    result = []
    for members in out:
        by_kind = {kind: [r for _, k, r in members if k == kind] for kind in KINDS}
        temps = [t for t, k, _ in members if k == "pulse"] or [t for t, _, _ in members]
        result.append((round(float(np.median(temps)), 1), by_kind))
    return result


@dataclass(frozen=True)
class TemperaturePoint:
    """One temperature's identification and how the cell with the axis fits it there."""

    temperature_c: float
    identification: Identification
    factors: tuple[float, float, float]  # Rb, Rp,t, τ
    rpc_factors: tuple[float, ...]  # each Rp,c row
    pulse_resistance_data_ohm: float  # the data's 10 s pulse resistance (NaN: no pulse)
    pulse_resistance_model_ohm: float  # the axis cell's, on the same pulse
    model_error: ModelError


@dataclass(frozen=True)
class ThermalIdentification:
    """The cell with a temperature axis and its points (coldest first)."""

    cell: CellParams
    reference_c: float
    points: tuple[TemperaturePoint, ...]
    extrapolation: tuple[str, ...]  # the measured comparison of the outside rules


def _factor(table: np.ndarray, reference: np.ndarray, axis: np.ndarray) -> float:
    inner = (axis >= FACTOR_SOC[0]) & (axis <= FACTOR_SOC[1])
    return float(np.median(table[inner] / reference[inner]))


def _rpc_factors(cell: CellParams, reference: CellParams, rp_factor: float) -> np.ndarray:
    """Each Rp,c row's factor (median over :data:`FACTOR_SOC` of the row ratio); the Rp,t
    factor for every row where the two cells' Rp,c current axes differ in length."""
    if cell.rpc_ohm.shape != reference.rpc_ohm.shape:
        return np.full(len(reference.rpc_ohm), rp_factor)
    return np.array([_factor(row, ref, reference.soc_axis)
                     for row, ref in zip(cell.rpc_ohm, reference.rpc_ohm, strict=True)])


def _pulse_resistance(windows: Sequence[PulseWindow], capacity_ah: float,
                      cell: CellParams | None) -> float:
    """ΔV/ΔI (Ω) :data:`PULSE_RESISTANCE_S` into the 1C discharge pulse nearest
    :data:`PULSE_SOC`, measured (``cell`` None) or simulated open loop by ``cell``."""
    dis = [w for w in windows if w.pulse_current_a < 0]
    if not dis:
        return float("nan")
    w = min(dis, key=lambda w: (abs(abs(w.pulse_current_a) - capacity_ah) / capacity_ah
                                + abs(w.soc_start - PULSE_SOC)))
    volts = (w.voltage_v if cell is None else
             simulate_voltage_given_soc(cell, w.time_s, w.current_a, w.soc).voltage_v)
    start = int(np.flatnonzero(np.abs(w.current_a) > 0.5 * abs(w.pulse_current_a))[0])
    at = int(np.searchsorted(w.time_s, w.time_s[start] + PULSE_RESISTANCE_S))
    return float((volts[start - 1] - volts[at]) / (w.current_a[start - 1] - w.current_a[at]))


def _extrapolation(temps: np.ndarray, factors: np.ndarray, rpc: np.ndarray,
                   reference_c: float) -> list[str]:
    """Leave each end point out: its Rb, Rp,t and Rp,c factors predicted from the others by
    the axis's outside rule (Arrhenius continuation) and by clamping (held at the nearest
    point), against what was identified there (% error)."""
    lines = []
    if len(temps) < 3:
        return ["outside rule: not measured (needs 3 or more temperatures)"]
    every = np.vstack((factors, rpc.T))  # rows Rb, Rp,t, τ, Rp,c...
    names = ((0, "Rb"), (1, "Rp,t"), *((3 + j, f"Rp,c[{j}]") for j in range(rpc.shape[1])))
    for end in (0, len(temps) - 1):
        keep = [k for k in range(len(temps)) if k != end]
        ref = reference_c if reference_c in temps[keep] else float(temps[keep][0])
        scale = every[:, temps.tolist().index(ref)]
        part = every[:, keep] / scale[:, None]
        axis = TemperatureAxis(temps[keep], ref, part[0], part[1], part[2], part[3:].T)
        got = axis.factors(np.array([temps[end]]))[:, 0]
        got[2] *= got[1]  # the lookup's third row is Cp = τ/Rp: back to τ
        got *= scale
        held = every[:, keep[0] if end == 0 else keep[-1]]
        parts = [f"{name} Arrhenius {100 * (got[i] / every[i, end] - 1):+.1f} %, clamped "
                 f"{100 * (held[i] / every[i, end] - 1):+.1f} %" for i, name in names]
        lines.append(f"{temps[end]:g} °C left out, from {', '.join(f'{t:g}' for t in temps[keep])}"
                     f" °C: " + "; ".join(parts))
    return lines


def identify_over_temperature(grouped: list[tuple[float, dict[str, list[Recording]]]],
                              ocv_recs: list[Recording], options: Options
                              ) -> ThermalIdentification:
    """Identify every group (:func:`groups`, at least two) and build the cell with the
    temperature axis (module docstring). :raises IdentificationError: a group fails."""
    results = []
    for temperature, recs in grouped:
        try:
            results.append(identify(recs["pulse"], recs["cc"], ocv_recs, options,
                                    report=False, drive_recs=recs["drive"],
                                    model_error=False))
        except IdentificationError as exc:
            raise IdentificationError(f"at {temperature:g} °C: {exc}") from None
    temps = np.array([t for t, _ in grouped])
    ref_index = int(np.argmin(np.abs(temps - REFERENCE_C)))
    reference = results[ref_index].cell
    axis = reference.soc_axis
    factors = np.array([[_factor(r.cell.rb_ohm, reference.rb_ohm, axis),
                         _factor(r.cell.rpt_ohm, reference.rpt_ohm, axis),
                         _factor(r.cell.rpt_ohm * r.cell.cp_f, reference.rpt_ohm * reference.cp_f,
                                 axis)] for r in results]).T
    factors[:, ref_index] = 1.0
    rpc = np.array([_rpc_factors(r.cell, reference, factors[1, k])
                    for k, r in enumerate(results)])
    rpc[ref_index] = 1.0
    thermal = TemperatureAxis(temps, float(temps[ref_index]), factors[0], factors[1],
                              factors[2], rpc)
    cell = replace(reference, temperature=thermal)
    errors, points = [], []
    for k, ((temperature, recs), result) in enumerate(zip(grouped, results, strict=True)):
        at = cell_at(cell, temperature)
        offset = result.current_offset_a if options.correct_offset else None
        scored = []
        for kind in KINDS:
            for rec in recs[kind]:
                if offset:
                    rec = replace(rec, current_a=np.asarray(rec.current_a) - offset)
                soc = soc_series(rec, result.capacity_ah, options.soc0,
                                 options.coulombic_efficiency)
                scored.append(error_mod.score(at, rec, soc, kind, False))
        error = error_mod.measure(scored, result.capacity_ah)
        errors.append(error)
        points.append(TemperaturePoint(
            float(temperature), result, (float(factors[0, k]), float(factors[1, k]),
                                         float(factors[2, k])), tuple(rpc[k].tolist()),
            _pulse_resistance(result.pulse_windows, result.capacity_ah, None),
            _pulse_resistance(result.pulse_windows, result.capacity_ah, at), error))
    thermal = replace(thermal, bias_std_v=tuple(e.bias_std_v for e in errors))
    cell = replace(reference, temperature=thermal, model_error=errors[ref_index])
    outside = _extrapolation(temps, factors, rpc, float(temps[ref_index]))
    return ThermalIdentification(cell, float(temps[ref_index]), tuple(points), tuple(outside))


def format_thermal_report(result: ThermalIdentification) -> str:
    """The per-temperature parameters, factors, pulse resistances and model errors."""
    ref = next(p for p in result.points if p.temperature_c == result.reference_c)
    ref_data, ref_model = ref.pulse_resistance_data_ohm, ref.pulse_resistance_model_ohm
    lines = [f"cell {result.cell.name!r} over temperature: {len(result.points)} points, "
             f"tables at {result.reference_c:g} °C (the point nearest {REFERENCE_C:g} °C); "
             f"factors = median over SOC {FACTOR_SOC[0]:g}–{FACTOR_SOC[1]:g} of each "
             "temperature's own table / the reference's",
             "each parameter's fitted value per temperature (own identification, SOC 0.5):",
             "      T °C   Rb mΩ  Rp,t mΩ     τ s   Rp,c(-1C) mΩ  wp rise c 1/s   Rb ×   Rp ×"
             "    τ ×  Rp,c × (rows)  R10 data mΩ  R10 model mΩ  R10/ref data  model  "
             "slow-error RMS mV"]
    for p in result.points:
        c = p.identification.cell
        at = [float(np.interp(0.5, c.soc_axis, v)) for v in (c.rb_ohm, c.rpt_ohm, c.cp_f)]
        dis = int(np.argmin(np.abs(c.rpc_current_axis_a + c.capacity_ah)))
        rpc = float(np.interp(0.5, c.soc_axis, c.rpc_ohm[dis]))
        rms = float(np.sqrt(np.mean(p.model_error.bias_std_v ** 2)))
        lines.append(
            f"  {p.temperature_c:8.1f} {1e3 * at[0]:7.2f} {1e3 * at[1]:8.2f} "
            f"{at[1] * at[2]:7.1f} {1e3 * rpc:14.2f} {c.wp_law.rise_poly[2]:14.3e} "
            f"{p.factors[0]:6.3f} {p.factors[1]:6.3f} {p.factors[2]:6.3f} "
            f"{'/'.join(f'{v:.2f}' for v in p.rpc_factors):>14s} "
            f"{1e3 * p.pulse_resistance_data_ohm:12.2f} {1e3 * p.pulse_resistance_model_ohm:13.2f}"
            f" {p.pulse_resistance_data_ohm / ref_data:13.3f} "
            f"{p.pulse_resistance_model_ohm / ref_model:6.3f} {1e3 * rms:18.2f}")
    lines.append(f"R10: ΔV/ΔI {PULSE_RESISTANCE_S:g} s into the 1C discharge pulse nearest "
                 f"SOC {PULSE_SOC:g} (data: measured; model: the cell file at that "
                 "temperature, open loop)")
    lines.append("between points: PCHIP of ln(factor) in 1/T (K); outside: the end tangent "
                 f"(Arrhenius) for {25:g} K, then held; model-error σ outside: the end "
                 "point's × the Rb factor's growth")
    lines += [f"  {line}" for line in result.extrapolation]
    lines.append("held at the reference temperature (not on the axis): OCV (these data: no "
                 "entropic term), capacity (the SOC scale is the same at every temperature; "
                 "the cold's lower delivered charge is polarization), the wp law, the slow "
                 "branch")
    kelvin = np.array([p.temperature_c for p in result.points]) + KELVIN
    rb = np.array([p.factors[0] for p in result.points])
    if len(kelvin) >= 2 and np.all(rb > 0):
        slope = np.polyfit(1.0 / kelvin, np.log(rb), 1)[0]
        lines.append(f"Rb apparent activation energy (least squares, ln Rb vs 1/T): "
                     f"{slope * 8.314462618 / 1e3:.1f} kJ/mol")
    return "\n".join(lines)
