"""Rb, Rp,t, Cp, the hysteresis half-gap, Rp,c and the wp rise rate fitted to drive
recordings (dynamic, e.g. DST or UDDS), each where the data can tell it.

Least squares on the open-loop voltage error of the estimator's own model
(:func:`bms_node.identification.openloop.dpr_voltage`, the same step as
:func:`bms_node.model.simulate_voltage_given_soc`, sub-steps included), SOC given per
sample, wp from the cell's Eq. 6 law::

    V[k] = Uocv_mid(SOC[k]) + side[k]·h + I[k]·Rb(SOC[k]) + Up[k],   Up(0) = U0 per file

``side`` is the recording's hysteresis side (:mod:`.hysteresis`). Rb, Rp,t and τ = Rp,t·Cp
are tables on SOC knots 0.1 apart over the SOC the drive covers (held at the end values
outside), fitted in log form (always positive); h and U0 in volts. With one OCV branch the
midline itself moves with h and the resistances (:meth:`.ocv.OcvModel.midline`).
Levenberg–Marquardt with forward-difference Jacobians, residuals weighted by √Δt (time,
not sample count, counts), a smoothness term on each table's log-steps between knots
(:data:`SMOOTH_V`: a one-RC model on a cell with several time constants otherwise buys
tiny gains with tables that jump from knot to knot), every parameter inside
:data:`BOUNDS`. A parameter whose 20 % change (5 mV for h, U0) moves the RMS
error by less than :data:`MIN_EFFECT_V` is not identifiable from the data and is kept at its
start value (reported). Samples outside ``soc_range`` are not scored (the steep OCV ends).
:func:`fit_law_scales` then fits one factor on the Rp,c rows and one on the wp rise rate,
every table held, where the drive's wp makes them matter. Sign: current positive = charge.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import cast

import numpy as np

from bms_node.identification.ocv import FINE_SOC, OcvCurve, OcvModel
from bms_node.identification.openloop import dpr_voltage
from bms_node.identification.segments import IdentificationError
from bms_node.model import wp_series
from bms_node.model.params import CellParams

#: A parameter must move the weighted RMS voltage error by at least this (V) to be fitted.
MIN_EFFECT_V = 1e-4
KNOT_SPACING = 0.1
SMOOTH_V = 2e-3  # a 10 % step between neighbouring knots costs as much as 0.2 mV RMS
MAX_STEP = 1.0  # largest change of one parameter per iteration (log: a factor e; V)
#: Box of each parameter block, in its own units (Ω, s, V, factor): a parameter the data
#: barely hold cannot run off to where the model step is unstable (τ >= 0.5 s at 1 s
#: sub-steps) or the numbers overflow.
BOUNDS = {"rb": (1e-6, 10.0), "rpt": (1e-6, 10.0), "tau": (0.5, 1e5),
          "half_gap": (0.0, 0.5), "up0": (-1.0, 1.0), "rpc_scale": (0.1, 10.0),
          "rise_scale": (0.1, 10.0)}
TAU_STARTS_S = (10.0, 60.0, 300.0)


@dataclass(frozen=True)
class DriveData:
    """One drive recording prepared for the fit: SOC, hysteresis side, wp per sample."""

    time_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    soc: np.ndarray
    side: np.ndarray
    wp: np.ndarray
    source: str


@dataclass(frozen=True)
class DriveFit:
    """Fitted tables at ``knots`` (Ω, Ω, F), half-gap h (V), initial Up per file (V), which
    parameters were fitted or kept (not identifiable), and the weighted RMS error (V)."""

    knots: np.ndarray
    rb_ohm: np.ndarray
    rpt_ohm: np.ndarray
    cp_f: np.ndarray
    half_gap_v: float
    up0_v: tuple[float, ...]
    fitted: tuple[str, ...]
    frozen: tuple[str, ...]
    rmse_v: float
    samples: int
    iterations: int


@dataclass(frozen=True)
class _Layout:
    """Where each named block sits in the parameter vector, and whether it is in log form."""

    blocks: tuple[tuple[str, int, bool], ...]

    def slices(self) -> dict[str, slice]:
        out, at = {}, 0
        for name, size, _ in self.blocks:
            out[name] = slice(at, at + size)
            at += size
        return out

    def size(self) -> int:
        return sum(size for _, size, _ in self.blocks)

    def names(self) -> list[str]:
        return [name if size == 1 else f"{name}[{k}]"
                for name, size, _ in self.blocks for k in range(size)]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of every parameter in the vector's units (log where log)."""
        lo, hi = [], []
        for name, size, log in self.blocks:
            low, high = (np.log(b) if log else b for b in BOUNDS[name])
            lo.append(np.full(size, low))
            hi.append(np.full(size, high))
        return np.concatenate(lo), np.concatenate(hi)

    def deltas(self) -> np.ndarray:
        return np.concatenate([np.full(size, 0.2 if log else 5e-3)
                               for _, size, log in self.blocks])


