"""The slow RC branch (``slow_branch``) from the long rests of the identification tests.

Minutes into a rest after a long load the paper's one RC branch (τ of tens of seconds) has
relaxed, yet the voltage of an LFP cell is still moving: diffusion. Within each rest of at
least :data:`MIN_REST_S`, from ``skip`` on (5 × the slowest pulse-fitted τ, at least
:data:`MIN_SKIP_S`), the open-loop residual of the model without a slow branch is regressed
on the unit response of a branch of time constant τ (driven by the whole recording's
current), each rest with its own constant (hysteresis and OCV-table error are constant
within a rest). r follows by least squares for each τ of :data:`TAUS_S`; the τ with the
least squared error wins. Only the rests' shape is used: the loads' voltage, which the fast
branch and Rp,c also explain, is not; nor rests at the steep ends (SOC outside
:data:`INNER_SOC`) or after a load that ran into a voltage limit, whose relaxation (up to a
volt on the DFN cell after 2C) is not that of the range a drive uses.

Kept only where it earns its place: r > 0, τ inside the searched range (not at an end),
and the branch explains at least :data:`MIN_EXPLAINED` of the rests' residual variance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from bms_node.model import slow
from bms_node.model.params import CellParams, SlowBranch
from bms_node.model.simulate import simulate_voltage_given_soc
from bms_node.recording import Recording

MIN_REST_S = 600.0  # rests at least this long are used (s)
MIN_SKIP_S = 120.0  # from at least this far into each rest (s)
TAUS_S = np.geomspace(60.0, 7200.0, 41)  # time constants searched (s)
MIN_EXPLAINED = 0.5  # share of the rests' residual variance the branch must explain
INNER_SOC = (0.05, 0.95)  # rests outside this SOC range are not used (steep OCV ends)
LIMIT_MARGIN_V = 0.1  # nor rests after a load that ended this close to a voltage limit


@dataclass(frozen=True)
class SlowFit:
    """The branch (None: not kept), how many rests and samples it was fitted on, the rests'
    residual RMS (V) without and with it, and a line for the report."""

    branch: SlowBranch | None
    rests: int
    samples: int
    rms_before_v: float
    rms_after_v: float
    note: str


def rests(time_s: np.ndarray, current_a: np.ndarray, rest_a: float,
          min_s: float = MIN_REST_S) -> list[tuple[int, int]]:
    """Index ranges [start, stop) of the runs of |I| <= ``rest_a`` lasting >= ``min_s``."""
    quiet = np.abs(np.asarray(current_a, float)) <= rest_a
    edges = np.flatnonzero(np.diff(np.r_[0, quiet.astype(int), 0]))
    time_s = np.asarray(time_s, float)
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)
            if time_s[b - 1] - time_s[a] >= min_s]


def fit(cell: CellParams, recordings: Sequence[Recording], socs: Sequence[np.ndarray],
        rest_a: float) -> SlowFit:
    """Fit the slow branch of ``cell`` (its other parameters held; any slow branch it has
    is ignored) to the long rests of ``recordings``, each with its SOC series ``socs``
    (fractions); ``rest_a``: |I| at or below this is rest (A)."""
    cell = replace(cell, slow_branch=None)
    lim = cell.limits
    skip_s = max(MIN_SKIP_S, 5.0 * float(np.max(cell.rpt_ohm * cell.cp_f)))
    sxx = np.zeros(len(TAUS_S))
    sxr = np.zeros(len(TAUS_S))
    srr = 0.0
    count = samples = 0
    for rec, soc in zip(recordings, socs, strict=True):
        time_s, current_a = np.asarray(rec.time_s, float), np.asarray(rec.current_a, float)
        voltage_v = np.asarray(rec.voltage_v, float)
        spans = rests(time_s, current_a, rest_a)
        masks = []
        for a, b in spans:
            before_v = float(voltage_v[max(a - 1, 0)])
            if (not INNER_SOC[0] <= float(np.mean(soc[a:b])) <= INNER_SOC[1]
                    or before_v <= lim.voltage_min_v + LIMIT_MARGIN_V
                    or before_v >= lim.voltage_max_v - LIMIT_MARGIN_V):
                continue  # diffusion-limited at an end: not the branch of the drive range
            m = np.zeros(len(time_s), bool)
            m[a:b] = time_s[a:b] >= time_s[a] + skip_s
            if np.count_nonzero(m) >= 10:
                masks.append(m)
        if not masks:
            continue
        residual = voltage_v - simulate_voltage_given_soc(cell, time_s, current_a, soc).voltage_v
        responses = [slow.unit_response(tau, time_s, current_a) for tau in TAUS_S]
        for m in masks:
            r = residual[m] - residual[m].mean()
            srr += float(r @ r)
            for k, x_all in enumerate(responses):
                x = x_all[m] - x_all[m].mean()
                sxx[k] += float(x @ x)
                sxr[k] += float(x @ r)
            count += 1
            samples += int(np.count_nonzero(m))
    if count == 0 or srr <= 0.0:
        return SlowFit(None, count, samples, 0.0, 0.0,
                       f"slow branch: none (no rest of >= {MIN_REST_S:g} s to fit it on)")
    with np.errstate(divide="ignore", invalid="ignore"):
        r_ohm = np.where(sxx > 0.0, sxr / sxx, 0.0)
    sse = np.where(r_ohm > 0.0, srr - r_ohm * sxr, srr)
    best = int(np.argmin(sse))
    before = float(np.sqrt(srr / samples))
    after = float(np.sqrt(max(sse[best], 0.0) / samples))
    explained = 1.0 - float(sse[best]) / srr
    tau = float(TAUS_S[best])
    where = (f"{count} rests of >= {MIN_REST_S:g} s, from {skip_s:.0f} s into each: residual "
             f"RMS {before * 1e3:.2f} mV")
    if r_ohm[best] <= 0.0 or best in (0, len(TAUS_S) - 1) or explained < MIN_EXPLAINED:
        why = ("no relaxation of the sign a branch gives" if r_ohm[best] <= 0.0 else
               f"τ at the end of the searched {TAUS_S[0]:g}-{TAUS_S[-1]:g} s"
               if best in (0, len(TAUS_S) - 1) else
               f"it would explain {100 * explained:.0f} % of it (< {100 * MIN_EXPLAINED:g} %)")
        return SlowFit(None, count, samples, before, before,
                       f"slow branch: none ({where}; {why})")
    branch = SlowBranch(float(r_ohm[best]), tau)
    return SlowFit(branch, count, samples, before, after,
                   f"slow branch: r {branch.r_ohm * 1e3:.2f} mΩ, τ {tau:.0f} s ({where} → "
                   f"{after * 1e3:.2f} mV, {100 * explained:.0f} % explained)")
