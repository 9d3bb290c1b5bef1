"""The ``bms-node run`` daemon: bus ↔ :class:`EstimatorNode` on one asyncio event loop.

Receive is event-driven: a python-can :class:`can.Notifier` bound to the loop (on socketcan
the socket's file descriptor is watched by the loop, no reader thread, no polling) calls
:meth:`EstimatorNode.on_frame` for every frame that passed the kernel filter. A watchdog
coroutine on absolute monotonic deadlines calls :meth:`EstimatorNode.on_tick` every
``watchdog_period_s``. Both run on the loop's thread, so the node needs no locks.
SIGINT/SIGTERM stop the loop; the notifier is stopped and the bus shut down.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable

import can

from bms_node.can.bus import open_bus
from bms_node.can.codec import MEASUREMENT, BmsCodec
from bms_node.service.config import NodeConfig
from bms_node.service.logs import RateLimitedLog
from bms_node.service.node import Estimator, EstimatorNode

log = logging.getLogger(__name__)


class Daemon:
    """Owns the bus, the notifier and the node for one run.

    :param make_estimator: builds the estimator (called once, before the bus is opened).
    """

    def __init__(self, cfg: NodeConfig, make_estimator: Callable[[], Estimator]) -> None:
        self.cfg = cfg
        self.codec = BmsCodec(cfg.dbc)
        self.estimator = make_estimator()
        self.node: EstimatorNode | None = None
        self.bus: can.BusABC | None = None
        self._send_log = RateLimitedLog(log)
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_requested = False

    def stop(self) -> None:
        """Ask the daemon to finish; safe from any thread and from signal handlers."""
        self._stop_requested = True
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    def run(self) -> int:
        """Open the bus, serve until stopped, shut down. Returns the exit status."""
        bus_cfg = self.cfg.bus
        self.bus = open_bus(bus_cfg.interface, bus_cfg.channel,
                            [self.codec.frame_id(MEASUREMENT)])
        log.info("listening on %s %s for %s (0x%X); estimator %s, cell %s",
                 bus_cfg.interface, bus_cfg.channel, MEASUREMENT,
                 self.codec.frame_id(MEASUREMENT), self.cfg.estimator, self.cfg.cell)
        try:
            asyncio.run(self._serve())
        finally:
            self.bus.shutdown()
        if self.node is not None:
            log.info("stopped: %s", self.node.summary())
        return 0

    async def _serve(self) -> None:
        loop = self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self._stop_requested:
            self._stop.set()
        handle_signals = threading.current_thread() is threading.main_thread()
        if handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self.stop)
        self.node = EstimatorNode(self.estimator, self.codec, self.cfg, time.monotonic())
        notifier = can.Notifier(self.bus, [self._on_frame], loop=loop)
        try:
            await self._watchdog()
        finally:
            notifier.stop()
            self._loop = None
            if handle_signals:
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)

    async def _watchdog(self) -> None:
        """Tick on absolute deadlines (no drift); skip ticks missed while the loop was busy."""
        assert self._stop is not None and self.node is not None
        period = self.cfg.timing.watchdog_period_s
        deadline = time.monotonic() + period
        while not self._stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), max(0.0, deadline - time.monotonic()))
            now = time.monotonic()
            self._send(self.node.on_tick(now))
            deadline += period
            if deadline < now:
                deadline = now + period

    def _on_frame(self, frame: can.Message) -> None:
        assert self.node is not None
        try:
            self._send(self.node.on_frame(frame, time.monotonic()))
        except Exception:  # never let one frame stop the notifier
            log.exception("unexpected error handling frame %s", frame)

    def _send(self, frames: Iterable[can.Message]) -> None:
        assert self.bus is not None
        for frame in frames:
            try:
                self.bus.send(frame, timeout=0.01)
            except can.CanError as exc:
                self._send_log.warning("send", f"cannot send 0x{frame.arbitration_id:X}: {exc}")