def rb_from_steps(data: list[DriveData], capacity_ah: float) -> float:
    """A start value for Rb (Ω): the median of ΔU/ΔI over one-sample current steps of at
    least 0.2C (includes a little polarization)."""
    steps: list[np.ndarray] = []
    for d in data:
        di, dv = np.diff(d.current_a), np.diff(d.voltage_v)
        big = np.abs(di) >= 0.2 * capacity_ah
        steps.append(dv[big] / di[big])
    ratios = np.concatenate(steps) if steps else np.empty(0)
    ratios = ratios[ratios > 0]
    if not ratios.size:
        raise IdentificationError(
            f"{', '.join(d.source for d in data)}: no current step of >= 0.2C with a "
            "positive voltage step to start the resistance fit from")
    return float(np.median(ratios))


class _Problem:
    """The residual of the drive fit for a parameter vector."""

    def __init__(self, base: CellParams, ocv: OcvModel, data: list[DriveData],
                 knots: np.ndarray, layout: _Layout, soc_range: tuple[float, float]) -> None:
        self.base, self.ocv, self.data, self.knots = base, ocv, data, knots
        self.layout, self.where = layout, layout.slices()
        self.masks = [(d.soc >= soc_range[0]) & (d.soc <= soc_range[1]) for d in data]
        self.weights = []
        for d, mask in zip(data, self.masks, strict=True):
            dt = np.diff(d.time_s, prepend=d.time_s[0] - np.median(np.diff(d.time_s)))
            self.weights.append(np.sqrt(dt / np.median(dt))[mask])
        self.samples = int(sum(m.sum() for m in self.masks))
        self._wp_cache: tuple[tuple[float, ...], list[np.ndarray]] | None = None
        if self.samples < 10 * layout.size():
            raise IdentificationError(
                f"{', '.join(d.source for d in data)}: {self.samples} drive samples inside "
                f"SOC {soc_range}: too few to fit {layout.size()} parameters")

    def value(self, theta: np.ndarray, name: str) -> np.ndarray:
        block = theta[self.where[name]]
        log = next(log for n, _, log in self.layout.blocks if n == name)
        return np.exp(block) if log else block

    def has(self, name: str) -> bool:
        return name in self.where

    def cell(self, theta: np.ndarray) -> tuple[CellParams, float]:
        """The cell (tables on its axis) and h for ``theta``."""
        axis = self.base.soc_axis
        rb = np.interp(axis, self.knots, self.value(theta, "rb"))
        rpt = np.interp(axis, self.knots, self.value(theta, "rpt"))
        cp = np.interp(axis, self.knots, self.value(theta, "tau")) / rpt
        h = float(self.value(theta, "half_gap")[0]) if self.has("half_gap") else (
            float(np.mean(self.base.ocv_hysteresis_v)))
        resistance = np.interp(FINE_SOC, axis, rb + rpt)
        ocv = self.ocv.curve(resistance, h)(axis)
        scale = float(self.value(theta, "rpc_scale")[0]) if self.has("rpc_scale") else 1.0
        law = self.base.wp_law
        if self.has("rise_scale"):
            rise = float(self.value(theta, "rise_scale")[0])
            law = replace(law, rise_poly=cast(tuple[float, float, float],  # same length
                                              tuple(rise * c for c in law.rise_poly)))
        return replace(self.base, ocv_v=ocv, rb_ohm=rb, rpt_ohm=rpt, cp_f=cp,
                       rpc_ohm=self.base.rpc_ohm * scale, wp_law=law), h

    def wp(self, cell: CellParams) -> list[np.ndarray]:
        """wp per file: as given, or (rise rate fitted) from ``cell``'s law, the last one
        kept (a Jacobian column that does not move the law need not rerun it)."""
        if not self.has("rise_scale"):
            return [d.wp for d in self.data]
        key = cell.wp_law.rise_poly
        if self._wp_cache is None or self._wp_cache[0] != key:
            self._wp_cache = (key, [wp_series(cell, d.time_s, d.current_a) for d in self.data])
        return self._wp_cache[1]

    def objective(self, theta: np.ndarray) -> np.ndarray:
        """The residual the fit minimizes: :meth:`residual` and the smoothness rows,
        ``SMOOTH_V·√N`` times each table's log-step from knot to knot."""
        weight = SMOOTH_V * np.sqrt(self.samples)
        steps = [weight * np.diff(theta[self.where[n]]) for n in ("rb", "rpt", "tau")]
        return np.concatenate([self.residual(theta), *steps])

    def residual(self, theta: np.ndarray) -> np.ndarray:
        """√Δt-weighted model − measured voltage (V) on the scored samples."""
        cell, h = self.cell(theta)
        up0 = self.value(theta, "up0")
        out = []
        for k, (d, mask, w, wp) in enumerate(zip(self.data, self.masks, self.weights,
                                                  self.wp(cell), strict=True)):
            v, _ = dpr_voltage(cell, d.time_s, d.current_a, d.soc, wp, float(up0[k]))
            out.append(w * (v + d.side * h - d.voltage_v)[mask])
        return np.concatenate(out)


