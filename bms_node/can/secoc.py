"""SecOC-style authentication of the pack's input frames: AES-128-CMAC and freshness.

Pure: no bus, no files, no clock. A secured frame is a CAN FD frame of
:data:`SECURED_LENGTH` bytes (layout as AUTOSAR SecOC's secured I-PDU, little-endian as
the rest of ``dbc/bms.dbc``)::

    bytes 0..7    the authentic PDU: the classic 8-byte frame as it is, E2E CRC and alive
                  counter inside (integrity stays E2E's job; SecOC adds authenticity)
    bytes 8..11   the truncated freshness value: the low 32 bits of the sender's 64-bit
                  freshness counter for this data ID (+1 per secured frame)
    bytes 12..19  the truncated MAC: the first 64 bits of
                  AES-CMAC(key, data ID (2 bytes, big-endian) | PDU | full freshness
                  (8 bytes, big-endian))

Receiver (:class:`Verifier`): per data ID it keeps the latest accepted full freshness
value L. A frame's full value F is rebuilt from its 32 transmitted bits as the value with
those low bits nearest to L (within 2**31 either side; this is the resynchronisation rule
after a gap: up to 2**31 frames lost, or sent while the receiver was off, are bridged
without any sync message). F <= L is a replay (or a reordered frame): rejected "stale"
without computing the MAC. F > L + ``window`` is rejected "window". Otherwise the MAC is
checked under each key (at most two: a key rotation), and only a frame whose MAC matches
moves L to F. A receiver that has never seen the data ID (no persisted L) accepts the
first MAC-valid frame in the low 2**32 (trust on first use) and continues from it.
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

PDU_LENGTH = 8  # bytes of the authentic (classic) PDU
FRESHNESS_BYTES = 4  # truncated freshness value transmitted
MAC_BYTES = 8  # truncated MAC transmitted (64 bits)
SECURED_LENGTH = PDU_LENGTH + FRESHNESS_BYTES + MAC_BYTES  # 20: a valid CAN FD length
KEY_BYTES = 16  # AES-128
MAX_KEYS = 2  # the current key and the next one during a rotation
FRESHNESS_MAX = (1 << 64) - 1
_TRUNCATED = 1 << (8 * FRESHNESS_BYTES)
_HALF = _TRUNCATED >> 1
#: default and largest forward jump of the freshness value accepted (frames)
DEFAULT_WINDOW = 1 << 24
MAX_WINDOW = _HALF - 1
#: why a secured (or would-be secured) frame is rejected, in BMS_DiagAuth's order
AUTH_REASONS = ("unauthenticated", "mac", "stale", "window")


class AuthError(ValueError):
    """A frame failed authentication; ``reason`` is one of :data:`AUTH_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _check_key(key: bytes) -> bytes:
    if len(key) != KEY_BYTES:
        raise ValueError(f"an AES-128 key has {KEY_BYTES} bytes, got {len(key)}")
    return bytes(key)


class _Mac:
    """Truncated AES-CMAC under one key (a keyed CMAC context copied per frame: 1.3 µs
    against 5 µs for a new one)."""

    def __init__(self, key: bytes) -> None:
        self._base = CMAC(algorithms.AES(_check_key(key)))

    def __call__(self, data_id: int, pdu: bytes, freshness: int) -> bytes:
        ctx = self._base.copy()
        ctx.update(data_id.to_bytes(2, "big") + pdu + freshness.to_bytes(8, "big"))
        return ctx.finalize()[:MAC_BYTES]


def authenticate(key: bytes, data_id: int, pdu: bytes, freshness: int) -> bytes:
    """The truncated MAC (:data:`MAC_BYTES`) of ``pdu`` for ``data_id`` at ``freshness``."""
    return _Mac(key)(data_id, bytes(pdu), freshness)


class Signer:
    """Sender side: secures PDUs with the first key, a freshness counter per data ID.

    :param next_freshness: the next value to use per data ID (from the sender's persisted
        state; a data ID not in it starts at 1).
    """

    def __init__(self, key: bytes, next_freshness: Mapping[int, int] | None = None) -> None:
        self._mac = _Mac(key)
        self._next = dict(next_freshness or {})

    def next_freshness(self, data_id: int) -> int:
        """The freshness value the next frame of ``data_id`` will carry."""
        return self._next.get(data_id, 1)

    def state(self) -> dict[int, int]:
        """The next freshness value per data ID (to persist)."""
        return dict(self._next)

    def secure(self, data_id: int, pdu: bytes | bytearray) -> bytes:
        """The secured payload (:data:`SECURED_LENGTH` bytes) of the 8-byte ``pdu``."""
        if len(pdu) != PDU_LENGTH:
            raise ValueError(f"the authentic PDU has {PDU_LENGTH} bytes, got {len(pdu)}")
        freshness = self._next.get(data_id, 1)
        if freshness > FRESHNESS_MAX:
            raise OverflowError(f"data ID {data_id}: freshness counter exhausted")
        self._next[data_id] = freshness + 1
        pdu = bytes(pdu)
        return (pdu + (freshness % _TRUNCATED).to_bytes(FRESHNESS_BYTES, "little")
                + self._mac(data_id, pdu, freshness))


@dataclass(frozen=True)
class Verified:
    """An authenticated PDU: the full freshness value accepted and the key (0 or 1) whose
    MAC matched."""

    pdu: bytes
    freshness: int
    key_index: int


class Verifier:
    """Receiver side (module docstring): window, replay rejection, key rotation.

    :param keys: one or two 16-byte keys; a MAC under either is accepted.
    :param latest: the latest accepted freshness value per data ID (persisted).
    :param window: largest accepted forward jump of the freshness value (frames).
    """

    def __init__(self, keys: Sequence[bytes], latest: Mapping[int, int] | None = None,
                 window: int = DEFAULT_WINDOW) -> None:
        if not 1 <= len(keys) <= MAX_KEYS:
            raise ValueError(f"give 1..{MAX_KEYS} keys, got {len(keys)}")
        if not 1 <= window <= MAX_WINDOW:
            raise ValueError(f"window must be 1..{MAX_WINDOW} frames, got {window}")
        self._macs = [_Mac(k) for k in keys]
        self._latest = dict(latest or {})
        self.window = window

    def latest(self) -> dict[int, int]:
        """The latest accepted freshness value per data ID (to persist)."""
        return dict(self._latest)

    def full_freshness(self, data_id: int, truncated: int) -> int:
        """The full freshness value a frame of ``data_id`` with ``truncated`` low bits
        stands for: nearest to the latest accepted one (the resynchronisation rule)."""
        latest = self._latest.get(data_id)
        if latest is None:
            return truncated
        base = latest - latest % _TRUNCATED + truncated
        if base > latest + _HALF:
            base -= _TRUNCATED
        elif base <= latest - _HALF:
            base += _TRUNCATED
        return base

    def verify(self, data_id: int, secured: bytes | bytearray) -> Verified:
        """Check a secured payload of ``data_id``; on success the data ID's latest
        freshness moves to the frame's.

        :raises AuthError: "unauthenticated" (not :data:`SECURED_LENGTH` bytes), "stale"
            (freshness not after the latest accepted: a replay), "window" (jumped ahead by
            more than ``window``), "mac" (no key's MAC matches: forged, tampered, or a
            wrong key).
        """
        if len(secured) != SECURED_LENGTH:
            raise AuthError("unauthenticated", f"secured frame of {len(secured)} bytes, "
                            f"expected {SECURED_LENGTH}")
        raw = bytes(secured)
        pdu, mac = raw[:PDU_LENGTH], raw[PDU_LENGTH + FRESHNESS_BYTES:]
        truncated = int.from_bytes(raw[PDU_LENGTH:PDU_LENGTH + FRESHNESS_BYTES], "little")
        freshness = self.full_freshness(data_id, truncated)
        latest = self._latest.get(data_id)
        if latest is not None:
            if freshness <= latest:
                raise AuthError("stale", f"freshness {freshness} not after the latest "
                                f"accepted {latest} (a replay)")
            if freshness - latest > self.window:
                raise AuthError("window", f"freshness {freshness} is {freshness - latest} "
                                f"ahead of the latest accepted {latest} (window "
                                f"{self.window})")
        for index, compute in enumerate(self._macs):
            if hmac.compare_digest(compute(data_id, pdu, freshness), mac):
                self._latest[data_id] = freshness
                return Verified(pdu, freshness, index)
        raise AuthError("mac", f"MAC mismatch at freshness {freshness} under "
                        f"{len(self._macs)} key(s)")
