"""Input authentication in the daemon (``security: on``): the gate in front of the node.

:meth:`AuthGate.admit` takes every received frame. A secured frame (a CAN FD frame of a
secured message of the DBC, :mod:`bms_node.can.secoc`) whose MAC and freshness pass comes
out as its authentic classic frame (the input ID, the 8-byte PDU, the receive timestamp),
for the node's own checks (E2E, counter, range). A plain input frame (the authentic ID
itself) or a secured frame that fails is counted by reason (:data:`AUTH_REASONS`, published
in BMS_DiagAuth), logged (rate-limited) and dropped: it never reaches the estimator. Other
frames (SocketCAN error frames) pass unchanged. :data:`ALARM_FRAMES` rejections within
:data:`ALARM_WINDOW_S` raise the status AUTH_FAILURE (through the bound
:class:`~bms_node.service.status.StatusLogic`) for :data:`ALARM_HOLD_S` after the last one.

The latest accepted freshness per data ID is saved to the freshness file at most every
:data:`SAVE_INTERVAL_S` (on a worker thread) and at exit, so a replay of frames the daemon
had accepted before a restart is refused after it; frames accepted in the last second
before a crash are the exception (they can be replayed once).
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import can
import cantools

from bms_node.can import secoc
from bms_node.can.codec import BmsCodec, DbcError, load_dbc
from bms_node.can.secoc import AUTH_REASONS, AuthError, Verifier
from bms_node.can.secoc_files import (
    FreshnessFileError,
    credential_path,
    load_keys,
    read_freshness,
    write_freshness,
)
from bms_node.can.signal_map import SignalMap, SignalMapError
from bms_node.service.config import SecurityConfig
from bms_node.service.logs import RateLimitedLog
from bms_node.service.status import StatusLogic

log = logging.getLogger(__name__)

DIAG_AUTH = "BMS_DiagAuth"
#: the secured messages of ``dbc/bms.dbc`` and the authentic message each carries
SECURED_MESSAGES = {"PACK_MeasurementSec": "PACK_Measurement",
                    "PACK_CellVoltageSec": "PACK_CellVoltage"}
_DIAG_SIGNALS = {"unauthenticated": "RejUnauth", "mac": "RejMac", "stale": "RejStale",
                 "window": "RejWindow"}
ALARM_FRAMES = 3  # rejections ...
ALARM_WINDOW_S = 1.0  # ... within this wall time (s) are an attack, not a glitch
ALARM_HOLD_S = 2.0  # AUTH_FAILURE holds this long after the last rejection (s)
SAVE_INTERVAL_S = 1.0  # the freshness file is saved at most this often (s)


@dataclass(frozen=True)
class SecuredPdu:
    """A secured message: its CAN ID and SecOC data ID, and the authentic message's ID."""

    name: str
    frame_id: int
    data_id: int
    authentic_id: int


def secured_pdu(db: cantools.database.can.Database, path: Path | str, name: str,
                authentic_id: int) -> SecuredPdu:
    """The secured message ``name`` of ``db``, checked for the layout of
    :mod:`bms_node.can.secoc` (CAN FD, 20 bytes: PDU 0|64, freshness 64|32, MAC 96|64,
    attribute ``SecOCDataID``). :raises DbcError: naming the file and message."""
    try:
        msg = db.get_message_by_name(name)
    except KeyError:
        raise DbcError(f"{path}: secured message {name} is missing") from None
    layout = sorted((s.start, s.length) for s in msg.signals)
    expected = [(0, 64), (64, 32), (96, 64)]
    if (msg.length != secoc.SECURED_LENGTH or not msg.is_fd or layout != expected
            or any(s.byte_order != "little_endian" for s in msg.signals)):
        raise DbcError(f"{path}: secured message {name}: expected a CAN FD frame of "
                       f"{secoc.SECURED_LENGTH} bytes with signals 0|64 (PDU), 64|32 "
                       f"(freshness), 96|64 (MAC), Intel; got {msg.length} bytes"
                       f"{' FD' if msg.is_fd else ''}, {layout}")
    attributes = msg.dbc.attributes if msg.dbc is not None else {}
    try:
        data_id = int(attributes["SecOCDataID"].value)
    except (KeyError, TypeError, ValueError):
        raise DbcError(f"{path}: secured message {name}: integer attribute SecOCDataID "
                       "missing") from None
    if not 0 <= data_id <= 0xFFFF:
        raise DbcError(f"{path}: secured message {name}: SecOCDataID {data_id} outside "
                       "0..65535")
    return SecuredPdu(name, msg.frame_id, data_id, authentic_id)


