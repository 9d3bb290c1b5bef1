#!/usr/bin/env python3
"""Held-out accuracy: the estimators on simulated cells their cell file was not fitted on.

The estimator always runs on the identified cell file (default ``config/cells/lfp-8ah.yaml``,
fitted by ``bms-node identify`` on the nominal simulated cell ``sim/cells/lfp-8ah-sim.yaml``).
The data come from variants of the simulated cell in ``sim/cells/heldout/`` (each file says
what it stresses: flat OCV and hysteresis, slow diffusion, ageing, current-sensor offset and
gain, a shifted OCV curve), so the table shows how accuracy and the reported 1σ hold up
under model mismatch. The nominal cell is run too, as the reference row.

With ``--identify`` the estimator instead runs on a cell file identified from each variant's
own Section 3.1 tests (``ident-pulse``/``ident-cc``/``ident-ocv``, seeds 1/2/3, through the
variant's sensor; test currents in C-rates of the variant's actual capacity, as after a
capacity check): what a BMS engineer does with a new cell. What is left is the mismatch the
DPR model itself cannot express (a 4000 s diffusion branch, hysteresis, the flat plateau)
and the current sensor: identify removes the offset from its own fits, but the estimator
here is not told about it (``current_sensor`` / ``--current-offset-a`` would).

Profiles (10 Hz, sensor noise on, seeds fixed):

- ``validation``: the paper's Table 6 profile (4 cycles, 7.2 h; ``--quick``: 1 cycle),
  true start SOC 10 %, estimator start 50 % (the paper's 40 % initial error);
- ``udds``: UDDS only, 2 cycles each removing 35 % of nominal capacity (90 % → 20 % on the
  nominal cell; ``--quick``: 1 cycle), true start 90 %, estimator start 60 % (−30 %; +30 %
  is above full).

Metrics are :mod:`bms_node.evaluation.metrics`'s, exactly as ``bms-node evaluate`` prints
them (definitions under the table). Run from the repository root::

    nice python benchmarks/heldout.py [--json] [--configs ...] [--variants ...] [--quick]
    python benchmarks/heldout.py --load run.json     # the table of a saved --json run
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))  # benchmark the tree this file is in

from benchmarks.common import code_version  # noqa: E402
from bms_node.estimation import EstimatorConfigError  # noqa: E402
from bms_node.evaluation import metrics  # noqa: E402
from bms_node.evaluation.evaluate import DEFAULT_CONFIGS, evaluate  # noqa: E402
from bms_node.identification.pipeline import Options, identify  # noqa: E402
from bms_node.identification.segments import IdentificationError  # noqa: E402
from bms_node.model import CellFileError, load_cell  # noqa: E402
from bms_node.model.params import CellParams  # noqa: E402
from sim import profiles  # noqa: E402
from sim.cell import DEFAULT_PARAMS, SimCellError, SimCellParams, load_params  # noqa: E402
from sim.profiles import Profile  # noqa: E402
from sim.scenario import make_recording  # noqa: E402
from sim.sensor import SensorParams  # noqa: E402

VARIANT_DIR = ROOT / "sim" / "cells" / "heldout"
DEFAULT_CELL = ROOT / "config" / "cells" / "lfp-8ah.yaml"
NOMINAL = "nominal"
QUICK_VARIANTS = ("flat-hysteresis",)
PROFILES = ("validation", "udds")
IDENTIFIED = "identified on each variant's own tests (--identify)"
DEFAULT_SEED = 1  # not 0, the seed `bms-node evaluate` (and so tuning) uses by default


class VariantError(ValueError):
    """A variant file is malformed or a variant name is unknown; the message names it."""


@dataclass(frozen=True)
class Variant:
    """A simulated cell and sensor the estimator's cell file was not fitted on."""

    name: str
    stresses: str
    cell: SimCellParams
    sensor: SensorParams
    path: Path


@dataclass(frozen=True)
class Scenario:
    """A current profile with the true and the estimator's start SOC (fractions)."""

    name: str
    profile: Profile
    soc0_true: float
    soc0_est: float
    description: str


@dataclass(frozen=True)
class Row:
    """One configuration on one variant and profile.

    ``metrics``: after convergence (as ``bms-node evaluate``); ``whole_run``: the same
    figures over every sample (band = ∞, so they exist when the run never converges);
    ``end_error_pct``/``end_soc_std_pct``: signed error and 1σ at the last sample (SOC %).
    """

    variant: str
    profile: str
    config: str
    metrics: metrics.Metrics
    whole_run: metrics.Metrics
    end_error_pct: float
    end_soc_std_pct: float
    elapsed_s: float
    samples: int
    mismatch_share: float = 0.0  # samples flagged as model mismatch (0..1)


