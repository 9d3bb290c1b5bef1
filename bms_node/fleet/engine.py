"""Where the fleet's tasks run: a dask.distributed cluster, local or given by address."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TextIO

import dask
from distributed import Client, LocalCluster, as_completed, progress

from bms_node.fleet.task import LogSpec, failed_row, run_log


def machine_workers() -> int:
    """Worker processes of the default local cluster: one per core this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def worker_count(client: Client) -> int:
    """Workers the scheduler has now."""
    return len(client.scheduler_info(n_workers=-1)["workers"])


@contextmanager
def connect(scheduler: str | None, workers: int | None) -> Iterator[tuple[Client, str]]:
    """A client and what it is connected to: the scheduler at ``scheduler``
    (``tcp://host:8786``; default Dask's ``scheduler-address`` setting, e.g.
    ``DASK_SCHEDULER_ADDRESS``), or else a new local cluster of ``workers``
    single-threaded processes (default :func:`machine_workers`: the estimator holds the
    GIL, so processes, not threads)."""
    address = scheduler or dask.config.get("scheduler-address", None)
    if address is not None:
        with Client(address) as client:
            yield client, address
        return
    with LocalCluster(n_workers=workers or machine_workers(), threads_per_worker=1,
                      processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        yield client, "a local cluster"


def run(client: Client, specs: Sequence[LogSpec], out: TextIO, every: int,
        bar: bool, rows_out: TextIO | None = None) -> list[dict[str, Any]]:
    """Run :func:`~bms_node.fleet.task.run_log` on every spec as pure tasks; return the
    rows in the specs' order. Progress: Dask's bar if ``bar``, else a line on ``out`` per
    ``every`` logs done. Each row is also written to ``rows_out`` (a JSON line, flushed)
    as its log completes. A task that raised (a bug: input errors are already failed rows),
    or whose workers kept dying (Dask reschedules it up to
    ``distributed.scheduler.allowed-failures`` times, then gives up with KilledWorker), is a
    failed row."""
    futures = client.map(run_log, specs, pure=True)
    index = {f.key: k for k, f in enumerate(futures)}
    rows: list[dict[str, Any]] = [{} for _ in specs]
    if bar:
        progress(futures)
    failed = 0
    for done, (future, result) in enumerate(
            as_completed(futures, with_results=True, raise_errors=False), start=1):
        k = index[future.key]
        if future.status == "finished":
            rows[k] = result
        else:
            rows[k] = failed_row(specs[k], f"task error: {type(result).__name__}: {result}")
        failed += rows[k]["status"] != "ok"
        if rows_out is not None:
            rows_out.write(json.dumps(rows[k]) + "\n")
            rows_out.flush()
        if not bar and (done % every == 0 or done == len(specs)):
            print(f"fleet: {done}/{len(specs)} logs done, {failed} failed", file=out,
                  flush=True)
    return rows
