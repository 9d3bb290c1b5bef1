"""Plain-text report of an :class:`~bms_node.identification.pipeline.Identification`."""

from __future__ import annotations

import itertools

import numpy as np

from bms_node.estimation import ohmic
from bms_node.identification.observability import format_resolution, soc_resolution
from bms_node.identification.pipeline import Identification
from bms_node.identification.wp_fit import at_bound
from bms_node.model.params import CellParams


def _per_current_table(result: Identification, attribute: str, scale: float) -> list[str]:
    fits = result.single_fits
    currents = sorted({round(f.currents_a[0] / result.capacity_ah, 2) for f in fits})
    lines = ["    SOC  " + "".join(f"{c:>+8.1f}C" for c in currents)]
    for group in result.pulse_fits:
        row = {round(f.currents_a[0] / result.capacity_ah, 2): getattr(f, attribute)
               for f in fits if abs(f.soc - group.soc) <= 0.03}
        lines.append(f"  {group.soc:5.3f}" + "".join(
            f"{row[c] * scale:9.2f}" if c in row else "        -" for c in currents))
    return lines


def format_report(result: Identification) -> str:
    """The fit quality and identified values, for a terminal."""
    cell = result.cell
    out = [f"cell {cell.name!r}: capacity {result.capacity_ah:.4f} Ah"]
    offset = result.current_offset_a
    if offset is not None:
        prefix = ("" if result.capacity_measured_ah is None else
                  f"low-rate run: capacity {result.capacity_measured_ah:.4f} Ah, ")
        out.append(f"  {prefix}current offset {offset * 1e3:+.2f} mA ({result.offset_how}); "
                   "if the vehicle "
                   f"reads current through this sensor: node.yaml current_sensor.offset_a: "
                   f"{offset:.4f}")
    out.append(f"OCV: {result.ocv.method}; {cell.ocv_v[0]:.3f} V at SOC "
               f"{cell.soc_axis[0]:g} … {cell.ocv_v[-1]:.3f} V at SOC {cell.soc_axis[-1]:g}")
    out.append(f"hysteresis half-gap (ocv_hysteresis_v): "
               f"{float(np.mean(cell.ocv_hysteresis_v)) * 1e3:.1f} mV; {result.half_gap_how}")
    if result.drive_fit is not None:
        out += _drive_lines(result)
    if not result.pulse_fits:
        out.append("no pulse tests: Rb, Rp,t, Cp from the drive fit")
        return _tail(result, out)
    out.append("pulse fits, all pulses at a SOC point jointly ("
               + ("the drive fit above started from these and replaced them where the drive "
                  "reaches in SOC):"
                  if result.drive_fit is not None else "these go into the cell file):"))
    out.append("    SOC   Rb mΩ  Rp,t mΩ     Cp F     τ s  pulses  RMSE mV  max mV")
    for f in result.pulse_fits:
        out.append(f"  {f.soc:5.3f} {f.rb_ohm * 1e3:7.3f} {f.rpt_ohm * 1e3:8.3f} "
                   f"{f.cp_f:8.0f} {f.tau_s:7.1f} {len(f.currents_a):7d} "
                   f"{f.rmse_v * 1e3:8.2f} {f.max_error_v * 1e3:7.2f}")
    out.append("each pulse alone, Rp,t in mΩ by pulse current (shows the current and "
               "direction dependence the per-SOC table averages over):")
    out += _per_current_table(result, "rpt_ohm", 1e3)
    out.append("each pulse alone, Rb in mΩ by pulse current:")
    out += _per_current_table(result, "rb_ohm", 1e3)
    if result.step_count:
        out.append(f"one-sample voltage step / (Rb·ΔI) over {result.step_count} current steps "
                   f"of the pulse tests: {cell.rb_step_ratio:.4f} (rb_step_ratio: online "
                   "ohmic tracking compares the vehicle's steps to this)")
    else:
        out.append("no one-sample current step in the pulse tests moves the voltage by "
                   f">= {ohmic.OhmicSettings().min_step_v * 1e3:g} mV: rb_step_ratio 1 "
                   "(online ohmic tracking compares against the file's Rb as it is)")
    return _tail(result, out)


def _drive_lines(result: Identification) -> list[str]:
    fit = result.drive_fit
    assert fit is not None  # called only for a result with a drive fit
    out = [f"drive fit (Levenberg–Marquardt on the open-loop voltage, {fit.samples} samples "
           f"inside SOC 0.05–0.95, {fit.iterations} iterations): weighted RMS "
           f"{fit.rmse_v * 1e3:.2f} mV; knots at SOC "
           f"{', '.join(f'{k:.2f}' for k in fit.knots)}",
           "    SOC   Rb mΩ  Rp,t mΩ     Cp F     τ s"]
    for k, rb, rpt, cp in zip(fit.knots, fit.rb_ohm, fit.rpt_ohm, fit.cp_f, strict=True):
        out.append(f"  {k:5.3f} {rb * 1e3:7.2f} {rpt * 1e3:8.2f} {cp:8.0f} {rpt * cp:7.1f}")
    out.append(f"  initial Up per file: {', '.join(f'{u * 1e3:+.1f} mV' for u in fit.up0_v)}")
    if fit.frozen:
        out.append(f"  not identifiable from the drive (kept at the start value): "
                   f"{', '.join(fit.frozen)}")
    return out


