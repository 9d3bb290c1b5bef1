#!/usr/bin/env python3
"""``bms-node fleet`` on a synthetic fleet: wall time, throughput and per-worker memory on a
local Dask cluster, against a single process running the very same task over the same logs.

The fleet comes from :mod:`sim.fleet` (``--logs`` logs of ``--duration-s`` at 10 Hz; four
layouts: recording CSV, .csv.gz and two foreign CAN buses decoded with their signal maps).
The single-process run calls :func:`bms_node.fleet.task.run_log` on every log in one child
process; the fleet run sends the same specs to a ``LocalCluster`` of ``--workers``
single-threaded worker processes (started before the clock, as ``bms-node fleet``'s own
figure). Every figure of every summary row (all but the wall time of its steps) must be the
same in both. Memory: the peak RSS (``ru_maxrss``) of each worker process over its life, and
of the single process. Run from the repository root::

    nice python benchmarks/fleet.py --logs 200 --duration-s 150 --workers 2 [--json]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))  # benchmark the tree this file is in

from benchmarks.common import code_version  # noqa: E402
from bms_node.fleet import engine, inputs, task  # noqa: E402
from sim.fleet import write_fleet  # noqa: E402

#: row keys that may differ between two runs of the same log (wall time, where it ran)
VOLATILE = ("elapsed_s", "reused")


def peak_rss_mb() -> float:
    """This process's peak resident set size so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def specs(root: Path, out: Path, hold_s: float) -> list[task.LogSpec]:
    """The fleet's specs from its manifest, results under ``out``."""
    defaults = task.LogSpec(input="", vehicle="", out=str(out), hold_s=hold_s)
    return inputs.plan([], inputs.load_manifest(root / "manifest.csv"), defaults)


def single(root: Path, hold_s: float) -> tuple[list[dict[str, Any]], float, float]:
    """Every log through :func:`~bms_node.fleet.task.run_log` in this process: the rows,
    wall time (s) and peak RSS (MB)."""
    todo = specs(root, root / "single", hold_s)
    start = time.perf_counter()
    rows = [task.run_log(s) for s in todo]
    return rows, time.perf_counter() - start, peak_rss_mb()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--logs", type=int, default=200)
    p.add_argument("--duration-s", type=float, default=150.0,
                   help="length of each log, s at 10 Hz (default 150)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--hold", type=float, default=30.0,
                   help="convergence hold, s (default 30: the logs are short)")
    p.add_argument("--dir", type=Path, help="where the fleet is written (default: a "
                   "temporary directory, removed afterwards)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bms-fleet-bench-") as tmp:
        root = args.dir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        write_fleet(root, args.logs, round(10 * args.duration_s))
        made_s = time.perf_counter() - start
        with ProcessPoolExecutor(1) as pool:
            one, single_s, single_mb = pool.submit(single, root, args.hold).result()
        todo = specs(root, root / "fleet", args.hold)
        with engine.connect(None, args.workers) as (client, _):
            start = time.perf_counter()
            rows = engine.run(client, todo, sys.stderr, 50, bar=False)
            fleet_s = time.perf_counter() - start
            worker_mb = sorted(client.run(peak_rss_mb).values())
    samples = sum(r["samples"] or 0 for r in rows)
    same = sum({k: v for k, v in a.items() if k not in VOLATILE}
               == {k: v for k, v in b.items() if k not in VOLATILE}
               for a, b in zip(one, rows, strict=True))
    report = {
        "code": code_version(ROOT), "logs": args.logs, "duration_s": args.duration_s,
        "samples": samples, "ok": sum(r["status"] == "ok" for r in rows),
        "workers": args.workers, "fleet_made_s": made_s,
        "single_wall_s": single_s, "single_samples_per_s": samples / single_s,
        "single_peak_rss_mb": single_mb,
        "fleet_wall_s": fleet_s, "fleet_samples_per_s": samples / fleet_s,
        "fleet_over_single": fleet_s / single_s, "worker_peak_rss_mb": worker_mb,
        "rows_equal": same}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"code {report['code']}: {args.logs} logs of {args.duration_s:g} s at 10 Hz "
          f"({samples} samples; {report['ok']} ok), made in {made_s:.0f} s")
    print(f"single process: {single_s:.1f} s, {samples / single_s:.0f} samples/s, peak RSS "
          f"{single_mb:.0f} MB")
    print(f"fleet, {args.workers} workers: {fleet_s:.1f} s, {samples / fleet_s:.0f} samples/s "
          f"({fleet_s / single_s:.2f} x the single process), worker peak RSS "
          f"{', '.join(f'{m:.0f}' for m in worker_mb)} MB")
    print(f"summary rows equal to the single process's (all but elapsed_s): {same} of "
          f"{len(rows)}")
    return 0 if same == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
