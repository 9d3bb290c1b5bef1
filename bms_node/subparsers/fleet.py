"""``bms-node fleet``: ``evaluate`` over many logs as Dask tasks (docs/guide/fleet.md)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bms_node.cli import add_can_log_arguments, add_scoring_arguments, scoring_problem
from bms_node.service.config import MAX_PACK_CELLS

#: the rows of the logs done so far, a JSON line each, while a run goes (removed at its end)
PARTIAL = "summary.partial.jsonl"
EXTRA_HINT = "bms-node fleet needs the 'fleet' extra: pip install 'bms-node[fleet]'"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``fleet``."""
    p = subparsers.add_parser(
        "fleet", help="back-test the estimator over many logs on a Dask cluster",
        description="Run each log through the same code as 'bms-node evaluate' (one "
        "configuration, default ekpf-dpr) as a Dask task; write DIR/summary.parquet (one row "
        "per input: evaluate --json's figures, status ok/failed with the reason, the "
        "input's sha256, the code version), per-sample traces as "
        "DIR/traces/vehicle=V/<sha256>.parquet and DIR/report.md with report.png. Logs "
        "already scored with the same input hash, code version and settings are reused. "
        "Exit status 0 if every log was scored, 1 if some failed (see the summary), 2 on "
        "bad flags, inputs or manifest.")
    p.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="a log, a directory of logs, a glob or an fsspec URL (recording "
                        ".csv, CAN logs .asc/.blf/.trc/.log/.csv/.mf4, also .gz)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument("--manifest", type=Path, metavar="FILE",
                   help="CSV or YAML: log, vehicle, signal_map, dbc, cell, cells, soc0_est, "
                        "config per log (its logs join the inputs); the flags below are the "
                        "defaults for what it does not say")
    engine = p.add_mutually_exclusive_group()
    engine.add_argument("--scheduler", metavar="ADDRESS",
                        help="an existing Dask scheduler (tcp://host:8786); default: Dask's "
                             "scheduler-address setting if any, else a local cluster")
    engine.add_argument("--workers", type=int, metavar="N",
                        help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--progress-every", type=int, default=10, metavar="N",
                   help="off a terminal, print a progress line per N logs (default 10)")
    p.add_argument("--config", default="ekpf-dpr", metavar="NAME|PATH",
                   help="estimator configuration (default ekpf-dpr, the daemon's)")
    add_can_log_arguments(p)
    add_scoring_arguments(p)
    p.add_argument("--cells", type=int, metavar="N",
                   help="the logs are CAN logs of a pack of N series cells (as evaluate "
                        "--cells)")
    p.set_defaults(func=main)


def _problem(args: argparse.Namespace) -> str | None:
    """Why the flags cannot run, or None."""
    if not args.inputs and args.manifest is None:
        return "give INPUT logs or a --manifest"
    if (args.workers is not None and args.workers < 1) or args.progress_every < 1:
        return "--workers and --progress-every must be >= 1"
    if (problem := scoring_problem(args)) is not None:
        return problem
    if args.cells is not None and not 1 <= args.cells <= MAX_PACK_CELLS:
        return f"--cells must be in 1..{MAX_PACK_CELLS}"
    if args.out.exists() and not args.out.is_dir():
        return f"--out {args.out}: not a directory"
    return None


def main(args: argparse.Namespace) -> int:
    """Run ``fleet``; returns the exit code."""
    if (problem := _problem(args)) is not None:
        print(f"bms-node fleet: {problem}", file=sys.stderr)
        return 2
    try:
        from bms_node.fleet import engine, inputs, report, task
    except ImportError as exc:
        print(f"{EXTRA_HINT} ({exc})", file=sys.stderr)
        return 2
    out = args.out.absolute()
    defaults = task.LogSpec(
        input="", vehicle="", out=str(out), config=args.config, cell=str(args.cell.absolute()),
        soc0_est=args.soc0_est, seed=args.seed, band_pct=args.band, hold_s=args.hold,
        signal_map=None if args.signal_map is None else str(args.signal_map.absolute()),
        dbc=None if args.dbc is None else str(args.dbc.absolute()), cells=args.cells)
    try:
        manifest = {} if args.manifest is None else inputs.load_manifest(args.manifest)
        specs = inputs.plan(inputs.expand(args.inputs), manifest, defaults)
    except inputs.InputError as exc:
        print(f"bms-node fleet: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    partial = out / PARTIAL
    try:
        with engine.connect(args.scheduler, args.workers) as (client, where), \
                partial.open("w") as rows_out:
            print(f"fleet: {len(specs)} logs on {engine.worker_count(client)} Dask workers "
                  f"of {where}", flush=True)
            start = time.perf_counter()
            rows = engine.run(client, specs, sys.stdout, args.progress_every,
                              bar=sys.stdout.isatty(), rows_out=rows_out)
            wall = time.perf_counter() - start
    except KeyboardInterrupt:
        done = len(partial.read_text().splitlines()) if partial.exists() else 0
        print(f"bms-node fleet: interrupted with {done} of {len(specs)} logs done: their rows "
              f"are in {partial}; a rerun reuses the scored ones", file=sys.stderr)
        return 130
    report.write_summary(rows, out / "summary.parquet")
    partial.unlink()
    written = report.write_report(rows, out, task.code_version())
    reused = sum(r["reused"] for r in rows)
    failed = [r for r in rows if r["status"] != "ok"]
    print(f"fleet: {len(rows) - len(failed)} ok, {len(failed)} failed; {reused} reused from an "
          f"earlier run (same input sha256, code version and settings), "
          f"{len(rows) - reused} run; {len(rows)} logs in {wall:.1f} s "
          f"({60 * len(rows) / wall:.1f} logs/min, cluster start not counted)")
    for r in failed:
        print(f"  failed: {r['input']}: {r['reason']}")
    print(f"wrote {out / 'summary.parquet'}, {', '.join(str(p) for p in written)}, "
          f"traces under {out / 'traces'}")
    return 1 if failed else 0
