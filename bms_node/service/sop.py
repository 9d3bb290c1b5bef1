"""The state of power off the node's cycle: one worker thread computes the limits
(:func:`bms_node.estimation.power.limits`) from a copy of the kernel's state, and the cycle
sends the newest finished ones.

A computation costs several ms to tens of ms (one cell about 7 ms here, 96 cells about
14 ms; a slow CPU several times that), a kernel step well under 1 ms: in the cycle it would
delay every sample's frames once a second. Here the cycle only takes a snapshot (the
filter's view, every array copied: the kernel goes on changing its own in place while the
worker reads the copy) when the bus is idle and hands it to the worker; a result older than
``max_age_s`` (counted from its snapshot) is not sent.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from typing import Any

import numpy as np

from bms_node.estimation import power
from bms_node.service.logs import RateLimitedLog

log = logging.getLogger(__name__)

#: a new computation starts at most this often (s of wall time), one at a time
POWER_PERIOD_S = 1.0

#: a computation of the limits, safe to run on another thread
Computation = Callable[[], power.PowerLimits]
#: takes a snapshot now (on the caller's thread) and returns its computation
Snapshot = Callable[[], Computation]


def kernel_snapshot(estimator: power.PowerSource) -> Snapshot:
    """Snapshots of ``estimator`` (:func:`bms_node.estimation.power.of`, its view copied)."""
    def take() -> Computation:
        return partial(power.limits, estimator.cell, frozen(estimator.power_view()),
                       estimator.config.power)
    return take


def frozen(view: power.FilterView) -> power.FilterView:
    """``view`` with every array copied and read-only (the kernel's own may be in it)."""
    arrays: dict[str, Any] = {}
    for f in dataclasses.fields(view):
        value = getattr(view, f.name)
        if isinstance(value, np.ndarray):
            value = np.array(value, dtype=float)
            value.flags.writeable = False
            arrays[f.name] = value
    return dataclasses.replace(view, **arrays)


def finite(limits: power.PowerLimits) -> bool:
    """All the published numbers of ``limits`` finite (the frames cannot carry others)."""
    return all(bool(np.all(np.isfinite(a))) for a in (
        limits.pack_charge_current_a, limits.pack_discharge_current_a,
        limits.charge_power_w, limits.discharge_power_w))


class PowerFeed:
    """The newest state of power, computed on one worker thread.

    :param snapshot: called on the caller's thread by :meth:`start`.
    :param max_age_s: a result older than this (s since its snapshot) is not :meth:`current`.
    :param period_s: a new computation starts at most this often (s).
    """

    def __init__(self, snapshot: Snapshot, max_age_s: float,
                 period_s: float = POWER_PERIOD_S) -> None:
        self._snapshot = snapshot
        self.max_age_s = max_age_s
        self.period_s = period_s
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="state-of-power")
        self._pending: Future[power.PowerLimits] | None = None
        self._pending_at_s = -math.inf  # the pending (or last) computation's snapshot time
        self._latest: power.PowerLimits | None = None
        self._latest_at_s = -math.inf
        self.computed = 0  # finished computations (results and failures)
        self._log = RateLimitedLog(log)

    def start(self, now_s: float) -> bool:
        """Take a snapshot and start its computation if none is under way and ``period_s``
        has passed since the last one's snapshot; whether it started."""
        self._collect()
        if self._pending is not None or now_s - self._pending_at_s < self.period_s:
            return False
        self._pending = self._executor.submit(self._snapshot())
        self._pending_at_s = now_s
        return True

    def current(self, now_s: float) -> power.PowerLimits | None:
        """The newest finished limits, or None: none yet, or older than ``max_age_s``."""
        self._collect()
        if now_s - self._latest_at_s > self.max_age_s:
            return None
        return self._latest

    def drop(self) -> None:
        """Forget the results, the one under way too (the state they describe is gone: a
        failed step); the next :meth:`start` is not held back by the period."""
        if self._pending is not None:
            self._pending.cancel()
        self._pending = None
        self._pending_at_s = -math.inf
        self._latest, self._latest_at_s = None, -math.inf

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the computation under way; whether none is left."""
        pending = self._pending
        if pending is not None:
            try:
                pending.exception(timeout=timeout_s)
            except TimeoutError:
                return False
        self._collect()
        return self._pending is None

    def close(self) -> None:
        """Stop the worker (a computation under way is left to finish, unused)."""
        self._executor.shutdown(wait=False, cancel_futures=True)

    def _collect(self) -> None:
        """Take the pending computation's result once it is done (a failure is logged,
        rate-limited, and leaves the older result to age out)."""
        pending = self._pending
        if pending is None or not pending.done() or pending.cancelled():
            return
        self._pending = None
        self.computed += 1
        exc = pending.exception()
        if exc is None:
            limits = pending.result()
            if finite(limits):
                self._latest, self._latest_at_s = limits, self._pending_at_s
                return
            exc = FloatingPointError(f"non-finite limits {limits.pack_charge_current_a}, "
                                     f"{limits.pack_discharge_current_a} A")
        self._log.warning("power", f"state of power not computed: {exc!r}", self._pending_at_s)
