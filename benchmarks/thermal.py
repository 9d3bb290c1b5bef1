#!/usr/bin/env python3
"""The thermal DFN cell: a cell file over temperature against the temperature-blind one.

From ``<repo>/../shared/data/dfn-lfp-thermal`` (``--data DIR`` elsewhere; the data are not
part of the project): ``bms-node identify`` (a subprocess, as a user runs it) from the
pulse and 1C constant-current tests at 0, 25 and 45 °C with the C/20 OCV branches of
``dfn-lfp`` → one cell file with a temperature axis; the same from the 25 °C tests alone →
the temperature-blind file. Each configuration then runs from 50 % on the development
drives ``dev_udds_T00`` and ``dev_udds_T45`` (their measured ``temperature_c`` fed to the
filter every sample; the blind file ignores it). Printed per drive and file: convergence
time (|e| < 2 % held 300 s), mean and max |e| after it, |e| ≤ 2σ over the whole run, the
final error. Targets (issue 24): after convergence mean ≤ 1.0 %, max ≤ 2.5 %, |e| ≤ 2σ ≥
95 % of the whole run, for the file with the axis. Run from the repository root::

    nice python benchmarks/thermal.py [--cell PATH] [--blind-cell PATH] [--config NAME ...]
        [--skip-blind] [--jobs 2] [--data DIR]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path[:1]:
    sys.path.insert(0, str(ROOT))  # benchmark the tree this file is in

from benchmarks.common import code_version  # noqa: E402
from bms_node.evaluation import metrics  # noqa: E402
from bms_node.evaluation.evaluate import evaluate  # noqa: E402
from bms_node.model import load_cell  # noqa: E402
from bms_node.recording import read_csv  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data"
THERMAL, OCV_DIR = "dfn-lfp-thermal", "dfn-lfp"
DRIVES = ("dev_udds_T00.csv.gz", "dev_udds_T45.csv.gz")
TEMPS = ("T00", "T25", "T45")


def identify_args(data: Path, output: Path, temps: tuple[str, ...]) -> list[str]:
    """The ``bms-node identify`` arguments for the tests at ``temps``."""
    d, o = data / THERMAL, data / OCV_DIR
    return ["--pulse", *(str(d / f"id_pulse_discharge_{t}.csv.gz") for t in temps),
            "--cc", *(str(d / f"id_cc_{k}_1C_{t}.csv.gz") for k in ("discharge", "charge")
                      for t in temps),
            "--ocv", str(o / "id_ocv_c20_discharge.csv.gz"), str(o / "id_ocv_c20_charge.csv.gz"),
            "--name", f"dfn-lfp-{'-'.join(temps).lower()}", "-o", str(output)]


def identify(data: Path, output: Path, temps: tuple[str, ...]) -> tuple[Path, float, str]:
    """Run identify; (the file, seconds, its report)."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "bms_node", "identify",
                           *identify_args(data, output, temps)], capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"identify {'/'.join(temps)} failed: {done.stderr.strip()}")
    return output, time.perf_counter() - start, done.stdout


def run_one(job: tuple[str, str, Path, str]) -> dict:
    """One (drive, file label, cell path, configuration) run, scored."""
    drive, label, cell_path, config = job
    rec = read_csv(drive)
    cell = load_cell(cell_path)
    (result,) = evaluate([config], cell, rec, 0.5)
    t = result.trace
    assert rec.soc_true is not None
    whole = metrics.compute(t.time_s, t.soc, rec.soc_true, t.soc_std, band_pct=math.inf)
    m = result.metrics
    return {"drive": Path(drive).name.split(".")[0], "file": label, "config": config,
            "metrics": m, "within_2sigma": whole.within_2sigma,
            "final_error_pct": float(100 * (t.soc[-1] - rec.soc_true[-1])),
            "elapsed_s": result.elapsed_s}


def fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--cell", type=Path, help="the cell file with a temperature axis "
                                             "(default: identify it)")
    p.add_argument("--blind-cell", type=Path, help="the 25 °C file (default: identify it)")
    p.add_argument("--config", action="append", help="estimator configuration (default "
                                                     "ekpf-dpr; repeatable)")
    p.add_argument("--skip-blind", action="store_true", help="run the file with the axis only")
    p.add_argument("--jobs", type=int, default=1)
    args = p.parse_args(argv)
    configs = args.config or ["ekpf-dpr"]
    out = Path(tempfile.mkdtemp(prefix="thermal-bench-"))
    print(f"code {code_version(ROOT)}")
    cells = {}
    for label, given, temps in (("axis", args.cell, TEMPS), ("blind-25C", args.blind_cell,
                                                              ("T25",))):
        if label != "axis" and args.skip_blind:
            continue
        if given is not None:
            cells[label] = given
            continue
        path, seconds, report = identify(args.data, out / f"{label}.yaml", temps)
        cells[label] = path
        print(f"identify {label} ({'/'.join(temps)}): {seconds:.0f} s")
        if label == "axis":
            print(report.split("R10:")[0].rstrip())
    jobs = [(str(args.data / THERMAL / d), label, cells[label], c)
            for d in DRIVES for label in cells for c in configs]
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        rows = list(pool.map(run_one, jobs))
    print("\ndrive         file       config     conv s  mean %   max %  |e|<=2σ  final %  "
          "run s  target")
    for r in rows:
        m = r["metrics"]
        conv = None if m is None else m.convergence_s
        mean = None if m is None else m.mean_error_pct
        peak = None if m is None else m.max_error_pct
        ok = (m is not None and mean is not None and mean <= 1.0 and peak is not None
              and peak <= 2.5 and r["within_2sigma"] >= 0.95)
        print(f"{r['drive']:13s} {r['file']:10s} {r['config']:9s} {fmt(conv, '7.0f'):>7s} "
              f"{fmt(mean, '6.2f'):>6s} {fmt(peak, '7.2f'):>7s} {100 * r['within_2sigma']:7.1f}%"
              f" {r['final_error_pct']:+8.2f} {r['elapsed_s']:6.0f}  "
              f"{('PASS' if ok else 'FAIL') if r['file'] == 'axis' else '-'}")
    print("conv: first time |e| < 2 % held for 300 s; mean/max: |e| after it; |e|<=2σ: whole "
          "run; target (axis file): mean <= 1.0, max <= 2.5, |e|<=2σ >= 95 %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
