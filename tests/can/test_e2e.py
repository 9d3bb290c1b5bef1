"""E2E Profile 1: CRC known answers (frames protected by the ``autosar-e2e`` package, which
this code replaced) and counter arithmetic."""

import random

import pytest
from crccheck.crc import Crc8SaeJ1850

from bms_node.can import e2e


def crc8_sae_j1850(data: bytes, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """Bitwise reference CRC-8 SAE J1850: poly 0x1D, no reflection."""
    crc = init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xor_out


def test_crc8_known_answers():
    # AUTOSAR SWS CRC Library check values for Crc_CalculateCRC8 (init 0xFF, xor-out 0xFF)
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc8_sae_j1850(bytes(4)) == 0x59
    assert Crc8SaeJ1850.calc(b"123456789") == 0x4B
    assert Crc8SaeJ1850.calc(bytes(4)) == 0x59
    # the net Profile 1 CRC: same polynomial, init and xorout 0 (CRC-8/GSM-A, check 0x37)
    assert crc8_sae_j1850(b"123456789", 0, 0) == 0x37 == e2e.Crc8Profile1.calc(b"123456789")


def test_table_driven_crc_is_the_crccheck_definition():
    rng = random.Random(7)
    for _ in range(2000):
        data, data_id = rng.randbytes(rng.randint(2, 8)), rng.randint(0, 0xFFFF)
        assert e2e.crc(data, data_id) == e2e.Crc8Profile1.calc(
            bytes((data_id & 0xFF, data_id >> 8)) + data[1:])


# (DataID, protected frame) as autosar-e2e 1.0.0's e2e_p01_protect wrote them
AUTOSAR_E2E_FRAMES = [(0x120, "1550112233445566"), (0x320, "3a03000000000000"),
                      (0x7A0, "1aa1b2c3d4e5f607"), (0xABCD, "b10e"), (0x123, "affeffffffffffff")]


@pytest.mark.parametrize(("data_id", "frame"), AUTOSAR_E2E_FRAMES)
def test_crc_matches_frames_of_the_autosar_e2e_package(data_id, frame):
    data = bytes.fromhex(frame)
    assert e2e.check(data, data_id)
    copy = bytearray(data)
    copy[0] = 0
    e2e.protect(copy, data_id, e2e.counter_of(data))
    assert bytes(copy) == data


@pytest.mark.parametrize("data_id", [0x120, 0x320, 0x7A0, 0xABCD])
def test_protect_matches_profile1_definition(data_id):
    # Profile 1, DataID mode BOTH: Crc_CalculateCRC8 chained over DataID low byte, high
    # byte, then bytes 1..n-1, from start value 0xFF with IsFirstCall=FALSE and the result
    # XORed with 0xFF; the library's internal XORs cancel, so the net CRC is init 0x00,
    # no final XOR.
    data = bytearray(b"\x00\x50\x11\x22\x33\x44\x55\x66")
    e2e.protect(data, data_id, counter=7)
    assert data[1] == 0x57
    expected = crc8_sae_j1850(bytes([data_id & 0xFF, data_id >> 8]) + bytes(data[1:]), 0, 0)
    assert data[0] == expected
    assert e2e.check(data, data_id)


def test_check_rejects_every_single_bit_flip():
    data = bytearray(8)
    e2e.protect(data, 0x120, counter=3)
    for bit in range(64):
        corrupted = bytearray(data)
        corrupted[bit // 8] ^= 1 << (bit % 8)
        assert not e2e.check(corrupted, 0x120), bit


def test_check_rejects_wrong_data_id_and_short_frames():
    data = bytearray(8)
    e2e.protect(data, 0x120, counter=0)
    assert not e2e.check(data, 0x121)
    assert not e2e.check(b"\x00", 0x120)


def test_counter_15_fails_check_but_not_the_crc():
    data = bytearray(b"\x00\x0f" + bytes(6))
    data[0] = e2e.crc(data, 0x120)
    assert e2e.crc_valid(data, 0x120) and not e2e.check(data, 0x120)


def test_counter_sequence_wraps_at_14():
    seq = e2e.CounterSequence()
    assert [seq.next() for _ in range(17)] == [*range(15), 0, 1]
    with pytest.raises(ValueError, match=r"0\.\.14"):
        e2e.protect(bytearray(8), 1, counter=15)


@pytest.mark.parametrize(("prev", "cur", "delta"), [(0, 1, 1), (14, 0, 1), (5, 5, 0),
                                                    (13, 2, 4), (3, 2, 14)])
def test_counter_delta(prev, cur, delta):
    assert e2e.counter_delta(prev, cur) == delta
