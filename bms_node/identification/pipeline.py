"""Identification end to end: test recordings → :class:`CellParams` and fit quality.

Order (each step uses the ones before): capacity, current-sensor offset and OCV from the
low-rate run (without one, the offset is the level of the pulse tests' rests) → the offset
is taken off the current of every test recording before anything else is found or fitted
(a 100 mA offset on an 8 Ah cell otherwise reads every rest as current and no pulse is
found) → Rb, Rp,t, Cp from the pulse tests → Rp,c from the constant-current runs (Eq. 3)
→ the wp law's rise polynomial from the same runs → open-loop voltage errors of the result
on every test.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from bms_node.estimation import ohmic
from bms_node.identification import ocv as ocv_mod
from bms_node.identification import pulse as pulse_mod
from bms_node.identification import rpc as rpc_mod
from bms_node.identification import wp_fit
from bms_node.identification.segments import (
    Detection,
    IdentificationError,
    constant_current_runs,
    find_runs,
    low_rate_runs,
    pulses,
    soc_series,
)
from bms_node.model import simulate_voltage_given_soc
from bms_node.model.params import CellParams, Limits, WpLaw
from bms_node.recording import Recording

DEFAULT_SOC_AXIS = np.round(np.linspace(0.0, 1.0, 41), 6)


@dataclass(frozen=True)
class Options:
    """Identification settings (SI units; C-rates where named)."""

    name: str = "identified-cell"
    source: str = "bms-node identify"
    capacity_ah: float | None = None      # None: from the low-rate run
    soc0: float | None = None             # None: each file's soc_true column
    correct_offset: bool = True           # subtract the low-rate run's current offset
    coulombic_efficiency: float = 1.0
    soc_axis: np.ndarray = field(default_factory=lambda: DEFAULT_SOC_AXIS.copy())
    pre_s: float = 5.0                    # pulse window before the pulse
    relax_s: float = 300.0                # pulse window after the pulse (to the next step)
    soc_group_gap: float = 0.03
    settle_s: float = 900.0               # Eq. 3 skips this much of each CC run
    rpc_soc_halfwidth: float = 0.0125
    wp_pre_s: float = 300.0
    wp_score_s: float = 1200.0            # the wp fit scores this much of each CC run
    voltage_min_v: float = 2.5
    voltage_max_v: float = 3.65
    current_min_c: float = -4.0
    current_max_c: float = 2.0
    detection: Detection = field(default_factory=Detection)


@dataclass(frozen=True)
class VoltageFit:
    """Open-loop voltage errors (V) of the identified model on one recording."""

    source: str
    kind: str
    samples: int
    rmse_dpr_v: float
    max_dpr_v: float
    rmse_thevenin_v: float
    max_thevenin_v: float


@dataclass(frozen=True)
class Identification:
    """The identified cell and everything needed to judge it."""

    cell: CellParams
    capacity_ah: float
    capacity_measured_ah: float | None
    current_offset_a: float | None
    ocv: ocv_mod.OcvCurve
    pulse_fits: list[pulse_mod.PulseFit]
    single_fits: list[pulse_mod.PulseFit]
    rpc_rows: list[rpc_mod.RpcRow]
    run_rates: list[wp_fit.RunRate]
    errors: list[VoltageFit]
    pulse_windows: list[pulse_mod.PulseWindow] = field(repr=False)
    step_count: int = 0  # current steps behind cell.rb_step_ratio (0: none, ratio 1)


def _longest(runs, sign):
    chosen = [r for r in runs if np.sign(r.current_a) == sign]
    return max(chosen, key=lambda r: r.duration_s) if chosen else None


def _capacity(ocv_recs: list[Recording], options: Options) -> tuple[float, float | None,
                                                                   float | None]:
    measured = offset = None
    for rec in ocv_recs:
        runs = find_runs(rec, options.detection)
        picked = [r for r in (_longest(runs, -1), _longest(runs, 1)) if r is not None]
        if picked:
            measured, offset = ocv_mod.capacity_from_low_rate(
                np.asarray(rec.time_s), np.asarray(rec.current_a), picked, rec.source)
            break
    if options.capacity_ah is not None:
        return options.capacity_ah, measured, offset
    if measured is None:
        raise IdentificationError("no capacity: give --capacity-ah or a low-rate OCV run "
                                  "(a full discharge and charge)")
    return measured, measured, offset


REST_SEARCH_C = 0.05  # without a low-rate run, rests are looked for below this |I|


def _rest_offset(pulse_recs: list[Recording], capacity_ah: float, d: Detection
                 ) -> float | None:
    """Current-sensor offset (A) as the duration-weighted median current of the pulse tests'
    rests (runs of |I| < ``REST_SEARCH_C``·C lasting at least ``pulse_rest_before_s``);
    None if there are none. A rest is a rest: whatever the sensor reads there is offset."""
    levels, weights = [], []
    for rec in pulse_recs:
        for run in find_runs(rec, d):
            if (abs(run.current_a) < REST_SEARCH_C * capacity_ah
                    and run.duration_s >= d.pulse_rest_before_s):
                levels.append(run.current_a)
                weights.append(run.duration_s)
    if not levels:
        return None
    order = np.argsort(levels)
    cumulative = np.cumsum(np.asarray(weights)[order])
    return float(np.asarray(levels)[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def identify(pulse_recs: list[Recording], cc_recs: list[Recording],
             ocv_recs: list[Recording], options: Options | None = None,
             check_recs: list[Recording] = (), report: bool = True) -> Identification:
    """Identify a cell from pulse tests, constant-current runs and a low-rate OCV run.

    ``check_recs`` are extra recordings (e.g. a drive profile) on which only the open-loop
    voltage errors are reported, driven with their ``soc_true`` column where they have one
    (else SOC counted from ``options.soc0``). ``report=False`` skips the open-loop errors on the
    pulse and constant-current tests (the slow part); the low-rate run is never simulated
    (its fit quality is the spread of its two branches, not a dynamic test).
    """
    o = options or Options()
    if not pulse_recs:
        raise IdentificationError("identification needs at least one pulse-test recording")
    if not cc_recs:
        raise IdentificationError("identification needs at least one constant-current run")
    capacity, measured, offset = _capacity(ocv_recs, o)
    d = o.detection
    if offset is None and o.correct_offset:  # no low-rate run: the level of the rests
        offset = _rest_offset(pulse_recs, capacity, d)
    correction = offset if (o.correct_offset and offset is not None) else 0.0
    if correction:
        pulse_recs, cc_recs, ocv_recs = ([replace(r, current_a=np.asarray(r.current_a)
                                                  - correction) for r in recs]
                                         for recs in (pulse_recs, cc_recs, ocv_recs))
    soc = {id(r): soc_series(r, capacity, o.soc0, o.coulombic_efficiency)
           for r in (*pulse_recs, *cc_recs, *ocv_recs)}
    soc.update({id(r): soc_series(r, capacity, None if r.soc_true is not None else o.soc0,
                                  o.coulombic_efficiency) for r in check_recs})
    runs = {id(r): find_runs(r, d) for r in (*pulse_recs, *cc_recs, *ocv_recs)}

    # OCV
    curve = None
    for rec in ocv_recs:
        low = low_rate_runs(runs[id(rec)], capacity, d)
        if low:
            curve = ocv_mod.ocv_from_low_rate(np.asarray(rec.time_s),
                                              np.asarray(rec.current_a),
                                              np.asarray(rec.voltage_v), low, rec.source)
            break
    if curve is None:
        points_soc, points_v = [], []
        for rec in pulse_recs:
            for run in runs[id(rec)]:
                if run.is_rest(d.rest_c * capacity) and run.duration_s >= 1200:
                    points_soc.append(soc[id(rec)][run.stop - 1])
                    points_v.append(rec.voltage_v[run.stop - 1])
        curve = ocv_mod.ocv_from_rests(
            np.array(points_soc), np.array(points_v),
            f"pulse tests (no low-rate run; rests of |I| < {d.rest_c * capacity * 1e3:.0f} mA "
            "and >= 1200 s; a larger current-sensor offset hides the rests)")

    # Pulses → Rb, Rp,t, Cp
    all_windows: list[pulse_mod.PulseWindow] = []
    for rec in pulse_recs:
        pairs = pulses(runs[id(rec)], capacity, d)
        all_windows += pulse_mod.windows(np.asarray(rec.time_s), np.asarray(rec.current_a),
                                         np.asarray(rec.voltage_v), soc[id(rec)], pairs,
                                         o.pre_s, o.relax_s)
    if not all_windows:
        raise IdentificationError(
            "no pulses found in the pulse-test recordings (a pulse is "
            f"{d.pulse_min_s:g}–{d.pulse_max_s:g} s of current between rests of |I| < "
            f"{d.rest_c * capacity * 1e3:.0f} mA; a larger current-sensor offset hides the "
            "rests: give a low-rate OCV run (--ocv) so that it is measured and removed)")
    groups = pulse_mod.group_by_soc(all_windows, o.soc_group_gap)
    fits = [pulse_mod.fit_group(g, curve) for g in groups]
    singles = [pulse_mod.fit_group([w], curve) for w in all_windows]
    fit_soc = np.array([f.soc for f in fits])
    axis = np.asarray(o.soc_axis, float)

    def table(values: list[float]) -> np.ndarray:
        return np.interp(axis, fit_soc, values)

    rb_tab = table([f.rb_ohm for f in fits])
    rpt_tab = table([f.rpt_ohm for f in fits])
    cp_tab = table([f.cp_f for f in fits])

    def rb_of(s: np.ndarray) -> np.ndarray:
        return np.interp(s, axis, rb_tab)

    def cp_of(s: np.ndarray) -> np.ndarray:
        return np.interp(s, axis, cp_tab)

    # the pulse tests' own one-sample step ratio: what online ohmic tracking compares to
    try:
        step, step_count = ohmic.step_ratio(((r.current_a, r.voltage_v, rb_of(soc[id(r)]))
                                             for r in pulse_recs), ohmic.OhmicSettings().min_step_v)
    except ValueError:  # no sharp step (a slew-limited tester): nothing to compare against
        step, step_count = 1.0, 0

    # CC runs → Rp,c (Eq. 3)
    rows, cc_list = [], []
    for rec in cc_recs:
        time = np.asarray(rec.time_s)
        settle = round(o.settle_s / float(np.median(np.diff(time))))
        for run in constant_current_runs(runs[id(rec)], capacity, d):
            s, values = rpc_mod.eq3_values(time, soc[id(rec)], np.asarray(rec.voltage_v),
                                           np.asarray(rec.current_a), run, curve, rb_of,
                                           cp_of, settle)
            if len(s) == 0:
                continue
            rows.append(rpc_mod.table_row(s, values, axis, run.current_a,
                                          o.rpc_soc_halfwidth, rec.source, rpt_tab))
            cc_list.append((rec, run))
    if not rows:
        raise IdentificationError(
            f"no constant-current runs (>= {d.cc_min_c:g}C for >= {d.cc_min_s:g} s, longer "
            f"than --settle-s {o.settle_s:g} s) in the constant-current recordings")
    rows = rpc_mod.merge_rows(rows, capacity)
    currents = np.array([r.current_a for r in rows])
    if not (np.any(currents < 0) and np.any(currents > 0)):
        raise IdentificationError("Rp,c needs constant-current runs in both directions "
                                  f"(found currents {np.round(currents, 2).tolist()} A)")

    limits = Limits(o.voltage_min_v, o.voltage_max_v, o.current_min_c * capacity,
                    o.current_max_c * capacity)
    cell = CellParams(o.name, o.source, capacity, o.coulombic_efficiency, limits, axis,
                      curve(axis), rb_tab, rpt_tab, cp_tab, currents,
                      np.array([r.rpc_ohm for r in rows]), WpLaw())

    # wp law rise polynomial
    rates = [wp_fit.fit_run(cell, np.asarray(rec.time_s), np.asarray(rec.current_a),
                            soc[id(rec)], np.asarray(rec.voltage_v), run, o.wp_pre_s,
                            o.wp_score_s)
             for rec, run in cc_list]
    poly = wp_fit.fit_poly(rates, capacity)
    cell = CellParams(o.name, o.source, capacity, o.coulombic_efficiency, limits, axis,
                      cell.ocv_v, rb_tab, rpt_tab, cp_tab, currents, cell.rpc_ohm,
                      WpLaw(rise_poly=poly), round(step, 4))

    errors = [open_loop_error(cell, rec, soc[id(rec)], kind)
              for kind, recs in ((("pulse", pulse_recs), ("cc", cc_recs)) if report else ())
              + (("check", check_recs),)
              for rec in recs]
    return Identification(cell, capacity, measured, offset, curve, fits, singles, rows, rates,
                          errors, all_windows, step_count)


def open_loop_error(cell: CellParams, rec: Recording, soc: np.ndarray, kind: str
                    ) -> VoltageFit:
    """Open-loop DPR and Thevenin voltage errors over a whole recording with a given SOC."""
    out = []
    for model in ("dpr", "thevenin"):
        sim = simulate_voltage_given_soc(cell, rec.time_s, rec.current_a, soc, model)
        err = sim.voltage_v - rec.voltage_v
        out += [float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err)))]
    return VoltageFit(rec.source, kind, len(rec), *out)
