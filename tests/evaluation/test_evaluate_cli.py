"""``bms-node evaluate`` on a CSV made by the DPR model (fast; no simulator needed)."""

from __future__ import annotations

import csv
import gzip
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bms_node.cli import main
from bms_node.evaluation.inputs import load_recording
from bms_node.model import dump_cell, simulate_voltage
from bms_node.model.params import CellParams, Limits
from bms_node.recording import Recording, RecordingError, write_csv


def small_cell() -> CellParams:
    soc = np.array([0.0, 0.1, 0.3, 0.7, 0.9, 1.0])
    return CellParams(
        "test", "tests", 8.0, 1.0, Limits(2.5, 3.65, -32.0, 16.0), soc,
        np.array([2.9, 3.2, 3.27, 3.32, 3.36, 3.5]), np.full(6, 0.01), np.full(6, 0.005),
        np.full(6, 3000.0), np.array([-16.0, -4.0, 4.0, 16.0]), np.full((4, 6), 0.008))


@pytest.fixture
def files(tmp_path) -> tuple[Path, Path]:
    cell = small_cell()
    t = np.arange(0.0, 600.0, 0.1)
    current = np.where((t // 60) % 2 == 0, -16.0, 8.0)
    sim = simulate_voltage(cell, t, current, 0.15)
    rng = np.random.default_rng(0)
    rec = Recording(t, current, sim.voltage_v + rng.normal(0, 0.001, len(t)), sim.soc)
    write_csv(rec, tmp_path / "run.csv")
    dump_cell(cell, tmp_path / "cell.yaml")
    return tmp_path / "run.csv", tmp_path / "cell.yaml"


def test_table_lists_every_config_with_definitions(files, capsys):
    csv, cell = files
    assert main(["evaluate", "--csv", str(csv), "--cell", str(cell), "--soc0-est", "0.55",
                 "--config", "ekf-thevenin", "--config", "ekf-dpr", "--hold", "60"]) == 0
    out = capsys.readouterr().out
    assert "ekf-thevenin" in out and "ekf-dpr" in out and "ekpf-dpr" not in out
    assert "stays" in out and "z = e/σ" in out


def test_json_output_and_scores(files, capsys):
    csv, cell = files
    assert main(["evaluate", "--csv", str(csv), "--cell", str(cell), "--soc0-est", "0.55",
                 "--config", "ekf-dpr", "--hold", "60", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    [row] = data["results"]
    assert row["config"] == "ekf-dpr" and row["particles"] == 1
    assert row["metrics"]["convergence_s"] < 300
    assert row["metrics"]["max_error_pct"] < 2.0
    assert row["model_mismatch_share"] == 0.0  # the data come from the model itself


def test_rest_checks_are_counted(files, tmp_path, capsys):
    """5 min at rest at the OCV of 90 %, the estimator started at 15 %: the JSON counts
    the rest checks by outcome; the table names the ones that changed the SOC."""
    _, cell_path = files
    cell = small_cell()
    t = np.arange(3000) * 0.1
    ocv = float(np.interp(0.9, cell.soc_axis, cell.ocv_v))
    rested = Recording(t, np.zeros_like(t), np.full_like(t, ocv), np.full_like(t, 0.9))
    write_csv(rested, tmp_path / "rested.csv")
    args = ["evaluate", "--csv", str(tmp_path / "rested.csv"), "--cell", str(cell_path),
            "--soc0-est", "0.15", "--config", "ekpf-dpr", "--hold", "60"]
    assert main([*args, "--json"]) == 0
    [row] = json.loads(capsys.readouterr().out)["results"]
    counts = row["rest_checks"]
    # the first voltage already moves the estimate near 90 % (no contradiction); the full
    # checks at 120 and 240 s narrow it (the test cell's OCV rises 2 mV per % there)
    assert counts == {"restart": 0, "narrow": 2, "agree": 0}
    assert main(args) == 0
    out = capsys.readouterr().out
    changed = counts["restart"] + counts["narrow"]
    assert (f"restarted / narrowed the SOC: ekpf-dpr {counts['restart']} / "
            f"{counts['narrow']} times" in out) == (changed > 0)


def test_model_mismatch_is_reported(files, tmp_path, capsys):
    csv, cell = files
    rec = load_recording(str(csv))
    # 0.25 V more than the model can explain from 3 min on: an aged or wrong cell
    shifted = Recording(rec.time_s, rec.current_a,
                        rec.voltage_v + np.where(rec.time_s >= 180.0, 0.25, 0.0), rec.soc_true)
    write_csv(shifted, tmp_path / "shifted.csv")
    assert main(["evaluate", "--csv", str(tmp_path / "shifted.csv"), "--cell", str(cell),
                 "--soc0-est", "0.15", "--config", "ekf-dpr", "--hold", "60"]) == 0
    out = capsys.readouterr().out
    share = float(out.split("flagged on: ekf-dpr ")[1].split(" %")[0])
    assert 50.0 < share <= 70.0  # soon after 180 s, never before (420 of 600 s is 70 %)


def test_current_sensor_calibration_undoes_offset_and_gain(files, tmp_path, capsys):
    """A recording read through a sensor with +0.5 A offset and +2 % gain scores exactly as
    the clean one once --current-offset-a/--current-gain describe that sensor."""
    csv, cell = files
    rec = load_recording(str(csv))
    write_csv(Recording(rec.time_s, 1.02 * rec.current_a + 0.5, rec.voltage_v, rec.soc_true),
              tmp_path / "sensor.csv")

    def soc_error(path, *extra):
        assert main(["evaluate", "--csv", str(path), "--cell", str(cell), "--soc0-est",
                     "0.15", "--config", "ekf-dpr", "--hold", "60", "--json", *extra]) == 0
        return json.loads(capsys.readouterr().out)["results"][0]["metrics"]["mean_error_pct"]

    clean = soc_error(csv)
    assert soc_error(tmp_path / "sensor.csv") > clean + 0.1  # uncalibrated: off
    assert soc_error(tmp_path / "sensor.csv", "--current-offset-a", "0.5",
                     "--current-gain", "1.02") == pytest.approx(clean, abs=1e-6)
    assert main(["evaluate", "--csv", str(csv), "--cell", str(cell),
                 "--current-gain", "0"]) == 2
    assert "--current-gain must be in [0.5, 2.0]" in capsys.readouterr().err


def test_plot_is_written(files, tmp_path):
    csv, cell = files
    png = tmp_path / "fig.png"
    assert main(["evaluate", "--csv", str(csv), "--cell", str(cell), "--config", "ekf-dpr",
                 "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_without_matplotlib_names_the_extra(files, tmp_path):
    csv, cell = files
    code = ("import sys; sys.modules['matplotlib'] = None; from bms_node.cli import main; "
            f"sys.exit(main(['evaluate', '--csv', {str(csv)!r}, '--cell', {str(cell)!r}, "
            f"'--config', 'ekf-dpr', '--plot', {str(tmp_path / 'x.png')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "'plot' extra" in proc.stderr


@pytest.mark.parametrize(("args", "message"), [
    (["--config", "ekf-nope"], "known names"),
    (["--cell", "missing.yaml"], "missing.yaml: no such file"),
    (["--csv", "missing.csv"], "missing.csv: no such file"),
])
def test_bad_input_is_a_clear_error(files, capsys, args, message):
    csv, cell = files
    base = {"--csv": str(csv), "--cell": str(cell)}
    for key, value in zip(args[::2], args[1::2], strict=True):
        base[key] = value
    argv = ["evaluate"] + [x for kv in base.items() for x in kv]
    if "--config" in base:
        argv = ["evaluate", "--csv", base["--csv"], "--cell", base["--cell"],
                "--config", base["--config"]]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_load_recording_rejects_unknown_format(tmp_path):
    path = tmp_path / "run.xyz"
    path.write_text("x")
    with pytest.raises(RecordingError, match=r"run\.xyz: unsupported input format"):
        load_recording(path)


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is not None,
                    reason="asammdf installed: .mf4 is read")
def test_mf4_without_asammdf_says_what_to_install(tmp_path):
    path = tmp_path / "run.mf4"
    path.write_bytes(b"MDF     4.10")
    with pytest.raises(RecordingError, match=r"run\.mf4: reading \.mf4 needs .*asammdf"):
        load_recording(path)


def test_csv_gz_input_loads_like_csv(files, tmp_path):
    csv, _ = files
    packed = tmp_path / "run.csv.gz"
    packed.write_bytes(gzip.compress(csv.read_bytes()))
    plain, got = load_recording(str(csv)), load_recording(str(packed))
    np.testing.assert_array_equal(got.voltage_v, plain.voltage_v)
    with pytest.raises(RecordingError, match=r"unsupported input format '\.gz'"):
        load_recording(str(tmp_path / "run.txt.gz"))


HOSTILE_CSVS = {
    "header only": b"time_s,current_a,voltage_v\n",
    "not UTF-8": b"time_s,current_a,voltage_v\n0,1,3.3\xff\n",
    "a very long line": b"time_s,current_a,voltage_v\n0,1," + b"3" * (2 << 20) + b"\n",
    "1e308 values": b"time_s,current_a,voltage_v\n0,1e308,3.3\n0.1,1,3.3\n",
    "1e300 time step": b"time_s,current_a,voltage_v\n0,1,3.3\n1e300,1,3.3\n",
    "soc_true 1.5": b"time_s,current_a,voltage_v,soc_true\n0,1,3.3,1.5\n0.1,1,3.3,1.5\n",
    "negative voltage": b"time_s,current_a,voltage_v\n0,1,-3.3\n0.1,1,3.3\n",
    "duplicate columns": b"time_s,current_a,voltage_v,voltage_v\n0,1,3.3,3.2\n",
    "a directory": None,
    # issue 23: tracebacks before (the estimator's dt limit), a value read as 33 V
    "an 85 800 s time step": b"time_s,current_a,voltage_v\n0,1,3.3\n85800,1,3.3\n",
    "3_3": b"time_s,current_a,voltage_v\n0,1,3.3\n0.1,1,3_3\n",
}


@pytest.mark.parametrize("case", [*HOSTILE_CSVS, "--band nan", "--hold inf",
                                  "--soc0-est nan", "--plot into a missing directory"])
def test_hostile_input_is_one_line_and_exit_2(files, tmp_path, capsys, case):
    csv, cell = files
    argv = ["evaluate", "--csv", str(csv), "--cell", str(cell), "--config", "ekf-dpr"]
    if case in HOSTILE_CSVS:
        bad = tmp_path / "x.csv"
        if HOSTILE_CSVS[case] is None:
            bad.mkdir()
        else:
            bad.write_bytes(HOSTILE_CSVS[case])
        argv[2] = str(bad)
    elif case.startswith("--plot"):
        argv += ["--plot", str(tmp_path / "missing" / "p.png")]
    else:
        argv += case.split()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    named = case.split()[0] if case.startswith("--") else "x.csv"
    assert named in err


def test_a_cell_file_that_is_not_utf8_is_one_line_naming_it(files, tmp_path, capsys):
    csv, _ = files
    cell = tmp_path / "latin1.yaml"
    cell.write_bytes(b"name: caf\xe9\n")
    assert main(["evaluate", "--csv", str(csv), "--cell", str(cell), "--config",
                 "ekf-dpr"]) == 2
    err = capsys.readouterr().err
    assert err == f"bms-node evaluate: {cell}: not UTF-8 text (byte 9)\n"


def test_exit_status_of_a_real_process(tmp_path):
    """The status the shell sees (a subprocess): a data error is 2, not a traceback's 1;
    so is an unknown demo profile (it used to exit 0)."""
    (tmp_path / "x.csv").write_bytes(b"\xef\xbb\xbftime_s,current_a,voltage_v\n")
    for argv, words in ((["evaluate", "--csv", str(tmp_path / "x.csv")], "header only"),
                        (["demo", "--profile", "nosuch"], "unknown profile")):
        proc = subprocess.run([sys.executable, "-m", "bms_node", *argv], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert words in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("truth", [True, False])
def test_trace_has_every_sample_of_every_config(files, tmp_path, capsys, truth):
    csv_path, cell = files
    rec = load_recording(str(csv_path))
    if not truth:
        write_csv(Recording(rec.time_s, rec.current_a, rec.voltage_v), tmp_path / "bare.csv")
        csv_path = tmp_path / "bare.csv"
    out = tmp_path / "trace.csv"
    assert main(["evaluate", str(csv_path), "--cell", str(cell), "--soc0-est", "0.55",
                 "--config", "ekf-dpr", "--config", "ekf-thevenin", "--json",
                 "--trace", str(out)]) == 0
    results = {r["config"]: r for r in json.loads(capsys.readouterr().out)["results"]}
    with out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    expected = ["config", "time_s", "dt_s", "soc", "soc_std", "up_v", "wp", "innovation_v",
                "model_mismatch_v", "status", *(["soc_true"] if truth else [])]
    assert list(rows[0]) == expected
    assert len(rows) == 2 * len(rec)
    for name in ("ekf-dpr", "ekf-thevenin"):
        mine = [r for r in rows if r["config"] == name]
        np.testing.assert_allclose([float(r["time_s"]) for r in mine], rec.time_s, atol=1e-9)
        assert float(mine[-1]["soc"]) == pytest.approx(results[name]["final_soc"], abs=1e-9)
        assert {r["status"] for r in mine} <= {"CONVERGING", "TRACKING"}
        assert mine[-1]["status"] == "TRACKING" and mine[0]["status"] == "CONVERGING"
    if truth:
        np.testing.assert_allclose([float(r["soc_true"]) for r in rows[:len(rec)]],
                                   rec.soc_true, atol=1e-9)


def test_trace_into_a_missing_directory_fails_before_the_run(files, tmp_path, capsys):
    csv_path, cell = files
    assert main(["evaluate", str(csv_path), "--cell", str(cell), "--trace",
                 str(tmp_path / "no" / "t.csv")]) == 2
    assert "--trace" in capsys.readouterr().err


def test_signal_map_needs_a_log(capsys):
    assert main(["evaluate", "--profile", "udds", "--signal-map", "m.yaml"]) == 2
    assert "give the log" in capsys.readouterr().err


def test_unsorted_csv_time_names_row_and_values(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("time_s,current_a,voltage_v\n0,1,3.3\n0.1,1,3.3\n0.1,1,3.3\n")
    with pytest.raises(RecordingError, match=r"t\.csv: time_s not strictly increasing at row "
                                             r"4 \(0\.1 s after 0\.1 s\)"):
        load_recording(path)


def test_without_truth_the_table_says_the_final_soc(files, tmp_path, capsys):
    csv_path, cell = files
    rec = load_recording(str(csv_path))
    write_csv(Recording(rec.time_s, rec.current_a, rec.voltage_v), tmp_path / "bare.csv")
    argv = ["evaluate", str(tmp_path / "bare.csv"), "--cell", str(cell), "--config", "ekf-dpr"]
    assert main([*argv, "--json"]) == 0
    [row] = json.loads(capsys.readouterr().out)["results"]
    assert main(argv) == 0
    assert (f"final SOC: ekf-dpr {100 * row['final_soc']:.2f} % ± "
            f"{100 * row['final_soc_std']:.2f}") in capsys.readouterr().out
