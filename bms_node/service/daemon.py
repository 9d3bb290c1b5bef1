"""The ``bms-node run`` daemon: bus ↔ :class:`.node.Node` on one asyncio event loop.

Receive is event-driven (``loop.add_reader`` on the bus's file descriptor; socketcan
non-blocking, one system call per frame in and out): each wake-up drains up to
``MAX_FRAMES_PER_WAKE`` frames into :meth:`Node.on_frame`, each with the time it *arrived*
(now less its age by the receive timestamp, held to [0, ``MAX_FRAME_AGE_S``], never before
the frame before it), so a frame that waited while the loop was busy is input at its own
time. The interface going down (``ENETDOWN``) keeps the socket, which works again once the
link is up; any other receive error closes the bus and reopens it after 0.05 s, doubling up
to ``bus.reopen_max_backoff_s``; failed sends are logged rate-limited and the estimate kept.

A cycle coroutine on absolute monotonic deadlines calls :meth:`Node.on_tick` every
``watchdog_period_s`` and feeds the systemd watchdog (a stalled loop stops feeding). All on
the loop's thread: no locks. A state file is claimed first (an exclusive lock beside it: a
second daemon exits 78), restored if its numbers pass
:func:`bms_node.persistence.check_resumable` against :func:`resume_limits`, saved at most
every ``state_save_interval_s`` of *measurement* time on a worker thread and once more at
exit, stamped with the wall time of the last accepted sample (:meth:`Node.restore` widens
the SOC σ for the time since). One cell and a pack take the same path (a pack's state holds
every cell). SIGINT/SIGTERM stop the loop. Given an :class:`IdleCollector`, the cyclic
garbage collector runs only once the socket is drained after a sample (or once a second
without samples), never while a frame waits; then the node may hand a snapshot of the
kernel to the state of power's worker thread (:meth:`Node.on_idle`, :mod:`.sop`).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable

import can
import numpy as np
from can.interfaces.socketcan.socketcan import SocketcanBus

from bms_node import persistence, systemd
from bms_node.can.bus import open_bus, receive_nowait, send
from bms_node.can.codec import BmsCodec, MeasurementDecoder
from bms_node.can.pack_codec import CELL_VOLTAGE, PackCodec
from bms_node.can.signal_map import MappedInput, SignalMapError, load_signal_map
from bms_node.can.temperature import CELL_TEMPERATURE, PACK_TEMPERATURE
from bms_node.estimation import noise
from bms_node.estimation.kernel import PackEstimator
from bms_node.service import auth, sop
from bms_node.service.collector import IdleCollector
from bms_node.service.config import NodeConfig
from bms_node.service.logs import RateLimitedLog
from bms_node.service.node import Node

log = logging.getLogger(__name__)

MAX_FRAMES_PER_WAKE = 64
MAX_FRAME_AGE_S = 5.0  # a receive timestamp older than this (clock step) counts as this old
FIRST_BACKOFF_S = 0.05
SEND_RETRY_S = 0.25  # after a failed send, watchdog cycles publish again only after this
COLLECT_AFTER_SAMPLES_S = 0.05  # idle-time garbage collection at most this often (s) ...
COLLECT_WITHOUT_SAMPLES_S = 1.0  # ... and from the cycle when no sample came for this long


def input_decoder(cfg: NodeConfig, codec: BmsCodec) -> MeasurementDecoder:
    """``codec`` (PACK_Measurement), or the signal map's input if ``cfg.signal_map`` is set.

    :raises SignalMapError: the map or its DBC is unusable, its message has a 29-bit ID (the
        kernel input filter takes 11-bit IDs), or its sample period is not
        ``timing.sample_period_s``.
    """
    if cfg.signal_map is None:
        return codec
    smap = load_signal_map(cfg.signal_map)
    decoder = MappedInput(smap)
    if decoder.is_extended_id:
        raise SignalMapError(f"{smap.source}: key 'message': {decoder.input_name} has the "
                             f"29-bit ID 0x{decoder.input_frame_id:X}; the daemon reads 11-bit "
                             "IDs only (bms-node evaluate reads both)")
    if not math.isclose(decoder.sample_period_s, cfg.timing.sample_period_s, rel_tol=1e-9):
        raise SignalMapError(f"{smap.source}: key 'sample_period_s': {decoder.input_name} comes "
                             f"every {decoder.sample_period_s:g} s (the map's sample_period_s "
                             f"or the DBC's GenMsgCycleTime), but {cfg.source} has "
                             f"timing.sample_period_s {cfg.timing.sample_period_s:g} s: make "
                             "them equal")
    return decoder


def temperature_ids(codec: BmsCodec) -> list[int]:
    """The temperature input frames of ``codec``'s DBC (PACK_Temperature,
    PACK_CellTemperature; none if it has none): read besides the measurement."""
    try:
        return [codec.db.get_message_by_name(name).frame_id
                for name in (PACK_TEMPERATURE, CELL_TEMPERATURE)]
    except KeyError:
        return []


def resume_limits(cfg: NodeConfig, estimator: PackEstimator) -> persistence.ResumeLimits:
    """The ranges a resumed state's numbers must lie in: currents within the cell file's
    limits or the input limits (through the current sensor's calibration), whichever is
    wider; voltages up to the cell's highest; a transient of at most a full swing per
    sample summed over ``transient_tau_s``; Rp up to 10× the cell file's largest
    resistances (the ohmic tracker's widest scale)."""
    cell, lim = estimator.cell, cfg.input_limits
    sensor = cfg.current_sensor
    readings = (sensor.true_current_a(lim.current_min_a), sensor.true_current_a(lim.current_max_a))
    low = min(cell.limits.current_min_a, *readings)
    high = max(cell.limits.current_max_a, *readings)
    tau_s = estimator.config.transient_tau_s
    transient_a = (high - low) * (1.0 + tau_s / cfg.timing.sample_period_s)
    rp_ohm = 10.0 * (float(np.max(cell.rb_ohm)) + float(np.max(cell.rpt_ohm))
                     + float(np.max(cell.rpc_ohm)))
    return persistence.ResumeLimits(low, high, cell.limits.voltage_max_v, transient_a, rp_ohm)


class Daemon:
    """Owns the bus, the node and the state file for one run.

    :param make_estimator: builds the estimator (called once, before the bus is opened).
    :param collector: takes over garbage collection from start-up to exit (None: CPython's
        automatic collection, as for daemons run inside a test process).
    """

    def __init__(self, cfg: NodeConfig, make_estimator: Callable[[], PackEstimator],
                 collector: IdleCollector | None = None) -> None:
        self.cfg = cfg
        self.codec = BmsCodec(cfg.dbc) if cfg.pack is None else PackCodec(cfg.pack.cells,
                                                                           cfg.dbc)
        #: a pack's cell frames, read besides the measurement (none for one cell)
        self._cell_ids = ([self.codec.frame_id(CELL_VOLTAGE)]
                          if isinstance(self.codec, PackCodec) else [])
        self.decoder = input_decoder(cfg, self.codec)
        inputs = {self.decoder.input_name: self.decoder.input_frame_id}
        if isinstance(self.codec, PackCodec):
            inputs[CELL_VOLTAGE] = self.codec.frame_id(CELL_VOLTAGE)
        smap = self.decoder.map if isinstance(self.decoder, MappedInput) else None
        #: input authentication (security: on), in front of the node; None: off
        self.auth = (auth.load_gate(cfg.dbc, cfg.security, cfg.state_file,
                                    auth.input_pdus(cfg.dbc, inputs, smap))
                     if cfg.security.enabled else None)
        self.estimator = make_estimator()
        self.node: Node | None = None
        self.bus: can.BusABC | None = None
        self._send_log = RateLimitedLog(log)
        self._bus_log = RateLimitedLog(log)
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_requested = False
        self._backoff_s = FIRST_BACKOFF_S
        self._reopen: asyncio.TimerHandle | None = None
        self._bus_down_since: float | None = None
        self._send_retry_at = 0.0  # monotonic s; a failed send holds tick publishing off
        self._store = (persistence.StateStore(cfg.state_file, cfg.state_save_interval_s)
                       if cfg.state_file is not None else None)
        self._saver: persistence.BackgroundSaver | None = None
        self._status_text = ""
        self._fd = -1
        self._notifier: can.Notifier | None = None
        self._collector = collector
        self._collected_at = 0.0  # monotonic s of the last idle-time collection
        self._arrived_at = -float("inf")  # monotonic s the last frame arrived

    def stop(self) -> None:
        """Ask the daemon to finish; safe from any thread and from signal handlers."""
        self._stop_requested = True
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    def run(self) -> int:
        """Open the bus, serve until stopped, shut down. Returns the exit status.

        :raises can.CanError, OSError: the bus cannot be opened at start.
        """
        bus_cfg = self.cfg.bus
        if self._store is not None:
            problem = self._store.claim()  # raises: another daemon's, or not a state file
            if problem is not None:
                log.warning("state file %s: not locked against a second daemon (%s)",
                            self._store.path, problem)
        try:
            self.bus = self._open_bus()
        except BaseException:
            if self._store is not None:
                self._store.release()
            raise
        pack = "".join(f" and {CELL_VOLTAGE} (0x{i:X}), a pack of {self.estimator.cells} cells"
                       for i in self._cell_ids)
        log.info("listening on %s %s for %s (0x%X)%s; estimator %s, cell %s; configuration %s",
                 bus_cfg.interface, bus_cfg.channel,
                 self.decoder.input_name, self.decoder.input_frame_id, pack,
                 self.cfg.estimator, self.cfg.cell, self.cfg.source)
        log.info("%s", noise.describe(self.estimator.config, self.estimator.cell))
        if self.auth is None:
            log.warning("security: off: input frames are not authenticated (E2E only); any "
                        "node on the bus can send them")
        else:
            log.info("security: on: only SecOC-secured input frames (CAN FD, AES-CMAC) "
                     "verified under %s are used", self.auth.key_source)
        if self._store is not None:
            self._saver = persistence.BackgroundSaver(self._store, self._on_save_error)
        try:
            asyncio.run(self._serve())
        finally:
            if self.node is not None:
                self.node.close()
            if self._collector is not None:
                self._collector.close()
            if self.bus is not None:
                self.bus.shutdown()
            if self._saver is not None:
                node = self.node
                if node is not None and node.initialized and node.diag.rx_accepted:
                    # stamped with the last sample's wall time: a pack left without input
                    # may have been charged since, and the next start widens SOC for it
                    last_sample = time.time() - (time.monotonic() - node.last_sample_s)
                    self._saver.submit(node.snapshot(), last_sample)
                self._saver.close()
            if self._store is not None:
                self._store.release()
            if self.auth is not None:
                self.auth.close()
            systemd.stopping()
        if self.node is not None:
            log.info("stopped: %s", self.node.summary())
        if self.auth is not None:
            log.info("stopped: %s", self.auth.summary())
        return 0

    # --- start-up ---------------------------------------------------------------------
    def _open_bus(self) -> can.BusABC:
        bus_cfg = self.cfg.bus
        inputs = [self.decoder.input_frame_id, *self._cell_ids, *temperature_ids(self.codec)]
        if self.auth is not None:  # secured frames are CAN FD
            bus = open_bus(bus_cfg.interface, bus_cfg.channel, self.auth.receive_ids, fd=True)
        else:
            bus = open_bus(bus_cfg.interface, bus_cfg.channel, inputs)
        sock = getattr(bus, "socket", None)
        wanted = bus_cfg.receive_buffer_bytes
        if wanted and isinstance(sock, socket.socket):
            # only ever raise it (Linux reports twice the asked size: bookkeeping overhead)
            if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < 2 * wanted:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, wanted)
            log.debug("receive buffer %d bytes",
                      sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
        return bus

    def _restore(self, node: Node) -> None:
        """Resume from the state file; any problem is logged and the node starts fresh."""
        if self._store is None:
            return
        start = ("from the first voltage sample (OCV)" if self.cfg.initial_soc is None
                 else f"from the configured initial SOC {self.cfg.initial_soc}")
        try:
            saved = self._store.read()
            persistence.check_resumable(self._store.path, saved.payload,
                                        resume_limits(self.cfg, node.estimator))
            off_s = time.time() - saved.saved_at_unix_s
            widened = node.restore(saved.payload, off_s)
        except persistence.StateFileMissing as exc:
            log.info("%s; starting %s", exc, start)
        except (persistence.StateFileError, ValueError) as exc:
            log.error("cannot resume: %s; starting %s", exc, start)
        else:
            pack = node.last_pack
            log.info("resumed from state file %s saved %.1f s ago: SOC %.2f %% ± %.2f %% "
                     "(1σ widened by %.2f %% for the time off)%s", self._store.path, off_s,
                     100 * pack.soc, 100 * pack.soc_std, 100 * widened,
                     f", {node.cells} cells" if node.cells > 1 else "")

    async def _serve(self) -> None:
        loop = self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self._stop_requested:
            self._stop.set()
        handle_signals = threading.current_thread() is threading.main_thread()
        if handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self.stop)
        self.node = Node(self.estimator, self.codec, self.cfg, time.monotonic(), self.decoder,
                         power_source=sop.kernel_snapshot(self.estimator))
        self._restore(self.node)
        if self.auth is not None:
            self.auth.bind(self.node.status_logic)
        self._send(self.node.publish_now(time.monotonic()))
        self._watch()
        if self._collector is not None:
            self._collector.start()
        systemd.ready(self._status())
        try:
            await self._cycle()
        finally:
            self._unwatch()
            if self._reopen is not None:
                self._reopen.cancel()
            self._loop = None
            if handle_signals:
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)

    # --- the cycle --------------------------------------------------------------------
    async def _cycle(self) -> None:
        """Tick on absolute deadlines (no drift); skip ticks missed while the loop was busy."""
        assert self._stop is not None and self.node is not None
        period = self.cfg.timing.watchdog_period_s
        # at most every half of systemd's recommended interval: a loop that ticks at that
        # interval would otherwise skip each tick that comes a hair early and feed only at
        # the full WatchdogSec
        interval = systemd.watchdog_interval_s()
        feeder = systemd.WatchdogFeeder(None if interval is None else interval / 2.0)
        deadline = time.monotonic() + period
        while not self._stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), max(0.0, deadline - time.monotonic()))
            now = time.monotonic()
            publish = self.bus is not None and now >= self._send_retry_at
            if self.auth is not None:
                self._send(self.auth.on_tick(now, publish=publish))
            self._send(self.node.on_tick(now, publish=publish))
            self._collect_if_idle(now, COLLECT_WITHOUT_SAMPLES_S)
            feeder.tick(now)
            if (text := self._status()) != self._status_text:
                self._status_text = text
                systemd.status(text)
            deadline += period
            if deadline < now:
                deadline = now + period

    def _status(self) -> str:
        assert self.node is not None
        bus = ("" if self._bus_down_since is None
               else " (bus reopening)" if self.bus is None else " (link down)")
        return f"{self.node.status.name.lower().replace('_', ' ')}{bus}"

    # --- receive, bus errors, reopen ----------------------------------------------------
    def _watch(self) -> None:
        assert self._loop is not None and self.bus is not None
        try:
            fd = self.bus.fileno()
        except NotImplementedError:
            fd = -1
        if fd >= 0:
            if isinstance(self.bus, SocketcanBus):
                self.bus.socket.setblocking(False)  # sends: EAGAIN instead of blocking
            self._loop.add_reader(fd, self._readable)
            self._fd = fd
        else:  # interfaces without a file descriptor: python-can's thread-mode notifier
            self._notifier = can.Notifier(self.bus, [self._ThreadListener(self)],
                                          loop=None)
            self._fd = -1

    def _unwatch(self) -> None:
        if self._fd >= 0 and self._loop is not None:
            self._loop.remove_reader(self._fd)
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        self._fd = -1

    class _ThreadListener(can.Listener):
        """Hands frames and errors from python-can's reader thread to the loop."""

        def __init__(self, daemon: Daemon) -> None:
            self.daemon = daemon

        def on_message_received(self, msg: can.Message) -> None:
            loop = self.daemon._loop
            if loop is not None:
                loop.call_soon_threadsafe(self.daemon._on_frame, msg, time.monotonic())

        def on_error(self, exc: Exception) -> None:
            loop = self.daemon._loop
            if loop is not None:
                loop.call_soon_threadsafe(self.daemon._bus_failed, exc)

    def _readable(self) -> None:
        """Read what waits (up to ``MAX_FRAMES_PER_WAKE`` frames), then handle it in order;
        all but the last are marked as not the newest (near the end of the pace budget the
        node keeps a sample's worth of it for the newest, see :meth:`Node.on_frame`)."""
        batch: list[can.Message] = []
        failure: Exception | None = None
        drained = False
        bus = self.bus
        while bus is not None and len(batch) < MAX_FRAMES_PER_WAKE:
            try:
                frame = receive_nowait(bus)
            except (can.CanError, OSError) as exc:
                failure = exc
                break
            if frame is None:  # drained: the next sample is about one period away
                drained = True
                break
            batch.append(frame)
        last = len(batch) - 1
        for i, frame in enumerate(batch):
            self._on_frame(frame, time.monotonic(), i == last)
        if failure is not None:
            self._bus_failed(failure)
        elif drained:
            self._collect_if_idle(time.monotonic(), COLLECT_AFTER_SAMPLES_S)
            if self.node is not None:
                self.node.on_idle(time.monotonic())

    def _collect_if_idle(self, now_s: float, min_gap_s: float) -> None:
        """Run the idle collector if it has not run for ``min_gap_s`` (s)."""
        if self._collector is not None and now_s - self._collected_at >= min_gap_s:
            self._collector.collect()
            self._collected_at = now_s

    def _bus_failed(self, exc: Exception) -> None:
        """After a receive error: wait on the same socket if the link went down (it works
        again once the interface is up); otherwise close the bus and schedule a reopen."""
        if self.bus is None or self._loop is None:
            return
        if self._bus_down_since is None:
            self._bus_down_since = time.monotonic()
        where = f"bus {self.cfg.bus.interface} {self.cfg.bus.channel}"
        if getattr(exc, "error_code", None) == errno.ENETDOWN:
            self._bus_log.warning("bus", f"{where}: link down ({exc}); waiting for it, "
                                  f"sends retried every {SEND_RETRY_S} s")
            return
        self._bus_log.warning("bus", f"{where}: {exc}; reopening")
        self._unwatch()
        with contextlib.suppress(Exception):
            self.bus.shutdown()
        self.bus = None
        self._schedule_reopen()

    def _schedule_reopen(self) -> None:
        """Try to reopen after the current backoff; the next backoff doubles (up to
        ``bus.reopen_max_backoff_s``) until a frame goes out again (:meth:`_bus_works`)."""
        assert self._loop is not None
        self._reopen = self._loop.call_later(self._backoff_s, self._try_reopen)
        self._backoff_s = min(2 * self._backoff_s, self.cfg.bus.reopen_max_backoff_s)

    def _try_reopen(self) -> None:
        self._reopen = None
        if self._loop is None:
            return
        try:
            self.bus = self._open_bus()
        except (can.CanError, OSError) as exc:
            self._bus_log.warning("reopen", f"cannot reopen {self.cfg.bus.interface} "
                                  f"{self.cfg.bus.channel}: {exc}")
            self._schedule_reopen()
            return
        log.debug("bus %s %s reopened", self.cfg.bus.interface, self.cfg.bus.channel)
        self._watch()

    def _bus_works(self) -> None:
        """A frame went out: the bus is back (if it was gone); reset the backoff."""
        if self._bus_down_since is not None:
            log.info("bus %s %s back after %.1f s", self.cfg.bus.interface,
                     self.cfg.bus.channel, time.monotonic() - self._bus_down_since)
            self._bus_down_since = None
            self._backoff_s = FIRST_BACKOFF_S

    # --- frames -----------------------------------------------------------------------
    def _arrival_s(self, frame: can.Message, received_s: float) -> float:
        """Monotonic time (s) ``frame`` arrived: with a receive timestamp (realtime clock),
        now less the frame's age, the age held to [0, ``MAX_FRAME_AGE_S``]; without one
        (0.0), ``received_s``, when the daemon got it. Never before the previous frame's."""
        arrival = received_s
        if frame.timestamp > 0.0:
            age_s = min(max(time.time() - frame.timestamp, 0.0), MAX_FRAME_AGE_S)
            arrival = time.monotonic() - age_s
        self._arrived_at = max(self._arrived_at, arrival)
        return self._arrived_at

    def _on_frame(self, frame: can.Message, now_s: float, newest: bool = True) -> None:
        assert self.node is not None
        node = self.node
        try:
            if self.auth is not None:  # only authenticated frames go on to the node
                verified = self.auth.admit(frame, now_s)
                if verified is None:
                    return
                frame = verified
            accepted = node.diag.rx_accepted
            self._send(node.on_frame(frame, self._arrival_s(frame, now_s), newest))
            if (self._saver is not None and node.diag.rx_accepted != accepted
                    and node.initialized and self._saver.store.take_due(node.sample_time_s)):
                self._saver.submit(node.snapshot())
        except Exception:  # never let one frame stop the receive path
            log.exception("unexpected error handling frame %s", frame)

    def _send(self, frames: Iterable[can.Message]) -> None:
        bus = self.bus
        if bus is None:
            return
        sent = False
        for frame in frames:
            try:
                send(bus, frame, timeout_s=0.01)
            except can.CanError as exc:
                self._send_log.warning("send", f"cannot send 0x{frame.arbitration_id:X}: {exc}")
                # the rest of this cycle's frames would fail the same way, and so would the
                # next cycles' while the link is down: retry (and encode) only every 0.25 s
                self._send_retry_at = time.monotonic() + SEND_RETRY_S
                return
            sent = True
        if sent and self._bus_down_since is not None:
            self._bus_works()

    def _on_save_error(self, exc: Exception) -> None:
        log.error("%s", exc)  # logging is thread-safe; the saver retries at the next due save
