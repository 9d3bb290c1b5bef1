"""AUTOSAR E2E Profile 1 protection (CRC-8 + 4-bit alive counter), pure Python (``crccheck``).

Layout (Profile 1, offset 0, DataID mode BOTH): byte 0 is the CRC, the low nibble of byte 1
the alive counter 0..14 (15 is never sent). The CRC is poly 0x1D, init 0x00, no reflection,
xorout 0x00 (the catalogue's CRC-8/GSM-A, check value 0x37) over the DataID low byte, the
DataID high byte, then bytes 1..n-1. That is what Profile 1's chained ``Crc_CalculateCRC8``
calls give (start value 0xFF, IsFirstCall FALSE, result XORed with 0xFF: the library's
internal XORs cancel); the plain CRC-8 SAE J1850 preset (init and xorout 0xFF) differs.
"""

from __future__ import annotations

from crccheck.crc import Crc8Base

COUNTER_MODULO = 15  # Profile 1 counter runs 0..14 and wraps to 0


class Crc8Profile1(Crc8Base):
    """The net CRC of E2E Profile 1: poly 0x1D, init 0x00, xorout 0x00, not reflected."""

    _names = ("CRC-8/GSM-A",)
    _width = 8
    _poly = 0x1D
    _initvalue = 0x00
    _reflect_input = False
    _reflect_output = False
    _xor_output = 0x00
    _check_result = 0x37


#: CRC of each single byte: with init 0 and no final XOR, crc = TABLE[crc ^ byte] per byte
#: (about 1 µs a frame; crccheck's bitwise ``calc`` takes 6-7 µs, and the daemon and the
#: pack node compute 5 or 2 CRCs per sample)
_TABLE = bytes(Crc8Profile1.calc(bytes((byte,))) for byte in range(256))


def crc(data: bytes | bytearray, data_id: int) -> int:
    """Profile 1 CRC of frame ``data`` (byte 0 is not covered) for DataID ``data_id``:
    :class:`Crc8Profile1` over [DataID low byte, DataID high byte, data[1], ...]."""
    table = _TABLE
    value = table[table[data_id & 0xFF] ^ ((data_id >> 8) & 0xFF)]
    for byte in memoryview(data)[1:]:
        value = table[value ^ byte]
    return value


def protect(data: bytearray, data_id: int, counter: int) -> None:
    """Write ``counter`` into the low nibble of byte 1, then the CRC into byte 0 (in place)."""
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"E2E P01 counter must be 0..14, got {counter}")
    data[1] = (data[1] & 0xF0) | counter
    data[0] = crc(data, data_id)


def check(data: bytes | bytearray, data_id: int) -> bool:
    """True if the CRC in byte 0 matches and the counter is not the invalid 15."""
    return crc_valid(data, data_id) and counter_of(data) != 15


def crc_valid(data: bytes | bytearray, data_id: int) -> bool:
    """True if byte 0 is the Profile 1 CRC of ``data``, whatever its counter (``check``
    also fails the never-sent counter value 15: E2E P1 reserves it)."""
    return len(data) >= 2 and data[0] == crc(data, data_id)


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