def _jacobian(f: Callable, theta: np.ndarray, r: np.ndarray, free: np.ndarray) -> np.ndarray:
    jac = np.zeros((len(r), len(theta)))
    for j in np.flatnonzero(free):
        step = 1e-5 * max(1.0, abs(theta[j]))
        shifted = theta.copy()
        shifted[j] += step
        jac[:, j] = (f(shifted) - r) / step
    return jac


def _levenberg_marquardt(f: Callable, theta: np.ndarray, free: np.ndarray,
                         bounds: tuple[np.ndarray, np.ndarray],
                         iterations: int = 40) -> tuple[np.ndarray, int]:
    """Minimize ``|f(theta)|²`` over the ``free`` entries of ``theta`` inside ``bounds``
    (a step is cut to :data:`MAX_STEP` and clipped into the box)."""
    r = f(theta)
    cost, damping = float(r @ r), 1e-3
    for n in range(1, iterations + 1):
        jac = _jacobian(f, theta, r, free)[:, free]
        normal, gradient = jac.T @ jac, jac.T @ r
        diag = np.maximum(np.diag(normal), 1e-30)
        while True:
            step = np.linalg.solve(normal + damping * np.diag(diag), -gradient)
            step *= min(1.0, MAX_STEP / max(float(np.max(np.abs(step))), 1e-300))
            trial = theta.copy()
            trial[free] += step
            trial = np.clip(trial, *bounds)
            with np.errstate(all="ignore"):  # a wild trial is rejected below, not warned
                r_trial = f(trial)
            cost_trial = float(r_trial @ r_trial)
            if np.isfinite(cost_trial) and cost_trial < cost:
                break
            damping *= 4.0
            if damping > 1e10:
                return theta, n
        done = cost - cost_trial < 1e-7 * cost
        theta, r, cost, damping = trial, r_trial, cost_trial, max(damping / 3.0, 1e-9)
        if done:
            return theta, n
    return theta, iterations


def _start(problem: _Problem, rb: np.ndarray, rpt: np.ndarray, tau: np.ndarray, h: float,
           up0: float) -> np.ndarray:
    theta = np.zeros(problem.layout.size())
    for name, values in (("rb", np.log(rb)), ("rpt", np.log(rpt)), ("tau", np.log(tau)),
                         ("half_gap", h), ("up0", up0), ("rpc_scale", 0.0),
                         ("rise_scale", 0.0)):
        if problem.has(name):
            theta[problem.where[name]] = values
    return np.clip(theta, *problem.layout.bounds())


def _identifiable(problem: _Problem, theta: np.ndarray) -> np.ndarray:
    r = problem.residual(theta)
    jac = _jacobian(problem.residual, theta, r, np.ones(len(theta), bool))
    effect = np.linalg.norm(jac, axis=0) * problem.layout.deltas() / np.sqrt(len(r))
    return effect >= MIN_EFFECT_V


