"""``bms-node evaluate``: run estimator configurations over a profile or a recording."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from pathlib import Path

from bms_node.calibration import GAIN_MAX, GAIN_MIN, CurrentSensor
from bms_node.can.codec import DbcError
from bms_node.can.signal_map import SignalMapError
from bms_node.cli import (
    add_can_log_arguments,
    add_scoring_arguments,
    output_problem,
    scoring_problem,
)
from bms_node.estimation import EstimatorConfigError, available_configs
from bms_node.evaluation import metrics
from bms_node.evaluation.evaluate import DEFAULT_CONFIGS, format_table
from bms_node.evaluation.inputs import PROFILE_PREFIX
from bms_node.evaluation.source import (
    Settings,
    evaluate_pack_source,
    evaluate_source,
    pack_report,
    report,
)
from bms_node.evaluation.trace import TraceCsv
from bms_node.io.canlog import log_suffix
from bms_node.model import CellFileError
from bms_node.recording import RecordingError
from bms_node.service.config import MAX_PACK_CELLS

EXIT_CONFIG = 78  # a bad signal map or DBC, as for bms-node run


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``evaluate``."""
    p = subparsers.add_parser(
        "evaluate", help="score estimators against the true SOC (Table 7 style)",
        description="Run estimator configurations over a simulated profile, a recorded "
        "CSV (time_s,current_a,voltage_v[,soc_true]) or a CAN log (.asc, .blf, .trc, .log, "
        "python-can .csv, .mf4 with asammdf; also .gz) and print convergence time and SOC "
        "errors (definitions under the table). A log is decoded with dbc/bms.dbc, or with "
        "--signal-map and the vehicle's own DBC. Exit status 2 on bad input or flags, 78 on "
        "a bad signal map or DBC.")
    p.add_argument("--config", action="append", metavar="NAME|PATH",
                   help=f"estimator configuration (repeatable; default: all of "
                        f"{', '.join(DEFAULT_CONFIGS)}; shipped: "
                        f"{', '.join(available_configs())})")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--profile", default="validation",
                        help="simulated profile from sim.profiles (default: validation, "
                             "the paper's Table 6)")
    source.add_argument("--csv", type=Path, metavar="FILE",
                        help="recorded input instead of a profile (same as LOG)")
    source.add_argument("log", nargs="?", type=Path, metavar="LOG",
                        help="recorded input: a recording CSV or a CAN log")
    add_can_log_arguments(p)
    add_scoring_arguments(p)
    p.add_argument("--soc0-true", type=float, default=0.1,
                   help="simulated cell's initial SOC for --profile (default 0.1)")
    p.add_argument("--temperature-c", type=float, metavar="T",
                   help="cell temperature (°C) for a recording without a temperature_c "
                        "column (used where the cell file has a temperature axis)")
    p.add_argument("--no-noise", action="store_true",
                   help="simulate without sensor noise, offset and quantization")
    p.add_argument("--current-offset-a", type=float, default=0.0, metavar="A",
                   help="current-sensor calibration: the reading at zero current, A "
                        "(as current_sensor.offset_a in node.yaml; default 0)")
    p.add_argument("--current-gain", type=float, default=1.0, metavar="G",
                   help="current-sensor calibration: reading / true current (default 1)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--cells", type=int, metavar="N",
                   help="LOG is a CAN log of a pack of N series cells (PACK_Measurement + "
                        "PACK_CellVoltage, e.g. candump -L of bms-sim --cells N): run the "
                        "pack estimator as the daemon does and score every cell and the pack")
    p.add_argument("--trace", type=Path, metavar="CSV",
                   help="write the per-sample estimate (time_s, dt_s, soc, soc_std, up_v, wp, "
                        "innovation_v, model_mismatch_v, status, soc_true if known) of "
                        "every configuration")
    p.add_argument("--plot", type=Path, metavar="PNG",
                   help="write a Fig. 14 style plot (needs the 'plot' extra)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``evaluate``; returns the exit code."""
    if (problem := scoring_problem(args)) is not None:
        print(f"bms-node evaluate: {problem}", file=sys.stderr)
        return 2
    if not 0.0 <= args.soc0_true <= 1.0:
        print("bms-node evaluate: --soc0-est and --soc0-true must be in [0, 1]",
              file=sys.stderr)
        return 2
    if not GAIN_MIN <= args.current_gain <= GAIN_MAX or not math.isfinite(args.current_offset_a):
        print(f"bms-node evaluate: --current-gain must be in [{GAIN_MIN}, {GAIN_MAX}] and "
              "--current-offset-a finite", file=sys.stderr)
        return 2
    for flag, out in (("--plot", args.plot), ("--trace", args.trace)):
        if out is not None and (problem := output_problem(out)) is not None:
            print(f"bms-node evaluate: {flag} {problem}", file=sys.stderr)
            return 2
    recorded = args.csv if args.csv is not None else args.log
    if args.cells is not None:
        return _pack(args, recorded)
    if recorded is None and (args.signal_map is not None or args.dbc is not None):
        print("bms-node evaluate: --signal-map and --dbc decode a CAN log: give the log "
              "(LOG or --csv), not a --profile", file=sys.stderr)
        return 2
    if args.temperature_c is not None and not -60.0 <= args.temperature_c <= 100.0:
        print(f"bms-node evaluate: --temperature-c {args.temperature_c} must be in [-60, 100]",
              file=sys.stderr)
        return 2
    settings = Settings(args.cell, args.soc0_est, args.seed,
                        CurrentSensor(args.current_offset_a, args.current_gain), args.band,
                        args.hold, temperature_c=args.temperature_c)
    source = recorded if recorded is not None else PROFILE_PREFIX + args.profile
    try:
        with contextlib.ExitStack() as stack:
            sink = None if args.trace is None else stack.enter_context(TraceCsv(args.trace))
            pieces, results = evaluate_source(
                source, args.config or DEFAULT_CONFIGS, settings, soc0_true=args.soc0_true,
                noise=not args.no_noise, dbc=args.dbc, signal_map=args.signal_map,
                on_piece=None if sink is None else sink.add, keep=args.plot is not None)
    except (SignalMapError, DbcError) as exc:
        print(f"bms-node evaluate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except (RecordingError, CellFileError, EstimatorConfigError) as exc:
        print(f"bms-node evaluate: {exc}", file=sys.stderr)
        return 2
    if args.plot is not None:
        from bms_node.evaluation.plot import PlotUnavailableError, plot_results

        try:
            plot_results(results, pieces.whole(), args.plot,
                         title=f"{source}: start {100 * args.soc0_est:.0f} % (estimate)")
        except PlotUnavailableError as exc:
            print(f"bms-node evaluate: {exc}", file=sys.stderr)
            return 2
    if args.json:
        soc0_true = None if recorded is not None else args.soc0_true
        print(json.dumps(report(source, settings, results, soc0_true), indent=2))
    else:
        print(f"input: {source}   cell: {args.cell}   estimator start SOC: "
              f"{100 * args.soc0_est:.0f} %   seed: {args.seed}"
              + ("" if settings.sensor.identity else
                 f"   current sensor: offset {settings.sensor.offset_a:+g} A,"
                 f" gain {settings.sensor.gain:g}"))
        if all(r.metrics is None for r in results):
            print("(no soc_true column: accuracy cannot be scored) final SOC: " + ", ".join(
                f"{r.config.name} {100 * r.summary.final_soc:.2f} % ± "
                f"{100 * r.summary.final_soc_std:.2f}" for r in results))
        print(format_table(results, args.band, args.hold))
    return 0


def _pack(args: argparse.Namespace, log: Path | None) -> int:
    """``evaluate --cells N LOG``: per-cell and pack scores of the pack estimator."""
    if log is None or log_suffix(log) is None:
        print("bms-node evaluate: --cells needs a CAN log of the pack (LOG: .log, .asc, "
              ".blf, ...)", file=sys.stderr)
        return 2
    if not 1 <= args.cells <= MAX_PACK_CELLS or (args.config and len(args.config) != 1):
        print(f"bms-node evaluate: --cells must be in 1..{MAX_PACK_CELLS}, with at most one "
              "--config", file=sys.stderr)
        return 2
    name = args.config[0] if args.config else "ekpf-dpr"
    settings = Settings(args.cell, args.soc0_est, args.seed, band_pct=args.band,
                        hold_s=args.hold)
    try:
        result = evaluate_pack_source(log, name, args.cells, settings, dbc=args.dbc)
    except DbcError as exc:
        print(f"bms-node evaluate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except (RecordingError, CellFileError, EstimatorConfigError, ValueError) as exc:
        print(f"bms-node evaluate: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(pack_report(log, name, args.cells, settings, result), indent=2))
        return 0
    cells = result.cell_metrics(args.band, args.hold)
    pack = result.pack_metrics(args.band, args.hold)
    cells_2sigma, pack_2sigma = result.within_2sigma()
    print(f"input: {log}   {args.cells} cells, {name}, {len(result.time_s)} samples, "
          f"estimator start SOC {100 * args.soc0_est:.0f} %")
    print(f"{'':10s} {'conv. s':>9s} {'mean %':>7s} {'max %':>7s} {'2σ all':>8s} "
          f"{'end est %':>10s} {'true %':>7s}")
    rows: list[tuple[str, metrics.Metrics | None, float | None, float, float, float]]
    rows = [(f"cell {c + 1}", m, cells_2sigma[c], result.soc[-1, c], result.soc_std[-1, c],
             result.soc_true[-1, c]) for c, m in enumerate(cells)]
    rows.append(("pack", pack, pack_2sigma, result.pack_soc[-1], result.pack_soc_std[-1],
                 result.pack_soc_true[-1]))
    for label, m, within, est, std, true in rows:
        print(_pack_row(label, m, within, est, std, true))
    print(f"lowest cell at the end: {int(result.min_cell[-1]) + 1} (1-based); metrics after "
          f"convergence (|e| < {args.band:g} % for {args.hold:g} s)")
    return 0


def _pack_row(label: str, m: metrics.Metrics | None, within: float | None, est: float,
              std: float, true: float) -> str:
    """One line of the ``--cells`` table: convergence, mean and max error after it, the
    share of all samples within 2σ (dashes where there is no truth to score)."""
    def pct(value: float | None, spec: str = "7.2f") -> str:
        ok = value is not None and not math.isnan(value)
        return f"{value:{spec}}" if ok else "      -"

    conv = "never" if m is None or m.convergence_s is None else f"{m.convergence_s:.0f}"
    within = None if within is None or math.isnan(within) else 100 * within
    mean = None if m is None else m.mean_error_pct
    worst = None if m is None else m.max_error_pct
    return (f"{label:10s} {conv:>9s} {pct(mean)} {pct(worst)} "
            f"{pct(within, '7.1f')}% {100 * est:6.2f}±{100 * std:4.1f} {100 * true:7.2f}")
