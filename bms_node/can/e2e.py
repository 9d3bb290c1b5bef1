"""AUTOSAR E2E Profile 1 protection (CRC-8 SAE J1850 + 4-bit alive counter) via ``autosar-e2e``.

Layout (Profile 1, offset 0): byte 0 is the CRC over the two DataID bytes (mode BOTH) and
bytes 1..n-1; the low nibble of byte 1 is the alive counter, 0..14 (15 is never sent).
"""

from __future__ import annotations

from e2e import p01

COUNTER_MODULO = 15  # Profile 1 counter runs 0..14 and wraps to 0


def protect(data: bytearray, data_id: int, counter: int) -> None:
    """Write ``counter`` into the low nibble of byte 1, then the CRC into byte 0 (in place)."""
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"E2E P01 counter must be 0..14, got {counter}")
    data[1] = (data[1] & 0xF0) | counter
    p01.e2e_p01_protect(data, data_id, increment_counter=False)


def check(data: bytes | bytearray, data_id: int) -> bool:
    """Return True if the CRC in byte 0 matches; ``data`` is not modified."""
    if len(data) < 2:
        return False
    return bool(p01.e2e_p01_check(bytearray(data), data_id))


def crc_valid(data: bytes | bytearray, data_id: int) -> bool:
    """True if byte 0 is the Profile 1 CRC of ``data``, whatever its counter (``check``
    also fails the never-sent counter value 15: E2E P1 reserves it)."""
    if len(data) < 2:
        return False
    copy = bytearray(data)
    p01.e2e_p01_protect(copy, data_id, increment_counter=False)
    return copy[0] == data[0]


def counter_of(data: bytes | bytearray) -> int:
    """The alive counter (low nibble of byte 1)."""
    return data[1] & 0x0F


def counter_delta(previous: int, current: int) -> int:
    """Steps from ``previous`` to ``current`` counter, 0..14 (0 = repeated frame)."""
    return (current - previous) % COUNTER_MODULO


class CounterSequence:
    """Sender-side alive counter: 0, 1, …, 14, 0, …"""

    def __init__(self, start: int = 0) -> None:
        self._next = start % COUNTER_MODULO

    def next(self) -> int:
        """Return the counter for the next frame and advance."""
        value = self._next
        self._next = (value + 1) % COUNTER_MODULO
        return value