def freshness_path(state_file: Path | None, freshness_file: Path | None) -> Path | None:
    """Where the receiver's freshness is kept: ``security.freshness_file``, else beside
    the state file (``<state file>.freshness``)."""
    if freshness_file is not None:
        return freshness_file
    if state_file is not None:
        return state_file.with_name(state_file.name + ".freshness")
    return None


class AuthGate:
    """Verifies secured input frames (module docstring).

    :param pdus: the secured messages to accept, each standing for its authentic ID.
    :param keys: one or two 16-byte keys (:func:`load_gate` reads them).
    :param latest: the latest accepted freshness per data ID (from the freshness file).
    :param store: the freshness file (None: not persisted; tests).
    :param diag_codec: a codec with BMS_DiagAuth (None: no diagnostics frame).
    """

    def __init__(self, pdus: list[SecuredPdu], keys: tuple[bytes, ...], key_source: str,
                 latest: Mapping[int, int] | None = None, window: int = secoc.DEFAULT_WINDOW,
                 store: Path | None = None, diag_codec: BmsCodec | None = None) -> None:
        self.verifier = Verifier(keys, latest, window)
        self.key_source = key_source
        self._keys = len(keys)
        self._secured = {p.frame_id: p for p in pdus}
        self._authentic = {p.authentic_id: p for p in pdus}
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.key_used = 0  # 1-based key of the last accepted frame; 0: none yet
        self._store = store
        self._saved = self.verifier.latest()
        self._saved_at = -math.inf
        self._saver: concurrent.futures.ThreadPoolExecutor | None = None
        self._saving: concurrent.futures.Future[None] | None = None
        self._codec = diag_codec
        self._times: deque[float] = deque(maxlen=ALARM_FRAMES)
        self._alarm_until_s = -math.inf
        self._status: StatusLogic | None = None
        self._log = RateLimitedLog(log)

    @property
    def receive_ids(self) -> list[int]:
        """CAN IDs the bus must let through: the secured ones, and the authentic ones (a
        plain frame there is counted as unauthenticated rather than filtered unseen)."""
        return sorted({*self._secured, *self._authentic})

    def bind(self, status: StatusLogic) -> None:
        """Raise AUTH_FAILURE through ``status`` (the node's) while an alarm holds."""
        self._status = status

    def alarmed(self, now_s: float) -> bool:
        """True while a burst of rejections holds the alarm (monotonic ``now_s``)."""
        return now_s < self._alarm_until_s

    def admit(self, frame: can.Message, now_s: float) -> can.Message | None:
        """The authentic frame of a verified secured ``frame``, ``frame`` itself if it is
        not an input frame, or None (counted, logged, dropped)."""
        if frame.is_error_frame or frame.is_extended_id:
            return frame
        pdu = self._secured.get(frame.arbitration_id)
        try:
            if pdu is None:
                plain = self._authentic.get(frame.arbitration_id)
                if plain is None:
                    return frame
                raise AuthError("unauthenticated", f"plain frame 0x{frame.arbitration_id:X}: "
                                f"only {plain.name} (0x{plain.frame_id:X}) is accepted")
            if not frame.is_fd or frame.is_remote_frame:
                raise AuthError("unauthenticated", "not a CAN FD data frame")
            verified = self.verifier.verify(pdu.data_id, frame.data)
        except AuthError as exc:
            self._reject(exc, pdu, now_s)
            return None
        self.accepted += 1
        key = verified.key_index + 1
        if key != self.key_used:  # the first frame, or the sender switched keys (a rotation)
            log.info("%s: verified under key %d of %d of %s", pdu.name, key, self._keys,
                     self.key_source)
            self.key_used = key
        return can.Message(arbitration_id=pdu.authentic_id, is_extended_id=False,
                           data=verified.pdu, timestamp=frame.timestamp, check=False)

    def on_tick(self, now_s: float, publish: bool = True) -> list[can.Message]:
        """Each watchdog cycle: refresh the alarm, save the freshness when due, and the
        BMS_DiagAuth frame (if ``publish``)."""
        if self._status is not None:
            self._status.auth_failure = self.alarmed(now_s)
        if now_s - self._saved_at >= SAVE_INTERVAL_S:
            self._save_async(now_s)
        if not publish or self._codec is None:
            return []
        signals = {sig: self.rejected[r] % 4096 for r, sig in _DIAG_SIGNALS.items()}
        return [self._codec.encode(DIAG_AUTH, {**signals, "AuthKey": self.key_used})]

    def close(self) -> None:
        """Save the freshness one last time (at exit)."""
        if self._saver is not None:
            self._saver.shutdown(wait=True)
            self._saver = None
        latest = self.verifier.latest()
        if self._store is not None and latest != self._saved:
            try:
                write_freshness(self._store, latest)
            except FreshnessFileError as exc:
                log.error("%s", exc)

    def summary(self) -> str:
        """One line of the counters, for the log at exit."""
        rejected = ", ".join(f"{r} {self.rejected[r]}" for r in AUTH_REASONS)
        return f"authenticated {self.accepted} frames, rejected: {rejected}"

    # --- internals --------------------------------------------------------------------
    def _reject(self, exc: AuthError, pdu: SecuredPdu | None, now_s: float) -> None:
        self.rejected[exc.reason] += 1
        what = "input frame" if pdu is None else f"{pdu.name} (0x{pdu.frame_id:X})"
        hint = {"mac": f"forged or tampered, or the sender signs with a key not in "
                       f"{self.key_source}",
                "stale": "a replay of a frame already accepted",
                "window": "the sender's counter jumped: re-pair by removing the freshness "
                          "file only if the sender was re-provisioned",
                "unauthenticated": "security is on: only secured frames are used"}[exc.reason]
        self._log.warning(f"auth-{exc.reason}", f"rejected {what} ({exc.reason}): {exc}; "
                          f"{hint}", now_s)
        times = self._times
        times.append(now_s)
        if len(times) == ALARM_FRAMES and now_s - times[0] <= ALARM_WINDOW_S:
            if not self.alarmed(now_s):
                log.warning("authentication failure: %d input frames rejected in %.2f s "
                            "(last: %s); status AUTH_FAILURE", ALARM_FRAMES,
                            now_s - times[0], exc.reason)
            self._alarm_until_s = now_s + ALARM_HOLD_S
            if self._status is not None:
                self._status.auth_failure = True

    def _save_async(self, now_s: float) -> None:
        latest = self.verifier.latest()
        if self._store is None or latest == self._saved:
            return
        if self._saving is not None and not self._saving.done():
            return  # the last save still runs (a slow fsync): try at the next tick
        if self._saver is None:
            self._saver = concurrent.futures.ThreadPoolExecutor(1, "freshness")
        self._saved, self._saved_at = latest, now_s
        self._saving = self._saver.submit(self._write, self._store, latest)

    @staticmethod
    def _write(path: Path, latest: dict[int, int]) -> None:
        try:
            write_freshness(path, latest)
        except FreshnessFileError as exc:
            log.error("%s", exc)