def fit_drive(base: CellParams, ocv: OcvModel, data: list[DriveData], fit_half_gap: bool,
              soc_range: tuple[float, float] = (0.05, 0.95)) -> DriveFit:
    """Fit the drive recordings (see module docstring). ``base`` gives the start tables,
    the start half-gap, the wp law, the Rp,c rows and the capacity. First one value per
    table from a few time constants, then the tables on the knots from the best of those."""
    covered = np.concatenate([d.soc[(d.soc >= soc_range[0]) & (d.soc <= soc_range[1])]
                              for d in data])
    if not covered.size:
        raise IdentificationError(f"{', '.join(d.source for d in data)}: no drive samples "
                                  f"inside SOC {soc_range}")
    lo, hi = float(covered.min()), float(covered.max())
    count = max(2, round((hi - lo) / KNOT_SPACING) + 1)
    knots = np.linspace(lo, hi, count)
    h0 = float(np.mean(base.ocv_hysteresis_v))

    def layout(size: int) -> _Layout:
        blocks = [("rb", size, True), ("rpt", size, True), ("tau", size, True)]
        if fit_half_gap:
            blocks.append(("half_gap", 1, False))
        blocks.append(("up0", len(data), False))
        return _Layout(tuple(blocks))

    # stage 1: one value per table (SOC-independent), from a few time constants
    mid = 0.5 * (lo + hi)
    coarse = _Problem(base, ocv, data, np.array([mid]), layout(1), soc_range)
    rb1 = float(np.interp(mid, base.soc_axis, base.rb_ohm))
    rpt1 = float(np.interp(mid, base.soc_axis, base.rpt_ohm))
    tau1 = rpt1 * float(np.interp(mid, base.soc_axis, base.cp_f))
    best: tuple[float, np.ndarray] | None = None
    for tau in sorted({tau1, *TAU_STARTS_S}):
        theta = _start(coarse, np.array([rb1]), np.array([rpt1]), np.array([tau]), h0, 0.0)
        theta, _ = _levenberg_marquardt(coarse.objective, theta,
                                        _identifiable(coarse, theta), coarse.layout.bounds(),
                                        15)
        cost = float(np.sum(coarse.objective(theta) ** 2))
        if best is None or cost < best[0]:
            best = (cost, theta)
    assert best is not None  # the loop ran at least once (tau1)
    theta1 = best[1]

    # stage 2: tables on the knots, from stage 1
    problem = _Problem(base, ocv, data, knots, layout(count), soc_range)
    s1 = coarse.where
    theta = _start(problem, np.full(count, np.exp(theta1[s1["rb"]][0])),
                   np.full(count, np.exp(theta1[s1["rpt"]][0])),
                   np.full(count, np.exp(theta1[s1["tau"]][0])),
                   float(theta1[s1["half_gap"]][0]) if fit_half_gap else h0, 0.0)
    theta[problem.where["up0"]] = theta1[s1["up0"]]
    free = _identifiable(problem, theta)
    theta, iterations = _levenberg_marquardt(problem.objective, theta, free,
                                             problem.layout.bounds())
    r = problem.residual(theta)
    names = problem.layout.names()
    return DriveFit(
        knots, problem.value(theta, "rb"), problem.value(theta, "rpt"),
        problem.value(theta, "tau") / problem.value(theta, "rpt"),
        max(0.0, problem.cell(theta)[1]), tuple(float(u) for u in problem.value(theta, "up0")),
        tuple(n for n, f in zip(names, free, strict=True) if f),
        tuple(n for n, f in zip(names, free, strict=True) if not f),
        float(np.sqrt(np.mean(r**2))), problem.samples, iterations)


def fit_law_scales(cell: CellParams, data: list[DriveData],
                   soc_range: tuple[float, float] = (0.05, 0.95)
                   ) -> tuple[float | None, float | None]:
    """Factors (> 0) on all of ``cell``'s Rp,c rows and on its wp rise rate that fit the
    drives best, every other table (and the OCV, half-gap, the law's thresholds) held, the
    initial Up per file free; None for a factor that is not identifiable (a 20 % change
    moves the error by less than :data:`MIN_EFFECT_V`)."""
    n = len(cell.soc_axis)
    layout = _Layout((("rb", n, True), ("rpt", n, True), ("tau", n, True),
                      ("up0", len(data), False), ("rpc_scale", 1, True),
                      ("rise_scale", 1, True)))
    held = OcvModel({}, OcvCurve(np.interp(FINE_SOC, cell.soc_axis, cell.ocv_v), "cell"))
    problem = _Problem(cell, held, data, cell.soc_axis, layout, soc_range)
    theta = _start(problem, cell.rb_ohm, cell.rpt_ohm, cell.rpt_ohm * cell.cp_f,
                   float(np.mean(cell.ocv_hysteresis_v)), 0.0)
    free = _identifiable(problem, theta)
    for name in ("rb", "rpt", "tau"):
        free[problem.where[name]] = False
    scales = ("rpc_scale", "rise_scale")
    if not any(free[problem.where[name]][0] for name in scales):
        return None, None
    theta, _ = _levenberg_marquardt(problem.objective, theta, free, problem.layout.bounds())
    rpc, rise = (float(problem.value(theta, name)[0]) if free[problem.where[name]][0]
                 else None for name in scales)
    return rpc, rise