def available_variants() -> list[str]:
    """Variant names: ``nominal`` and the stems of ``sim/cells/heldout/*.yaml``."""
    return [NOMINAL, *sorted(p.stem for p in VARIANT_DIR.glob("*.yaml"))]


def load_variant(name_or_path: str | Path) -> Variant:
    """Load ``nominal``, a name from :func:`available_variants`, or a variant YAML path.

    A variant file is a simulated-cell parameter file (:func:`sim.cell.load_params`) with
    two optional extra keys: ``stresses`` (one line) and ``sensor`` (a mapping of
    :class:`sim.sensor.SensorParams` fields; unlisted fields keep their defaults).
    """
    text = str(name_or_path)
    if text == NOMINAL:
        path = DEFAULT_PARAMS
    elif text.endswith((".yaml", ".yml")) or "/" in text:
        path = Path(text)
    else:
        path = VARIANT_DIR / f"{text}.yaml"
        if not path.is_file():
            raise VariantError(f"unknown variant {text!r} (have {', '.join(available_variants())}"
                               f", or give a YAML path)")
    try:
        cell = load_params(path)
    except SimCellError as exc:
        raise VariantError(str(exc)) from None
    raw = yaml.safe_load(path.read_text())
    sensor_raw = raw.get("sensor") or {}
    known = [f.name for f in fields(SensorParams)]
    if not isinstance(sensor_raw, dict):
        raise VariantError(f"{path}: key 'sensor' must be a mapping of {', '.join(known)}")
    unknown = sorted(set(sensor_raw) - set(known))
    if unknown:
        raise VariantError(f"{path}: key 'sensor' has unknown field(s) {', '.join(unknown)} "
                           f"(known: {', '.join(known)})")
    try:
        sensor = SensorParams(**{k: float(v) for k, v in sensor_raw.items()})
    except (TypeError, ValueError) as exc:
        raise VariantError(f"{path}: key 'sensor': bad value: {exc}") from None
    stresses = "reference: the cell config/cells/lfp-8ah.yaml was identified on" \
        if text == NOMINAL else str(raw.get("stresses", ""))
    return Variant(text if text == NOMINAL else path.stem, stresses, cell, sensor, path)


def _truncate(profile: Profile, duration_s: float | None) -> Profile:
    if duration_s is None:
        return profile
    n = max(2, int(np.searchsorted(profile.time_s, duration_s, side="right")))
    return Profile(profile.time_s[:n], profile.current_a[:n], profile.segment[:n])


def make_scenarios(names: Sequence[str] = PROFILES, quick: bool = False,
                   duration_s: float | None = None) -> list[Scenario]:
    """The benchmark's profiles (see module docstring); ``duration_s`` cuts each short."""
    cycles, repeat = (1, 1) if quick else (4, 2)
    table = {
        "validation": lambda: Scenario(
            "validation", profiles.build("validation", cycles=cycles), 0.1, 0.5,
            f"Table 6, {cycles} cycle(s), true start 10 %, estimator 50 %"),
        "udds": lambda: Scenario(
            "udds", profiles.build("udds", repeat=repeat, udds_soc_drop=0.35), 0.9, 0.6,
            f"UDDS x{repeat} (35 % of 8 Ah each), true start 90 %, estimator 60 %"),
    }
    unknown = [n for n in names if n not in table]
    if unknown:
        raise VariantError(f"unknown profile(s) {', '.join(unknown)} (have {', '.join(table)})")
    out = []
    for name in names:
        s = table[name]()
        out.append(Scenario(s.name, _truncate(s.profile, duration_s), s.soc0_true, s.soc0_est,
                            s.description + ("" if duration_s is None
                                             else f", first {duration_s:g} s only")))
    return out


IDENT_TESTS = ("ident-pulse", "ident-cc", "ident-ocv")


def identified_cell(variant: Variant) -> CellParams:
    """The cell file ``bms-node identify`` makes of ``variant``'s own Section 3.1 tests."""
    recs = [make_recording(name, seed=seed, cell_params=variant.cell,
                           sensor_params=variant.sensor, capacity_ah=variant.cell.capacity_ah)
            for seed, name in enumerate(IDENT_TESTS, start=1)]
    try:
        return identify([recs[0]], [recs[1]], [recs[2]],
                        Options(name=f"identified-{variant.name}", soc0=1.0),
                        report=False).cell
    except IdentificationError as exc:
        raise VariantError(f"variant {variant.name}: identification failed: {exc}") from None


