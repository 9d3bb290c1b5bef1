"""benchmarks/sop.py plumbing: one seed, one moment per SOC: every SOC, direction and cap has
its row and the trials add up. No accuracy thresholds (those are the benchmark's figures)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "sop.py"


def test_one_seed_gives_every_row() -> None:
    done = subprocess.run([sys.executable, str(SCRIPT), "--seeds", "0", "--moments", "1"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("# benchmarks/sop.py at ") and "0 °C pending" in lines[0]
    rows = [line.split() for line in lines[2:-1]]
    assert sorted((r[0], r[1], r[2]) for r in rows) == sorted(
        (cap, soc, direction) for cap in ("file", "wide") for soc in ("90%", "50%", "10%")
        for direction in ("discharge", "charge"))
    assert all(r[3] == "1" for r in rows)
    assert lines[-1].startswith("all: 12 trials, ")
