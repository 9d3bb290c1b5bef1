"""``bms-node fleet`` on real dask.distributed clusters: a LocalCluster of 2 worker
processes, and a ``dask scheduler`` with a ``dask worker`` started as subprocesses.

The fleet: three vehicles' simulated drives of 400 s (a recording CSV, a .csv.gz, a
foreign-bus .asc decoded with its signal map and DBC, a 3-cell pack's candump log) and two
broken inputs (a file that is no recording, the .asc with the wrong DBC), described by a
YAML manifest. Every summary row must equal ``bms-node evaluate --json`` on its log.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import sys
from pathlib import Path

import can
import cantools
import pyarrow.parquet as pq
import pytest
import yaml
from distributed import Client

from bms_node import resources
from bms_node.can.pack_codec import PackCodec
from bms_node.cli import main
from bms_node.fleet.task import METRIC_KEYS
from bms_node.recording import write_csv
from sim import pack as sim_pack
from sim.cell import load_params
from sim.fleet import BUSES
from sim.node import SeriesPackNode
from sim.scenario import make_recording

from processes import free_port, wait_for

SAMPLES = 4000  # 400 s at 10 Hz
HOLD = "60"
PACK_CELLS = 3
# a foreign bus layout of the synthetic fleet (a 4s2p pack, discharge-positive current)
FOREIGN = BUSES["asc-4s2p"]
SUMMARY_FIGURES = ("final_soc", "final_soc_std", "model_mismatch_share")


class NoBus:
    def send(self, *_):
        raise AssertionError("no bus here")


def write_foreign_asc(path: Path, dbc: Path) -> None:
    """A 4s2p pack's drive on a foreign bus (the signal map's layout), as a Vector .asc."""
    rec = make_recording("us06", soc0=0.6, seed=2).slice(0, SAMPLES)
    meas = cantools.database.load_file(str(dbc)).get_message_by_name("BATT_PackStatus")
    with can.Logger(str(path)) as writer:
        for k, (i, v) in enumerate(zip(rec.current_a.tolist(), rec.voltage_v.tolist(),
                                       strict=True)):
            data = meas.encode({"PackCurrent": round(-2 * i * 1000), "PackVoltage": 4 * v})
            writer.on_message_received(can.Message(
                timestamp=1e9 + 0.1 * k, arbitration_id=meas.frame_id & 0x1FFFFFFF,
                is_extended_id=True, data=data, channel=1))


def write_pack_log(path: Path) -> None:
    """bms-sim --cells 3's frames (measurement, cell voltages, truths) as a candump log."""
    cells = sim_pack.draw_cells(PACK_CELLS, 0.5, seed=5)
    rec = sim_pack.simulate_pack("udds", cells, seed=5, samples=SAMPLES)
    node = SeriesPackNode(NoBus(), PackCodec(PACK_CELLS), rec,
                          load_params().capacity_ah * cells.capacity_factor)
    with can.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for k in range(SAMPLES):
            for j, frame in enumerate(node.frames(k)):
                frame.timestamp = 1e9 + 0.1 * k + 1e-5 * j
                frame.channel = "vcan0"
                writer.on_message_received(frame)


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory) -> Path:
    """logs/ (v1: a.csv, b.csv.gz, broken.csv; v2: foreign.asc, wrong.asc; v3: pack.log)
    and manifest.yaml (vehicle V2's map and DBC, V3's cells, a start SOC for b)."""
    root = tmp_path_factory.mktemp("fleet")
    logs = root / "logs"
    for vehicle in ("v1", "v2", "v3"):
        (logs / vehicle).mkdir(parents=True)
    write_csv(make_recording("us06", soc0=0.6, seed=2).slice(0, SAMPLES), logs / "v1/a.csv")
    write_csv(make_recording("hwfet", soc0=0.55, seed=3).slice(0, SAMPLES), root / "b.csv")
    (logs / "v1/b.csv.gz").write_bytes(gzip.compress((root / "b.csv").read_bytes()))
    (logs / "v1/broken.csv").write_text("not,a,recording\n1,2,3\n")
    (root / "vehicle.dbc").write_text(FOREIGN.dbc)
    (root / "map.yaml").write_text(FOREIGN.signal_map)
    write_foreign_asc(logs / "v2/foreign.asc", root / "vehicle.dbc")
    (logs / "v2/wrong.asc").write_bytes((logs / "v2/foreign.asc").read_bytes()[:-1])
    write_pack_log(logs / "v3/pack.log")
    manifest = [
        {"log": "logs/v1/b.csv.gz", "soc0_est": 0.6},
        {"log": "logs/v2/foreign.asc", "vehicle": "V2", "signal_map": "map.yaml",
         "dbc": "vehicle.dbc"},
        {"log": "logs/v2/wrong.asc", "vehicle": "V2", "signal_map": "map.yaml",
         "dbc": str(resources.dbc_path())},
        {"log": "logs/v3/pack.log", "vehicle": "V3", "cells": PACK_CELLS},
    ]
    (root / "manifest.yaml").write_text(yaml.safe_dump({"logs": manifest}))
    return root


def fleet(root: Path, out: Path, *extra: str) -> int:
    return main(["fleet", str(root / "logs"), "--out", str(out), "--manifest",
                 str(root / "manifest.yaml"), "--hold", HOLD, *extra])


def summary(out: Path) -> dict[str, dict]:
    return {Path(r["input"]).name: r for r in pq.read_table(out / "summary.parquet").to_pylist()}


@pytest.fixture(scope="module")
def local_run(fleet_dir, tmp_path_factory) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("out")
    return out, fleet(fleet_dir, out, "--workers", "2")


