"""Identification end to end: test recordings → :class:`CellParams` and fit quality.

Order (each step uses the ones before): capacity, current-sensor offset and OCV branches
from the low-rate runs (one file or several; both branches or one; without two, the offset
is the level of the tests' rests) → the offset is taken off the current of every test
recording before anything else is found or fitted (a 100 mA offset on an 8 Ah cell
otherwise reads every rest as current and no pulse is found) → Rb, Rp,t, Cp from the pulse
tests → with drive recordings, Rb, Rp,t, Cp refitted to them where they reach in SOC
(:mod:`.drive`; with one OCV branch also the hysteresis half-gap, else that comes from the
two branches or the pulse tests' rests) → the OCV midline → Rp,c from the constant-current
runs (Eq. 3) → the wp law's rise polynomial from the same runs → Rp,c scaled to the drives
where their wp makes it matter → open-loop voltage errors of the result on every test.
Whatever the data cannot give is said in :attr:`Identification.notes` and falls back
(Rp,c = Rp,t, the paper's wp law), never to zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import cast

import numpy as np

from bms_node.estimation import ohmic
from bms_node.identification import drive as drive_mod
from bms_node.identification import hysteresis, wp_fit
from bms_node.identification import model_error as error_mod
from bms_node.identification import ocv as ocv_mod
from bms_node.identification import pulse as pulse_mod
from bms_node.identification import rpc as rpc_mod
from bms_node.identification import slow as slow_mod
from bms_node.identification.segments import (
    Detection,
    IdentificationError,
    Run,
    constant_current_runs,
    find_runs,
    pulses,
    soc_series,
)
from bms_node.model import lookup, simulate_voltage_given_soc, slow, wp_series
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
    rmse_dpr_midline_v: float  # DPR on the OCV midline alone (no hysteresis side)
    rmse_dpr_inner_v: float  # DPR, samples at SOC 0.05-0.95 only (NaN: none)
    rmse_thevenin_inner_v: float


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
    half_gap_how: str = ""  # how cell.ocv_hysteresis_v was found
    drive_fit: drive_mod.DriveFit | None = None
    drive_wp_max: float = 0.0  # the largest wp the fitted law gives on the drives
    notes: tuple[str, ...] = ()  # fallbacks taken, runs skipped
    offset_how: str = ""  # where current_offset_a was measured


REST_SEARCH_C = 0.05  # without a low-rate run, rests are looked for below this |I|
WP_IDENTIFIABLE = 0.1  # Rp,c is fitted to a drive only where its wp reaches this
INNER_SOC = (0.05, 0.95)  # the SOC range the drive fit scores (the OCV ends are steep)


def _rest_offset(recs: list[Recording], capacity_ah: float, d: Detection) -> float | None:
    """Current-sensor offset (A) as the duration-weighted median current of the rests in
    ``recs`` (runs of |I| < ``REST_SEARCH_C``·C lasting at least ``pulse_rest_before_s``);
    None if there are none. A rest is a rest: whatever the sensor reads there is offset."""
    levels, weights = [], []
    for rec in recs:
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


def _names(recs: list[Recording]) -> str:
    return ", ".join(r.source for r in recs)


def _rested_points(recs: list[Recording], runs: dict, soc: dict, rest_a: float,
                   capacity_ah: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(SOC, V, hysteresis side) at the end of every rest of >= 1200 s in ``recs``."""
    points = []
    for rec in recs:
        sides = hysteresis.side(rec.time_s, rec.current_a, capacity_ah)
        for run in runs[id(rec)]:
            if run.is_rest(rest_a) and run.duration_s >= 1200:
                k = run.stop - 1
                points.append((soc[id(rec)][k], rec.voltage_v[k], sides[k]))
    table = np.array(points, dtype=float).reshape(-1, 3)
    return table[:, 0], table[:, 1], table[:, 2]


