#!/usr/bin/env python3
"""Peak memory of ``bms-node evaluate`` on a long recording CSV.

Writes a CSV of ``--rows`` rows (``time_s,current_a,voltage_v,soc_true`` at 10 Hz: a
simulated 4000 s UDDS drive repeated) in a temporary directory, then measures the peak RSS
(``ru_maxrss``) of either

- ``bms-node evaluate FILE --config ekf-thevenin --json`` in a child process (the whole
  command: every sample through the estimator, about 100-250 µs each here), or
- with ``--parts``, the streamed parts alone in a child process: the CSV read piece by
  piece (``iter_csv``), each piece's status, and the metrics' scorer fed an estimate 0.1 %
  off the truth (the run's memory without the estimator's steps, for row counts whose
  steps would take too long: 10 M rows are about 40 min of CPU).

Run from the repository root::

    nice python benchmarks/evaluate_memory.py --rows 1000000
    nice python benchmarks/evaluate_memory.py --rows 10000000 --parts
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))  # benchmark the tree this file is in

from benchmarks.common import code_version  # noqa: E402

PARTS = """
import sys
import numpy as np
from bms_node.evaluation import metrics
from bms_node.evaluation.trace import Statuses
from bms_node.recording import iter_csv
scorer, statuses = metrics.Scorer(), Statuses()
for piece in iter_csv(sys.argv[1]):
    std = np.full(len(piece), 0.01)
    scorer.add(piece.time_s, piece.soc_true + 0.001, piece.soc_true, std)
    statuses.of(std, np.zeros(len(piece)))
print(scorer.result())
"""


def write_csv(path: Path, rows: int) -> None:
    """``rows`` rows of a repeated simulated UDDS drive, time running on at 10 Hz."""
    from sim.scenario import make_recording

    drive = make_recording("udds", soc0=0.9, seed=0).slice(0, 40_000)
    n = len(drive)
    with path.open("w") as fh:
        fh.write("time_s,current_a,voltage_v,soc_true\n")
        for start in range(0, rows, n):
            m = min(n, rows - start)
            np.savetxt(fh, np.column_stack([np.arange(start, start + m) * 0.1,
                                            drive.current_a[:m], drive.voltage_v[:m],
                                            drive.soc_true[:m]]),
                       fmt=["%.1f", "%.4f", "%.5f", "%.6f"], delimiter=",")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rows", type=int, default=1_000_000)
    p.add_argument("--parts", action="store_true",
                   help="the streamed parts only, without the estimator's steps")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bms-evaluate-memory-") as tmp:
        path = Path(tmp) / "long.csv"
        write_csv(path, args.rows)
        size_mb = path.stat().st_size / 1e6
        cmd = ([sys.executable, "-c", PARTS, str(path)] if args.parts else
               [sys.executable, "-m", "bms_node", "evaluate", str(path), "--config",
                "ekf-thevenin", "--json"])
        start = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
        wall = time.perf_counter() - start
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    what = "streamed parts (no estimator steps)" if args.parts else "bms-node evaluate"
    print(f"code {code_version(ROOT)}: {args.rows} rows ({size_mb:.0f} MB of CSV), {what}: "
          f"peak RSS {usage.ru_maxrss / 1024:.0f} MB, {wall:.0f} s wall, "
          f"{usage.ru_utime:.0f} s CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