def run_case(variant: Variant, scenario: Scenario, configs: Sequence[str],
             cell_path: Path | None, seed: int) -> list[Row]:
    """Simulate ``scenario`` on ``variant`` and run every configuration over it, on the cell
    file ``cell_path`` (None: the one identified on the variant, :func:`identified_cell`)."""
    recording = make_recording(scenario.profile, soc0=scenario.soc0_true, seed=seed,
                               cell_params=variant.cell, sensor_params=variant.sensor)
    cell = identified_cell(variant) if cell_path is None else load_cell(cell_path)
    results = evaluate(configs, cell, recording, scenario.soc0_est, seed=seed)
    rows = []
    for r in results:
        t = r.trace
        whole = metrics.compute(t.time_s, t.soc, recording.soc_true, t.soc_std,
                                band_pct=math.inf)
        rows.append(Row(variant.name, scenario.name, r.config.name, r.metrics, whole,
                        float(100.0 * (t.soc[-1] - recording.soc_true[-1])),
                        float(100.0 * t.soc_std[-1]), r.elapsed_s, len(recording),
                        t.mismatch_share))
    return rows


def run_benchmark(variants: Sequence[Variant], scenarios: Sequence[Scenario],
                  configs: Sequence[str], cell_path: Path | None = DEFAULT_CELL,
                  seed: int = DEFAULT_SEED, jobs: int = 1) -> list[Row]:
    """All rows, variant by variant and profile by profile (configs run in one process per
    variant × profile; ``jobs`` > 1 runs that many of those in parallel). ``cell_path``
    None: each variant's own identified cell."""
    cases = [(v, s) for v in variants for s in scenarios]
    if jobs <= 1:
        return [row for v, s in cases for row in run_case(v, s, configs, cell_path, seed)]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_case, v, s, configs, cell_path, seed) for v, s in cases]
        return [row for f in futures for row in f.result()]


def _num(value: float | None, fmt: str) -> str:
    return "—" if value is None else format(value, fmt)


def _pct(fraction: float | None) -> str:
    return "—" if fraction is None else f"{100.0 * fraction:.0f}%"


def format_table(rows: Sequence[Row]) -> str:
    """One line per row, a per-config summary over the held-out rows, and definitions."""
    header = (f"{'variant':<19} {'profile':<10} {'config':<13} {'conv s':>6} {'mean %':>6} "
              f"{'max %':>6} {'|z|<=2':>6} {'RMS z':>6} {'1σ %':>5} {'all|z|<=2':>9} "
              f"{'end e %':>7} {'end 1σ':>6} {'flag':>4} {'run s':>6}")
    lines = [header, "-" * len(header)]
    for r in rows:
        m, w = r.metrics, r.whole_run
        lines.append(
            f"{r.variant:<19} {r.profile:<10} {r.config:<13} {_num(m.convergence_s, '.0f'):>6} "
            f"{_num(m.mean_error_pct, '.2f'):>6} {_num(m.max_error_pct, '.2f'):>6} "
            f"{_pct(m.within_2sigma):>6} {_num(m.rms_z, '.2f'):>6} "
            f"{_num(m.mean_soc_std_pct, '.2f'):>5} {_pct(w.within_2sigma):>9} "
            f"{r.end_error_pct:>+7.2f} {r.end_soc_std_pct:>6.2f} {_pct(r.mismatch_share):>4} "
            f"{r.elapsed_s:>6.1f}")
    held_out = [r for r in rows if r.variant != NOMINAL]
    if held_out:
        head = (f"{'config':<13} {'converged':>9} {'mean %':>6} {'worst max %':>11} "
                f"{'worst |end e| %':>15} {'all|z|<=2 min/median':>20}")
        lines += ["", "Summary over the held-out rows (nominal excluded):", head,
                  "-" * len(head)]
        for config in dict.fromkeys(r.config for r in held_out):
            mine = [r for r in held_out if r.config == config]
            done = [r.metrics for r in mine if r.metrics.convergence_s is not None]
            z2 = [r.whole_run.within_2sigma for r in mine]
            mean = None if not done else float(np.mean([m.mean_error_pct for m in done]))
            worst = None if not done else max(m.max_error_pct for m in done)
            lines.append(
                f"{config:<13} {f'{len(done)}/{len(mine)}':>9} {_num(mean, '.2f'):>6} "
                f"{_num(worst, '.2f'):>11} {max(abs(r.end_error_pct) for r in mine):>15.2f} "
                f"{f'{_pct(min(z2))} / {_pct(float(np.median(z2)))}':>20}")
    lines += [
        "",
        "e = estimate − true SOC (percentage points), σ = the filter's 1σ, z = e/σ. conv s: "
        f"first time |e| < {metrics.BAND_PCT:g} % and stays",
        f"there {metrics.HOLD_S:g} s (— = never). mean %, max %, |z|<=2 (share of samples), "
        "RMS z, 1σ % (mean σ): from conv s on,",
        "as `bms-node evaluate` (bms_node.evaluation.metrics). all|z|<=2: the same share over "
        "the whole run. end e %, end 1σ:",
        "signed error and σ at the last sample. Honest σ: |z|<=2 ≈ 95 %, RMS z ≈ 1; much "
        "lower |z|<=2 / higher RMS z = over-confident. flag: share of samples the estimator",
        "flagged as model mismatch (status MODEL_MISMATCH on the bus).",
    ]
    return "\n".join(lines)