def _start_tables(drive: list[drive_mod.DriveData], axis: np.ndarray, capacity_ah: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start values for the drive fit without pulse tests: Rb from the drive's current
    steps, Rp,t = Rb/2, τ = 60 s (the fit moves them)."""
    rb = drive_mod.rb_from_steps(drive, capacity_ah)
    return (np.full(len(axis), rb), np.full(len(axis), 0.5 * rb),
            np.full(len(axis), 60.0 / (0.5 * rb)))


def _final_half_gap(cell: CellParams, model: ocv_mod.OcvModel, half_gap: float,
                    provisional_r: np.ndarray) -> tuple[float, ocv_mod.OcvCurve]:
    """The half-gap (V) and OCV curve with each branch's resistance as the model has it at
    the branch current once Rp,c is known: Rb + Rp,c(I) (on a run of hours wp is 1), + the
    slow branch's r where the cell has one (settled over hours too).

    Two branches: half their difference less that drop. One branch: the half-gap found
    with ``provisional_r`` (Rb + Rp,t) is moved so that the OCV on the other side (what was
    measured there) stays: h' = h − |I|·ΔR/2 (median over ``HALF_GAP_SOC``, >= 0); that
    moves the one-branch midline by |I|·ΔR/2 after Eq. 3 has used it (0.05 A·10 mΩ/2 =
    0.25 mV on the real cell: not iterated)."""
    fine = ocv_mod.FINE_SOC
    slow_r = cell.slow_branch.r_ohm if cell.slow_branch is not None else 0.0
    resistance = {s: lookup.rb(cell, fine) + lookup.rpc(cell, fine, b.current_a) + slow_r
                  for s, b in model.branches.items()}
    if len(model.branches) == 2:
        return (model.half_gap_from_branches(resistance),
                model.curve(resistance[1], 0.0))
    sign = model.one_branch
    inner = (fine >= ocv_mod.HALF_GAP_SOC[0]) & (fine <= ocv_mod.HALF_GAP_SOC[1])
    shift = abs(model.branches[sign].current_a) * float(
        np.median((resistance[sign] - provisional_r)[inner])) / 2.0
    half_gap = max(0.0, half_gap - shift)
    return half_gap, model.curve(resistance[sign], half_gap)


def _rpc_rows(cc_recs: list[Recording], runs: dict, soc: dict, curve: ocv_mod.OcvCurve,
              rb_tab: np.ndarray, cp_tab: np.ndarray, rpt_tab: np.ndarray,
              capacity_ah: float, o: Options, fallback: bool, notes: list[str]
              ) -> tuple[list[rpc_mod.RpcRow], list[tuple[Recording, Run]]]:
    """Rp,c rows (Eq. 3) from the constant-current runs, and the runs used. A run whose
    values give no positive Rp,c is skipped (noted); with ``fallback`` (a drive was given)
    a direction without any run gets Rp,c = Rp,t at 1C (noted), else that is an error."""
    d = o.detection
    axis = np.asarray(o.soc_axis, float)

    def rb_of(s: np.ndarray) -> np.ndarray:
        return np.interp(s, axis, rb_tab)

    def cp_of(s: np.ndarray) -> np.ndarray:
        return np.interp(s, axis, cp_tab)

    rows, used = [], []
    for rec in cc_recs:
        time = np.asarray(rec.time_s)
        settle = round(o.settle_s / float(np.median(np.diff(time))))
        for run in constant_current_runs(runs[id(rec)], capacity_ah, d):
            s, values = rpc_mod.eq3_values(time, soc[id(rec)], np.asarray(rec.voltage_v),
                                           np.asarray(rec.current_a), run, curve, rb_of,
                                           cp_of, settle)
            if len(s) == 0:
                continue
            try:
                rows.append(rpc_mod.table_row(s, values, axis, run.current_a,
                                              o.rpc_soc_halfwidth, rec.source, rpt_tab))
            except IdentificationError as exc:
                notes.append(f"skipped: {exc}")
                continue
            used.append((rec, run))
    if not rows and not fallback:
        raise IdentificationError(
            f"{_names(cc_recs)}: no constant-current runs (>= {d.cc_min_c:g}C for >= "
            f"{d.cc_min_s:g} s, longer than --settle-s {o.settle_s:g} s)")
    rows = rpc_mod.merge_rows(rows, capacity_ah) if rows else []
    for sign in (-1, 1):
        if not any(np.sign(r.current_a) == sign for r in rows):
            if not fallback:
                raise IdentificationError(
                    f"{_names(cc_recs)}: Rp,c needs constant-current runs in both directions "
                    f"(found currents {np.round([r.current_a for r in rows], 2).tolist()} A)")
            rows.append(rpc_mod.RpcRow(sign * capacity_ah, rpt_tab.copy(),
                                       np.zeros(len(axis), bool)))
            notes.append(f"no {'charge' if sign > 0 else 'discharge'} constant-current run: "
                         f"Rp,c at {sign:+d}C = Rp,t (not identified)")
    return sorted(rows, key=lambda r: r.current_a), used


def identify(pulse_recs: list[Recording], cc_recs: list[Recording],
             ocv_recs: list[Recording], options: Options | None = None,
             check_recs: Sequence[Recording] = (), report: bool = True,
             drive_recs: Sequence[Recording] = (), model_error: bool = True
             ) -> Identification:
    """Identify a cell from pulse tests and/or drive recordings, constant-current runs and
    low-rate OCV branches (see the module docstring).

    ``check_recs`` are extra recordings on which only the open-loop voltage errors are
    reported; they and ``drive_recs`` are driven with their ``soc_true`` column where they
    have one (else SOC counted from ``options.soc0``). ``report=False`` skips the open-loop
    errors on the pulse and constant-current tests (the slow part); the low-rate run is
    never simulated (its fit quality is the spread of its two branches, not a dynamic test).
    With ``model_error`` the cell's voltage error is measured out of sample
    (:func:`_model_error`) and written into it.
    """
    o = options or Options()
    pulse_recs, cc_recs, ocv_recs = list(pulse_recs), list(cc_recs), list(ocv_recs)
    drive_recs, check_recs = list(drive_recs), list(check_recs)
    given = {"pulse": list(pulse_recs), "cc": list(cc_recs), "ocv": list(ocv_recs),
             "drive": list(drive_recs)}
    if not pulse_recs and not drive_recs:
        raise IdentificationError("identification needs pulse tests (--pulse) or a drive "
                                  "recording (--drive)")
    if not cc_recs and not drive_recs:
        raise IdentificationError(f"{_names(pulse_recs)}: identification needs at least one "
                                  "constant-current run (--cc) or a drive recording (--drive)")
    d = o.detection
    notes: list[str] = []

    # capacity and current offset from the low-rate branches (before any correction)
    found = ocv_mod.branch_runs(ocv_recs, o.capacity_ah, d)
    ocv_mod.require_branches(ocv_recs, found)
    measured = offset = None
    if found:
        measured, offset = ocv_mod.capacity_from_branches(
            {sign: ocv_mod.make_branch(rec, run) for sign, (rec, run) in found.items()})
    capacity = o.capacity_ah if o.capacity_ah is not None else measured
    if capacity is None:
        raise IdentificationError(f"{_names([*pulse_recs, *drive_recs])}: no capacity: give "
                                  "--capacity-ah or a low-rate OCV branch (--ocv)")
    offset_how = "charge Ah − discharge Ah over both branches' time"
    if offset is None and o.correct_offset:  # no two branches: the level of the rests
        offset = _rest_offset([*pulse_recs, *drive_recs, *cc_recs], capacity, d)
        offset_how = ("the level of the tests' rests; "
                      + ("one low-rate branch" if found else "no low-rate run"))
    correction = offset if (o.correct_offset and offset is not None) else 0.0
    if correction:
        pulse_recs, cc_recs, ocv_recs, drive_recs = (
            [replace(r, current_a=np.asarray(r.current_a) - correction) for r in recs]
            for recs in (pulse_recs, cc_recs, ocv_recs, drive_recs))
    soc = {id(r): soc_series(r, capacity, o.soc0, o.coulombic_efficiency)
           for r in (*pulse_recs, *cc_recs, *ocv_recs)}
    soc.update({id(r): soc_series(r, capacity, None if r.soc_true is not None else o.soc0,
                                  o.coulombic_efficiency) for r in (*drive_recs, *check_recs)})
    runs = {id(r): find_runs(r, d) for r in (*pulse_recs, *cc_recs, *ocv_recs)}
    axis = np.asarray(o.soc_axis, float)

    # OCV: the branches (or the pulse tests' long rests)
    branches = {sign: ocv_mod.make_branch(rec, run)
                for sign, (rec, run) in ocv_mod.branch_runs(ocv_recs, capacity, d).items()}
    rest_a = d.rest_c * capacity
    if branches:
        model = ocv_mod.OcvModel(branches)
    elif pulse_recs:
        points_soc, points_v, _ = _rested_points(pulse_recs, runs, soc, rest_a, capacity)
        model = ocv_mod.OcvModel({}, ocv_mod.ocv_from_rests(
            points_soc, points_v,
            f"{_names(pulse_recs)} (no low-rate run; rests of |I| < {rest_a * 1e3:.0f} mA and "
            ">= 1200 s; a larger current-sensor offset hides the rests)"))
    else:
        raise IdentificationError(f"{_names(drive_recs)}: no OCV: give a low-rate OCV branch "
                                  "(--ocv) or pulse tests with long rests (--pulse)")
    curve = model.curve(0.0, 0.0)  # provisional (one branch: not yet the midline)

    # Pulses → Rb, Rp,t, Cp
    all_windows: list[pulse_mod.PulseWindow] = []
    for rec in pulse_recs:
        pairs = pulses(runs[id(rec)], capacity, d)
        all_windows += pulse_mod.windows(np.asarray(rec.time_s), np.asarray(rec.current_a),
                                         np.asarray(rec.voltage_v), soc[id(rec)], pairs,
                                         o.pre_s, o.relax_s)
    if pulse_recs and not all_windows:
        raise IdentificationError(
            f"{_names(pulse_recs)}: no pulses found (a pulse is "
            f"{d.pulse_min_s:g}–{d.pulse_max_s:g} s of current between rests of |I| < "
            f"{rest_a * 1e3:.0f} mA; a larger current-sensor offset hides the "
            "rests: give a low-rate OCV run (--ocv) so that it is measured and removed)")
    groups = pulse_mod.group_by_soc(all_windows, o.soc_group_gap)
    fits, dropped = [], []
    for group in groups:  # a point whose fit is unphysical is left to its neighbours
        try:
            fits.append(pulse_mod.fit_group(group, curve))
        except IdentificationError as exc:
            dropped.append(str(exc))
    if groups and not fits:
        raise IdentificationError(f"{_names(pulse_recs)}: {dropped[0]}")
    notes += [f"{_names(pulse_recs)}: {why}: SOC point left out (the tables interpolate "
              "its neighbours; on a steep OCV end the OCV change during the pulse can "
              "outweigh a small Rp,t)" for why in dropped]
    singles = []
    for window in all_windows:  # each pulse alone: shown in the report where it fits
        try:
            singles.append(pulse_mod.fit_group([window], curve))
        except IdentificationError:
            continue
    fit_soc = np.array([f.soc for f in fits])

    def table(values: list[float]) -> np.ndarray:
        return np.interp(axis, fit_soc, values)

    drive = [drive_mod.DriveData(np.asarray(r.time_s), np.asarray(r.current_a),
                                 np.asarray(r.voltage_v), soc[id(r)],
                                 hysteresis.side(r.time_s, r.current_a, capacity),
                                 np.zeros(len(r)),  # Rp,c = Rp,t below: wp does not matter yet
                                 r.source) for r in drive_recs]
    if fits:
        rb_tab, rpt_tab, cp_tab = (table([getattr(f, k) for f in fits])
                                   for k in ("rb_ohm", "rpt_ohm", "cp_f"))
    else:
        rb_tab, rpt_tab, cp_tab = _start_tables(drive, axis, capacity)

    def low_rate_r(rb: np.ndarray, rpt: np.ndarray) -> np.ndarray:
        """The branches' resistance before Rp,c is known, Rb + Rp,t on FINE_SOC (Ω)."""
        return np.interp(ocv_mod.FINE_SOC, axis, rb + rpt)

    half_gap = (model.half_gap_from_branches({s: low_rate_r(rb_tab, rpt_tab) for s in branches})
                if len(branches) == 2 else 0.0)
    limits = Limits(o.voltage_min_v, o.voltage_max_v, o.current_min_c * capacity,
                    o.current_max_c * capacity)
    placeholder_rows = np.array([rpt_tab, rpt_tab])  # Rp,c = Rp,t until the CC runs say
    base = CellParams(o.name, o.source, capacity, o.coulombic_efficiency, limits, axis,
                      curve(axis), rb_tab, rpt_tab, cp_tab, np.array([-capacity, capacity]),
                      placeholder_rows, WpLaw(), ocv_hysteresis_v=half_gap)

    # Drive → Rb, Rp,t, Cp (and the half-gap with one branch)
    drive_fit = None
    half_gap_how = "not measured (no low-rate branch): 0"  # two branches: set below
    if drive:
        sign = model.one_branch
        fit_gap = bool(sign) and any(np.any(dd.side == -sign) for dd in drive)
        drive_fit = drive_mod.fit_drive(base, model, drive, fit_gap)
        # the drive's tables where it reaches; beyond, the pulse tests' (if any)
        reach = ((axis >= drive_fit.knots[0]) & (axis <= drive_fit.knots[-1])) | (not fits)
        rb_tab, rpt_tab, cp_tab = (np.where(reach, np.interp(axis, drive_fit.knots, v), old)
                                   for v, old in ((drive_fit.rb_ohm, rb_tab),
                                                  (drive_fit.rpt_ohm, rpt_tab),
                                                  (drive_fit.cp_f, cp_tab)))
        if fit_gap:
            half_gap = drive_fit.half_gap_v
            half_gap_how = ("fitted to the drive recordings (their samples on the side "
                            "opposite the branch)")
        elif sign:
            half_gap_how = "not identifiable: no drive sample on the other side; 0"
    elif model.one_branch:
        sign = model.one_branch
        points_soc, points_v, sides = _rested_points(pulse_recs, runs, soc, rest_a, capacity)
        branch_v = np.interp(points_soc, ocv_mod.FINE_SOC,
                             branches[sign].voltage_v - model.drop_v(
                                 sign, low_rate_r(rb_tab, rpt_tab)))
        estimate = hysteresis.half_gap_from_points(branch_v, sign, points_v, sides)
        half_gap = estimate or 0.0
        half_gap_how = ("from the pulse tests' long rests on the other side (median)"
                        if estimate is not None else
                        "not identifiable: no long rest on the other side of the branch; 0")
    curve = model.curve(low_rate_r(rb_tab, rpt_tab), half_gap)

    # the tests' own one-sample step ratio: what online ohmic tracking compares to
    step_recs = pulse_recs or drive_recs
    try:
        step, step_count = ohmic.step_ratio(((r.current_a, r.voltage_v,
                                              np.interp(soc[id(r)], axis, rb_tab))
                                             for r in step_recs), ohmic.OhmicSettings().min_step_v)
    except ValueError:  # no sharp step (a slew-limited tester): nothing to compare against
        step, step_count = 1.0, 0

    # long rests → the slow branch, then kept out of the CC runs' Rp,c and wp fits
    provisional = replace(base, ocv_v=curve(axis), rb_ohm=rb_tab, rpt_ohm=rpt_tab, cp_f=cp_tab,
                          rpc_ohm=np.array([rpt_tab, rpt_tab]), ocv_hysteresis_v=half_gap)
    rested = (*pulse_recs, *cc_recs)
    slow_fit = slow_mod.fit(provisional, rested, [soc[id(r)] for r in rested], rest_a)
    notes.append(slow_fit.note)
    branch = slow_fit.branch
    cc_fitted = cc_recs
    if branch is not None:
        cc_fitted = [replace(r, voltage_v=np.asarray(r.voltage_v)
                             - slow.voltage(branch, r.time_s, r.current_a)) for r in cc_recs]
        for new, old in zip(cc_fitted, cc_recs, strict=True):
            runs[id(new)], soc[id(new)] = runs[id(old)], soc[id(old)]

    # CC runs → Rp,c (Eq. 3)
    rows, cc_list = _rpc_rows(cc_fitted, runs, soc, curve, rb_tab, cp_tab, rpt_tab, capacity,
                              o, bool(drive), notes)
    currents = np.array([r.current_a for r in rows])

    cell = CellParams(o.name, o.source, capacity, o.coulombic_efficiency, limits, axis,
                      curve(axis), rb_tab, rpt_tab, cp_tab, currents,
                      np.array([r.rpc_ohm for r in rows]), WpLaw(), slow_branch=branch)
    if branches:  # the half-gap with the branches' model resistance Rb + Rp,c(I_branch) (+ slow r)
        half_gap, curve = _final_half_gap(cell, model, half_gap, low_rate_r(rb_tab, rpt_tab))
        cell = replace(cell, ocv_v=curve(axis))
        if len(branches) == 2:
            drop = "Rb + Rp,c + the slow branch's r" if branch is not None else "Rb + Rp,c"
            half_gap_how = f"half the branch difference less the branches' I·({drop}) drop"
            inner = ((ocv_mod.HALF_GAP_SOC[0] <= ocv_mod.FINE_SOC)
                     & (ocv_mod.HALF_GAP_SOC[1] >= ocv_mod.FINE_SOC))
            raw = float(np.median(model.raw_half_gap_v()[inner]))
            half_gap_how += (f"; half the difference alone {raw * 1e3:.1f} mV (medians "
                             f"over SOC {ocv_mod.HALF_GAP_SOC[0]:g}–"
                             f"{ocv_mod.HALF_GAP_SOC[1]:g}; not below 0)")

    # wp law rise polynomial
    rates: list[wp_fit.RunRate] = []
    try:
        unslowed = replace(cell, slow_branch=None)  # the runs have it taken off already
        for rec, run in cc_list:
            rates.append(wp_fit.fit_run(unslowed, np.asarray(rec.time_s),
                                        np.asarray(rec.current_a), soc[id(rec)],
                                        np.asarray(rec.voltage_v), run, o.wp_pre_s,
                                        o.wp_score_s))
        law = WpLaw(rise_poly=wp_fit.fit_poly(rates, capacity,
                                              (o.current_min_c, o.current_max_c)))
    except IdentificationError as exc:
        if not drive and branch is None:
            raise IdentificationError(f"{_names(cc_recs)}: {exc}") from None
        law = WpLaw()
        held = ("; the slow branch holds the runs' slow polarization, Rp,c what is left"
                if branch is not None else "")
        notes.append(f"wp rise law: the paper's ({exc}{held})")
    cell = CellParams(o.name, o.source, capacity, o.coulombic_efficiency, limits, axis,
                      cell.ocv_v, rb_tab, rpt_tab, cp_tab, currents, cell.rpc_ohm,
                      law, round(step, 4), round(half_gap, 6), branch)

    # Rp,c and the wp rise rate against the drive, where the drive's wp makes them matter
    drive_wp_max = 0.0
    if drive:
        drive = [replace(dd, wp=wp_series(cell, dd.time_s, dd.current_a)) for dd in drive]
        drive_wp_max = max(float(np.max(dd.wp)) for dd in drive)
        rpc_scale, rise_scale = (drive_mod.fit_law_scales(cell, drive)
                                 if drive_wp_max >= WP_IDENTIFIABLE else (None, None))
        why = (f"a 20 % change moves the error by < {drive_mod.MIN_EFFECT_V * 1e3:g} mV"
               if drive_wp_max >= WP_IDENTIFIABLE else f"wp < {WP_IDENTIFIABLE:g}")
        where = f"wp reaches {drive_wp_max:.2f} on the drives under the law"
        if rpc_scale is None:
            notes.append(f"drive: Rp,c not identifiable from the drive ({where}; {why}); "
                         + ("from the constant-current runs" if cc_list else "= Rp,t"))
        else:
            cell = replace(cell, rpc_ohm=cell.rpc_ohm * rpc_scale)
            notes.append(f"drive: Rp,c rows scaled by {rpc_scale:.3f} to fit the drive "
                         f"({where}; Rb, Rp,t, Cp, OCV held)")
        if rise_scale is None:
            notes.append(f"drive: the wp rise rate is not identifiable from the drive "
                         f"({where}; {why})")
        else:
            law = replace(cell.wp_law, rise_poly=cast(tuple[float, float, float],  # same length
                                                      tuple(rise_scale * c
                                                            for c in cell.wp_law.rise_poly)))
            cell = replace(cell, wp_law=law)
            notes.append(f"drive: wp rise rate scaled by {rise_scale:.3f} to fit the drive")

    errors = [open_loop_error(cell, rec, soc[id(rec)], kind, capacity)
              for kind, recs in ((("pulse", pulse_recs), ("cc", cc_recs)) if report else ())
              + (("drive", drive_recs), ("check", check_recs))
              for rec in recs]
    if model_error:
        corrected = {"pulse": pulse_recs, "cc": cc_recs, "drive": drive_recs}
        scored = _model_error_scores(cell, given, corrected, check_recs, soc, o)
        cell = replace(cell, model_error=error_mod.measure(scored, capacity))
    return Identification(cell, capacity, measured, offset, curve, fits, singles, rows, rates,
                          errors, all_windows, step_count, half_gap_how, drive_fit,
                          drive_wp_max, tuple(notes), offset_how)


def _model_error_scores(cell: CellParams, given: dict[str, list[Recording]],
                        corrected: dict[str, list[Recording]], check_recs: list[Recording],
                        soc: dict[int, np.ndarray], o: Options) -> list[error_mod.Scored]:
    """Every dynamic test scored out of sample where it can be: by the cell identified
    from the other tests (``given``, as passed in), if they still identify one; else in
    sample by ``cell``. The ``check_recs`` are scored by ``cell`` (out of sample: nothing
    was fitted to them). ``corrected`` are the tests with the current offset taken off,
    in the order of ``given``; ``soc`` their SOC series by ``id``."""
    scored = [error_mod.score(cell, rec, soc[id(rec)], "check", True) for rec in check_recs]
    for kind, recs in corrected.items():
        for k, rec in enumerate(recs):
            rest = {key: [r for j, r in enumerate(value) if not (key == kind and j == k)]
                    for key, value in given.items()}
            try:
                other = identify(rest["pulse"], rest["cc"], rest["ocv"], o, report=False,
                                 drive_recs=rest["drive"], model_error=False).cell
            except IdentificationError:
                scored.append(error_mod.score(cell, rec, soc[id(rec)], kind, False))
            else:
                scored.append(error_mod.score(other, rec, soc[id(rec)], kind, True))
    return scored


def open_loop_error(cell: CellParams, rec: Recording, soc: np.ndarray, kind: str,
                    capacity_ah: float | None = None) -> VoltageFit:
    """Open-loop DPR and Thevenin voltage errors over a whole recording with a given SOC.

    With ``capacity_ah`` the OCV is taken on the recording's hysteresis side (midline ±
    the cell's ``ocv_hysteresis_v``, :func:`.hysteresis.side`) as in the drive fit, and
    the DPR error on the midline alone (what the estimators use) is given too."""
    h = float(np.mean(cell.ocv_hysteresis_v))
    sides = (hysteresis.side(rec.time_s, rec.current_a, capacity_ah) if capacity_ah
             else np.zeros(len(rec)))
    inner = (soc >= INNER_SOC[0]) & (soc <= INNER_SOC[1])
    out, midline, inside = [], None, []
    for model in ("dpr", "thevenin"):
        sim = simulate_voltage_given_soc(cell, rec.time_s, rec.current_a, soc, model)
        err = sim.voltage_v + sides * h - rec.voltage_v
        out += [float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err)))]
        inside.append(float(np.sqrt(np.mean(err[inner] ** 2))) if inner.any() else np.nan)
        if midline is None:
            midline = float(np.sqrt(np.mean((sim.voltage_v - rec.voltage_v) ** 2)))
    assert midline is not None  # set on the first model
    rmse_dpr, max_dpr, rmse_thevenin, max_thevenin = out
    inner_dpr, inner_thevenin = inside
    return VoltageFit(rec.source, kind, len(rec), rmse_dpr, max_dpr, rmse_thevenin,
                      max_thevenin, midline, inner_dpr, inner_thevenin)
