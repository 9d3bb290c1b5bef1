"""``bms-node bench``: the whole benchmark path in a few seconds (``--quick``), and the
pack figures: one entry per pack size, from real batched steps."""

import json
import subprocess
import sys

import pytest

from bms_node import resources
from bms_node.bench import bench_pack, format_report
from bms_node.cli import main
from bms_node.model import load_cell


def test_quick_runs_every_measurement_but_the_full_run(capsys):
    assert main(["bench", "--quick", "--json", "--steps", "5000"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert (result["steps"], result["repeats"], result["reference_steps"]) == (200, 1, 10)
    assert "full_run_s" not in result
    assert result["ekf_us_per_step"] > 0 and result["ekpf_us_per_step"] > 0
    assert result["loop_vs_vectorized_max_soc_diff"] < 1e-9


def test_pack_bench_times_each_size_and_reports_it():
    rows = bench_pack(load_cell(resources.cell_path()), [1, 3], steps=5, particles=20)
    assert [r["cells"] for r in rows] == [1, 3]
    # per cell = per step / cells (compared to rounding: x / 3 * 3 need not be x exactly)
    assert all(r["us_per_step"] > 0 and r["us_per_cell_step"] * r["cells"]
               == pytest.approx(r["us_per_step"], rel=1e-12) for r in rows)
    report = format_report({"numpy_add_200_us": 0.3, "repeats": 1, "steps": 1,
                            "ekf_us_per_step": 1.0, "ekpf_us_per_step": 1.0, "particles": 20,
                            "loop_ekpf_us_per_step": 1.0, "reference_steps": 1,
                            "ekpf_speedup": 1.0, "loop_vs_vectorized_max_soc_diff": 0.0,
                            "pack": rows})
    assert "   3 cells" in report and "% of one core at 10 Hz" in report


def test_bad_pack_size_is_a_usage_error():
    done = subprocess.run([sys.executable, "-m", "bms_node", "bench", "--cells", "0"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--cells must be >= 1" in done.stderr