def test_summary_has_a_row_per_input_and_the_failed_ones_say_why(fleet_dir, local_run):
    out, code = local_run
    assert code == 1  # some logs failed
    rows = summary(out)
    assert set(rows) == {"a.csv", "b.csv.gz", "broken.csv", "foreign.asc", "wrong.asc",
                         "pack.log"}
    failed = {name for name, r in rows.items() if r["status"] == "failed"}
    assert failed == {"broken.csv", "wrong.asc"}
    assert "missing column" in rows["broken.csv"]["reason"]
    assert "BATT_PackStatus" in rows["wrong.asc"]["reason"]
    assert {r["vehicle"] for r in rows.values()} == {"v1", "V2", "V3"}
    assert rows["pack.log"]["cells"] == PACK_CELLS and rows["pack.log"]["has_truth"]
    for name, r in rows.items():
        path = next((fleet_dir / "logs").rglob(name))
        assert r["input_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert r["code_version"].startswith("0.1.0+")
        if r["status"] == "ok":
            assert r["reason"] is None and not r["reused"]
            assert r["trace"] == f"traces/vehicle={r['vehicle']}/{r['input_sha256']}.parquet"
            trace = pq.read_table(out / r["trace"])
            assert trace.num_rows == r["samples"]
    assert rows["a.csv"]["convergence_s"] is not None  # some converge, some never do
    assert rows["b.csv.gz"]["has_truth"] and rows["b.csv.gz"]["convergence_s"] is None
    status = pq.read_table(out / rows["a.csv"]["trace"]).column("status").to_pylist()
    assert set(status) <= {"CONVERGING", "TRACKING", "MODEL_MISMATCH"}
    report = (out / "report.md").read_text()
    assert "6 inputs from 3 vehicles: 4 ok, 2 failed" in report and "wrong.asc" in report
    assert (out / "report.png").stat().st_size > 10_000


def evaluate_json(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert main(["evaluate", *argv, "--hold", HOLD, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_summary_equals_evaluate_json_bit_for_bit(fleet_dir, local_run, capsys):
    rows = summary(local_run[0])
    logs = fleet_dir / "logs"
    single = {"a.csv": [], "b.csv.gz": ["--soc0-est", "0.6"],
              "foreign.asc": ["--signal-map", str(fleet_dir / "map.yaml"), "--dbc",
                              str(fleet_dir / "vehicle.dbc")]}
    for name, flags in single.items():
        [res] = evaluate_json(capsys, str(next(logs.rglob(name))), "--config", "ekpf-dpr",
                              *flags)["results"]
        row = rows[name]
        expected = res["metrics"] or dict.fromkeys(METRIC_KEYS)  # None without a true SOC
        assert {k: row[k] for k in METRIC_KEYS} == expected, name
        assert row["has_truth"] == (res["metrics"] is not None)
        assert {k: row[k] for k in SUMMARY_FIGURES} == {k: res[k] for k in SUMMARY_FIGURES}
        assert {k: row[f"rest_{k}"] for k in res["rest_checks"]} == res["rest_checks"]
    pack = evaluate_json(capsys, str(logs / "v3/pack.log"), "--cells", str(PACK_CELLS))
    row = rows["pack.log"]
    assert {k: row[k] for k in pack["pack_metrics"]} == pack["pack_metrics"]
    assert (row["final_soc"], row["final_min_cell"], row["samples"]) == (
        pack["final_pack_soc"], pack["final_min_cell"], pack["samples"])


def test_rerun_reuses_what_is_done_and_retries_the_failed(fleet_dir, local_run, capsys):
    out, _ = local_run
    before = summary(out)
    stamps = {p: p.stat().st_mtime_ns for p in (out / "traces").rglob("*.parquet")}
    capsys.readouterr()
    assert fleet(fleet_dir, out, "--workers", "2") == 1
    printed = capsys.readouterr().out
    assert "4 reused from an earlier run" in printed and "2 run" in printed
    after = summary(out)
    for name, row in after.items():
        assert row["reused"] == (row["status"] == "ok")
        assert {**row, "reused": False} == {**before[name], "reused": False}
    assert {p: p.stat().st_mtime_ns for p in (out / "traces").rglob("*.parquet")} == stamps


def test_external_scheduler_and_workers(fleet_dir, local_run, tmp_path, spawn_process,
                                        run_process):
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    scheduler = spawn_process([*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], cwd=tmp_path)
    worker = spawn_process([*dask, "worker", address, "--nworkers", "2", "--nthreads", "1",
                            "--no-dashboard"], cwd=tmp_path)

    def ready() -> bool:
        try:
            with Client(address, timeout="2s") as client:
                client.wait_for_workers(2, timeout=5)
            return True
        except (OSError, TimeoutError):
            return False

    wait_for(ready, 60, "a dask scheduler with 2 workers", [scheduler, worker])
    out = tmp_path / "out"
    proc = run_process([sys.executable, "-m", "bms_node", "fleet",
                        str(fleet_dir / "logs/v1"), "--out", str(out), "--scheduler",
                        address, "--hold", HOLD, "--progress-every", "1"],
                       timeout_s=120, check=False)
    assert proc.returncode == 1, proc.stderr  # broken.csv
    assert "on 2 Dask workers of tcp://127.0.0.1" in proc.stdout
    assert "fleet: 3/3 logs done, 1 failed" in proc.stdout
    rows = summary(out)
    local = summary(local_run[0])
    assert rows["a.csv"]["status"] == "ok" and rows["broken.csv"]["status"] == "failed"
    assert rows["a.csv"]["convergence_s"] == local["a.csv"]["convergence_s"]
    assert rows["a.csv"]["final_soc"] == local["a.csv"]["final_soc"]