def input_pdus(dbc: Path, inputs: Mapping[str, int], smap: SignalMap | None
               ) -> list[SecuredPdu]:
    """The secured messages for the input messages ``inputs`` (name -> ID): those of
    :data:`SECURED_MESSAGES` in ``dbc``, or with a signal map its ``secured_message`` in
    the map's DBC. :raises DbcError, SignalMapError: naming the file (and key)."""
    if smap is None:
        db = load_dbc(dbc)
        return [secured_pdu(db, dbc, secured, inputs[authentic])
                for secured, authentic in SECURED_MESSAGES.items() if authentic in inputs]
    if smap.secured_message is None or smap.dbc is None:
        raise SignalMapError(f"{smap.source}: key 'secured_message': missing: security on "
                             f"needs the secured frame that carries {smap.message}")
    db = load_dbc(smap.dbc, strict=False, database_format=None)
    try:
        return [secured_pdu(db, smap.dbc, smap.secured_message, inputs[smap.message])]
    except DbcError as exc:
        raise SignalMapError(f"{smap.source}: key 'secured_message': {exc}") from None


def load_gate(dbc: Path, security: SecurityConfig, state_file: Path | None,
              pdus: list[SecuredPdu]) -> AuthGate:
    """The gate for ``security`` (``enabled``) over ``pdus``: keys from its key file or
    credential, freshness from its file, BMS_DiagAuth from ``dbc``.

    :raises KeyFileError, FreshnessFileError, DbcError: one line naming the file.
    """
    assert security.enabled
    if security.key_credential is not None:
        key_path = credential_path(security.key_credential)
        source = f"systemd credential {security.key_credential} ({key_path})"
    else:
        assert security.key_file is not None  # the config requires one of the two
        key_path = security.key_file
        source = str(key_path)
    keys = load_keys(key_path)
    store = freshness_path(state_file, security.freshness_file)
    latest = read_freshness(store) if store is not None else {}
    return AuthGate(pdus, keys, source, latest, security.freshness_window, store,
                    BmsCodec(dbc, (DIAG_AUTH,)))
