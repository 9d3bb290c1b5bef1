"""A worker killed mid-run (SIGKILL): a ``dask scheduler`` and two ``dask worker`` processes
(no nanny, so the killed process is the worker itself) on loopback, ``bms-node fleet
--scheduler`` over 20 synthetic logs from :mod:`sim.fleet`, and one worker killed while it
runs a log. Dask reschedules the killed worker's tasks: every log ends in the summary
exactly once. With the scheduler's ``allowed-failures`` at 0, a log whose worker died is
one that killed more workers than allowed: it is a failed row (KilledWorker), and the
run still ends."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from distributed import Client

from sim.fleet import write_fleet

from processes import free_port, wait_for

LOGS = 20
SAMPLES = 600  # 60 s at 10 Hz


@pytest.fixture(scope="module")
def fleet_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("killfleet")
    write_fleet(root, LOGS, SAMPLES, seed=7)
    return root


def start_cluster(tmp_path: Path, spawn_process, allowed_failures: int
                  ) -> tuple[str, dict[str, object]]:
    """A scheduler and workers wA, wB; returns the address and the workers' processes."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    env = {**os.environ,
           "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": str(allowed_failures)}
    logs = {name: (tmp_path / f"{name}.log").open("w") for name in ("sched", "wA", "wB")}
    scheduler = spawn_process([*dask, "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], cwd=tmp_path, env=env,
                              stdout=logs["sched"], stderr=logs["sched"])
    workers = {name: spawn_process([*dask, "worker", address, "--no-nanny", "--nthreads",
                                    "1", "--name", name, "--no-dashboard"], cwd=tmp_path,
                                   stdout=logs[name], stderr=logs[name])
               for name in ("wA", "wB")}

    def ready() -> bool:
        try:
            with Client(address, timeout="2s") as client:
                client.wait_for_workers(2, timeout=5)
            return True
        except (OSError, TimeoutError):
            return False

    wait_for(ready, 60, "a dask scheduler with 2 workers", [scheduler, *workers.values()])
    return address, workers


@pytest.mark.parametrize("allowed_failures", [3, 0])
def test_a_killed_worker_loses_no_log(fleet_root, tmp_path, spawn_process, allowed_failures):
    address, workers = start_cluster(tmp_path, spawn_process, allowed_failures)
    out = tmp_path / "out"
    printed = tmp_path / "fleet.out"
    with printed.open("w") as fh:
        fleet = spawn_process([sys.executable, "-m", "bms_node", "fleet", "--manifest",
                               str(fleet_root / "manifest.csv"), "--out", str(out),
                               "--scheduler", address, "--hold", "30",
                               "--progress-every", "1"], stdout=fh, stderr=fh)
    wait_for(lambda: "fleet: 3/20 logs done" in printed.read_text(), 120,
             "three logs done", [fleet])
    with Client(address, timeout="5s") as client:
        target = next(a for a, w in client.scheduler_info(n_workers=-1)["workers"].items()
                      if w["name"] == "wA")
        wait_for(lambda: client.processing().get(target), 30, "wA running a log", [fleet])
        workers["wA"].kill()  # SIGKILL, mid-task
        workers["wA"].wait(timeout=10)
    assert fleet.wait(timeout=300) == (0 if allowed_failures else 1), printed.read_text()
    rows = pq.read_table(out / "summary.parquet").to_pylist()
    manifest = {str((fleet_root / line.split(",")[0]).absolute())
                for line in (fleet_root / "manifest.csv").read_text().splitlines()[1:]}
    assert sorted(r["input"] for r in rows) == sorted(manifest)  # each exactly once
    failed = [r for r in rows if r["status"] != "ok"]
    if allowed_failures:
        assert not failed
    else:
        assert 1 <= len(failed) <= 2  # the task(s) wA held when it died
        assert all("KilledWorker" in r["reason"] for r in failed), failed
    traces = sorted((out / "traces").rglob("*.parquet"))
    assert len(traces) == LOGS - len(failed)
    assert f"fleet: {LOGS - len(failed)} ok, {len(failed)} failed" in printed.read_text()


def test_an_interrupted_run_keeps_its_rows_and_a_rerun_resumes(fleet_root, tmp_path,
                                                                spawn_process, run_process):
    out = tmp_path / "out"
    printed = tmp_path / "fleet.out"
    argv = [sys.executable, "-m", "bms_node", "fleet", "--manifest",
            str(fleet_root / "manifest.csv"), "--out", str(out), "--workers", "1",
            "--hold", "30", "--progress-every", "1"]
    with printed.open("w") as fh:
        fleet = spawn_process(argv, stdout=fh, stderr=fh)
    wait_for(lambda: "fleet: 4/20 logs done" in printed.read_text(), 120, "four logs done",
             [fleet])
    fleet.send_signal(signal.SIGINT)
    assert fleet.wait(timeout=60) == 130, printed.read_text()
    assert "interrupted with" in printed.read_text()
    assert not (out / "summary.parquet").exists()
    partial = [json.loads(line) for line in (out / "summary.partial.jsonl").read_text()
               .splitlines()]
    assert len(partial) >= 4 and all(r["status"] == "ok" for r in partial)
    assert len({r["input"] for r in partial}) == len(partial)
    rerun = run_process(argv, timeout_s=300)
    reused = int(rerun.stdout.split(" reused from an earlier run")[0].split()[-1])
    assert reused >= len(partial), rerun.stdout
    rows = pq.read_table(out / "summary.parquet").to_pylist()
    assert len({r["input"] for r in rows}) == LOGS and all(r["status"] == "ok" for r in rows)
    assert {r["input"] for r in rows if r["reused"]} >= {r["input"] for r in partial}
    assert not (out / "summary.partial.jsonl").exists()