def _tail(result: Identification, out: list[str]) -> str:
    cell = result.cell
    if result.step_count and not result.pulse_fits:
        out.append(f"one-sample voltage step / (Rb·ΔI) over {result.step_count} current steps "
                   f"of the drives: {cell.rb_step_ratio:.4f} (rb_step_ratio)")
    out.append("Rp,c (Eq. 3) rows:")
    for row in result.rpc_rows:
        out.append(f"  {row.current_a:+8.3f} A: {np.count_nonzero(row.covered)}/"
                   f"{len(row.covered)} SOC points measured, "
                   f"{row.rpc_ohm.min() * 1e3:.2f}–{row.rpc_ohm.max() * 1e3:.2f} mΩ")
    out.append("wp rise rate per constant-current run (transition window):")
    out.append("    I (C)   rate 1/s  DPR RMSE mV  max mV  Thevenin RMSE mV")
    for r in result.run_rates:
        note = "  (at search bound: not used)" if at_bound(r) else ""
        out.append(f"  {r.current_a / result.capacity_ah:+7.2f} {r.rate_per_s:10.3e} "
                   f"{r.rmse_v * 1e3:12.2f} {r.max_error_v * 1e3:7.2f} "
                   f"{r.rmse_thevenin_v * 1e3:17.2f}{note}")
    a, b, c = cell.wp_law.rise_poly
    out.append(f"wp rise law: dwp/dt = {a:.3e}·I² + {b:+.3e}·I + {c:+.3e} /s (I in C); "
               "thresholds and fall rates: the paper's (not identifiable from these tests)")
    out += [f"note: {n}" for n in result.notes]
    if result.errors:
        out.append("open-loop voltage error, whole recording (SOC given; OCV on the "
                   "recording's hysteresis side, midline ± half-gap; DPR with the fitted law "
                   "vs Thevenin Rp = Rp,t; 'midline': DPR on the cell file's OCV alone, as "
                   "the estimators run it):")
        out.append("  kind   samples   DPR RMSE mV  max mV   Thevenin RMSE mV  max mV  "
                   "midline RMSE mV  SOC 5-95 %: DPR / Thevenin RMSE mV  file")
        for e in result.errors:
            out.append(f"  {e.kind:5s} {e.samples:9d} {e.rmse_dpr_v * 1e3:12.2f} "
                       f"{e.max_dpr_v * 1e3:7.2f} {e.rmse_thevenin_v * 1e3:18.2f} "
                       f"{e.max_thevenin_v * 1e3:7.2f} {e.rmse_dpr_midline_v * 1e3:16.2f} "
                       f"{e.rmse_dpr_inner_v * 1e3:18.2f} / {e.rmse_thevenin_inner_v * 1e3:6.2f}"
                       f"  {e.source}")
    out += _model_error_lines(cell)
    out += format_resolution(soc_resolution(cell))
    return "\n".join(out)


def _model_error_lines(cell: CellParams) -> list[str]:
    """The cell file's ``model_error`` section, for a terminal (none: nothing)."""
    e = cell.model_error
    if e is None:
        return []
    out = [f"model error (model_error; the estimators take their voltage noise from it): "
           f"slow part = the residual's {e.window_s:g} s moving average, decorrelating in "
           f"{e.bias_tau_s:.0f} s (bias_tau_s) and {100 * e.bias_soc_length:.0f} % SOC "
           f"throughput (bias_soc_length), its excursions in "
           f"{e.current_tau_s:.0f} s (current_tau_s); fast part RMS {e.voltage_std_v * 1e3:.2f} mV "
           "(voltage_std_v); scored on:"]
    out += [f"  {line}" for line in e.scored]
    edges = e.current_edges_c
    heads = [f"{lo:g}-{hi:g}C" for lo, hi in itertools.pairwise(edges)]
    heads.append(f">={edges[-1]:g}C")
    out.append("  slow-error RMS mV (bias_std_v) by SOC band and effective current "
               "(|I| low-passed over current_tau_s):")
    out.append("    SOC %   " + "".join(f"{h:>10s}" for h in heads))
    for lo, hi, row in zip(e.soc_edges[:-1], e.soc_edges[1:], e.bias_std_v, strict=True):
        out.append(f"  {100 * lo:3.0f}–{100 * hi:3.0f}  "
                   + "".join(f"{1e3 * v:10.2f}" for v in row))
    return out