def to_json(rows: Sequence[Row]) -> list[dict]:
    """Machine-readable rows (metrics dicts; None where a run never converged)."""
    return [{**{k: v for k, v in asdict(r).items() if k not in ("metrics", "whole_run")},
             "metrics": r.metrics.to_dict(), "whole_run": r.whole_run.to_dict()} for r in rows]


def rows_from_json(report: dict) -> list[Row]:
    """Rows back from this script's ``--json`` output (for ``--load``)."""
    return [Row(**{**r, "metrics": metrics.Metrics(**r["metrics"]),
                   "whole_run": metrics.Metrics(**r["whole_run"])}) for r in report["rows"]]


def format_report(report: dict) -> str:
    """The text form of a run (the ``--json`` dict): settings, table, wall time."""
    lines = [f"held-out accuracy — code {report['code']}, estimator cell file "
             f"{report['cell']}, seed {report['seed']}"]
    lines += [f"  variant {v['name']}: {v['stresses']}" for v in report["variants"]]
    lines += [f"  profile {p['name']}: {p['description']} ({p['samples']} samples)"
              for p in report["profiles"]]
    rows = rows_from_json(report)
    lines += ["", format_table(rows), "",
              f"total wall time {report['wall_s']:.1f} s ({len(rows)} runs, "
              f"jobs {report.get('jobs', '?')})"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code (2 on bad arguments or input files)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS), metavar="NAME|PATH",
                   help=f"estimator configurations (default: {' '.join(DEFAULT_CONFIGS)})")
    p.add_argument("--variants", nargs="+", metavar="NAME|PATH",
                   help=f"cell variants (default: all of {' '.join(available_variants())}; "
                        f"--quick: {' '.join(QUICK_VARIANTS)})")
    p.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=PROFILES)
    p.add_argument("--quick", action="store_true",
                   help="one variant, 1 Table 6 cycle and 1 UDDS (about a minute)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="cut every profile to its first S seconds (smoke runs)")
    cell = p.add_mutually_exclusive_group()
    cell.add_argument("--cell", type=Path, default=DEFAULT_CELL,
                      help="the estimator's cell file (default config/cells/lfp-8ah.yaml)")
    cell.add_argument("--identify", action="store_true",
                      help="run each variant on a cell file identified from its own "
                           "Section 3.1 tests (adds ~5 s per variant and profile)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"sensor noise and particle filter seed (default {DEFAULT_SEED})")
    p.add_argument("--jobs", type=int, default=1,
                   help="variant × profile cases run in parallel processes (default 1)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--load", type=Path, metavar="JSON",
                   help="print the table of a saved --json run instead of running")
    args = p.parse_args(argv)
    if args.duration is not None and args.duration <= 0:
        p.error("--duration must be > 0")
    if args.load is not None:
        try:
            report = json.loads(args.load.read_text())
            text = format_report(report)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"heldout: {args.load}: not a saved --json run: {exc}", file=sys.stderr)
            return 2
        print(text)
        return 0

    start = time.perf_counter()
    try:
        names = args.variants or (QUICK_VARIANTS if args.quick else available_variants())
        variants = [load_variant(n) for n in names]
        scenarios = make_scenarios(args.profiles, args.quick, args.duration)
        rows = run_benchmark(variants, scenarios, args.configs,
                             None if args.identify else args.cell, args.seed, args.jobs)
    except (VariantError, CellFileError, EstimatorConfigError, SimCellError) as exc:
        print(f"heldout: {exc}", file=sys.stderr)
        return 2
    report = {
        "code": code_version(ROOT),
        "cell": IDENTIFIED if args.identify else str(args.cell), "seed": args.seed,
        "band_pct": metrics.BAND_PCT, "hold_s": metrics.HOLD_S, "jobs": args.jobs,
        "variants": [{"name": v.name, "stresses": v.stresses, "path": str(v.path)}
                     for v in variants],
        "profiles": [{"name": s.name, "description": s.description,
                      "samples": len(s.profile)} for s in scenarios],
        "rows": to_json(rows), "wall_s": time.perf_counter() - start}
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0

if __name__ == "__main__":
    sys.exit(main())
