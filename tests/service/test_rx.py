"""Input acceptance: counter semantics and rejection reasons."""

import contextlib

import can
import numpy as np
import pytest

from bms_node.can import e2e
from bms_node.can.codec import MEASUREMENT, BmsCodec, FrameError, Measurement
from bms_node.service.config import InputLimits
from bms_node.service.rx import InputValidator


@pytest.fixture
def codec():
    return BmsCodec()


def frames(codec, counters, current_a=1.0, voltage_v=3.3):
    return [codec.encode_measurement(Measurement(c, current_a, voltage_v)) for c in counters]


def test_consecutive_and_lost_samples(codec):
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    got = [v.accept(f)[1] for f in frames(codec, [13, 14, 0, 2, 5])]
    assert got == [1, 1, 1, 2, 3]


def test_repeated_and_jumping_counters_are_rejected(codec):
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    f = frames(codec, [0, 0, 5, 6])
    v.accept(f[0])
    with pytest.raises(FrameError, match="repeated") as info:
        v.accept(f[1])
    assert info.value.reason == "counter"
    with pytest.raises(FrameError, match="jumped by 5") as info:
        v.accept(f[2])
    assert info.value.reason == "counter"
    assert v.accept(f[3])[1] == 1  # resynchronised on the jumped frame


def test_range_reject_still_advances_the_counter(codec):
    v = InputValidator(codec, InputLimits(voltage_max_v=3.6), max_counter_jump=3)
    v.accept(frames(codec, [0])[0])
    with pytest.raises(FrameError, match=r"voltage 3\.7 V outside") as info:
        v.accept(frames(codec, [1], voltage_v=3.7)[0])
    assert info.value.reason == "range"
    m, periods = v.accept(frames(codec, [2])[0])
    assert periods == 2 and m.counter == 2


def test_current_limit(codec):
    v = InputValidator(codec, InputLimits(current_min_a=-50, current_max_a=50), 3)
    with pytest.raises(FrameError, match=r"current -60\.0 A"):
        v.accept(frames(codec, [0], current_a=-60.0)[0])


def test_crc_and_dlc_reasons_pass_through(codec):
    v = InputValidator(codec, InputLimits(), 3)
    good = frames(codec, [0])[0]
    bad_crc = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                          data=bytes([good.data[0] ^ 1]) + bytes(good.data[1:]))
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                        data=good.data[:6])
    for frame, reason in ((bad_crc, "crc"), (short, "dlc")):
        with pytest.raises(FrameError) as info:
            v.accept(frame)
        assert info.value.reason == reason
    assert v.accept(good)[1] == 1


def test_implausible_voltage_step_is_rejected_until_resync(codec):
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    v.accept(codec.encode_measurement(Measurement(0, 0.0, 3.30)))
    v.accept(codec.encode_measurement(Measurement(1, -20.0, 3.05)))  # 0.25 V <= 0.1 + 0.4
    with pytest.raises(FrameError, match="implausible voltage step") as info:
        v.accept(codec.encode_measurement(Measurement(2, -20.0, 3.30)))  # 0.25 V at ΔI = 0
    assert info.value.reason == "range"
    assert v.accept(codec.encode_measurement(Measurement(3, -20.0, 3.10)))[1] == 2
    v.resync()  # after a stale gap a real change is accepted
    assert v.accept(codec.encode_measurement(Measurement(9, 0.0, 3.60)))[1] == 1


def test_counter_15_with_a_valid_crc_is_a_counter_reject(codec):
    """E2E Profile 1 counts 0..14: 15 is an invalid counter, not a CRC error."""
    v = InputValidator(codec, InputLimits(), 3)
    good = bytearray(frames(codec, [3])[0].data)
    good[1] = (good[1] & 0xF0) | 15
    good[0] = e2e.crc(good, codec.data_id(codec.message(MEASUREMENT)))
    with pytest.raises(FrameError, match="counter 15") as info:
        v.accept(can.Message(arbitration_id=0x120, is_extended_id=False, data=good))
    assert info.value.reason == "counter"
    good[0] ^= 0x01  # and a bad CRC over counter 15 stays a CRC error
    with pytest.raises(FrameError) as info:
        v.accept(can.Message(arbitration_id=0x120, is_extended_id=False, data=good))
    assert info.value.reason == "crc"


def test_plausibility_reference_survives_a_counter_jump(codec):
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    v.accept(codec.encode_measurement(Measurement(0, -10.0, 3.30)))
    with pytest.raises(FrameError, match="jumped by 7"):
        v.accept(codec.encode_measurement(Measurement(7, -10.0, 3.30)))
    # the sender skipped ahead (the next frame continues the jump): accepted as before,
    # but a far voltage is still checked against the last accepted sample
    with pytest.raises(FrameError, match="implausible voltage step") as info:
        v.accept(codec.encode_measurement(Measurement(8, -10.0, 2.60)))
    assert info.value.reason == "range"
    with pytest.raises(FrameError, match="implausible voltage step"):
        v.accept(codec.encode_measurement(Measurement(9, -10.0, 2.60)))
    assert v.accept(codec.encode_measurement(Measurement(10, -10.0, 3.29)))[1] == 3
    assert v.foreign_frames == 0


def test_lost_samples_beyond_the_window_resynchronise_on_the_next_frame(codec):
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    got = []
    for c in (0, 1, 2, 9, 10, 11):
        try:
            got.append(v.accept(frames(codec, [c])[0])[1])
        except FrameError as exc:
            got.append(exc.reason)
    assert got == [1, 1, 1, "counter", 1, 1]
    assert v.foreign_frames == 0


@pytest.mark.parametrize("current_a", [0.0, -60.0])  # dropout, doubled reading
def test_a_current_glitch_without_a_voltage_step_is_rejected(codec, current_a):
    """−30 A at 3.10 V: a reading of 0 A or −60 A at the same voltage is a sensor glitch
    (a real step would move the voltage by Rb·ΔI ≈ 0.3 V); the next real sample passes."""
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    v.accept(codec.encode_measurement(Measurement(0, -30.0, 3.100)))
    with pytest.raises(FrameError, match="implausible current step") as info:
        v.accept(codec.encode_measurement(Measurement(1, current_a, 3.101)))
    assert info.value.reason == "range"
    assert v.accept(codec.encode_measurement(Measurement(2, -29.0, 3.108)))[1] == 2
    # a real step of the same size, with the voltage following, is accepted
    m, _ = v.accept(codec.encode_measurement(
        Measurement(3, current_a, 3.108 + 0.0095 * (current_a + 29.0))))
    assert m.current_a == current_a


def test_udds_passes_and_current_glitches_in_it_are_caught(codec):
    """A simulated UDDS with sensor noise: no real sample rejected; a 0 A or 2x current
    sample at 40 random points with |I| > 3 A is rejected at every point."""
    from sim import scenario
    rec = scenario.make_recording("udds", soc0=0.9, seed=1)
    rng = np.random.default_rng(3)
    loaded = np.flatnonzero(np.abs(rec.current_a) > 3.0)
    glitches = {int(k): rng.choice([0.0, 2.0]) for k in rng.choice(loaded[1:], 40, False)}
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    rejected = []
    for k, (i, u) in enumerate(zip(rec.current_a, rec.voltage_v, strict=True)):
        reading = i * glitches[k] if k in glitches else i
        try:
            v.accept(codec.encode_measurement(Measurement(k % 15, float(reading), float(u))))
        except FrameError as exc:
            assert exc.reason == "range"
            rejected.append(k)
    assert rejected == sorted(glitches)


def interleaved(codec, offset, n):
    """Two pack nodes on one ID: A counts k, B k + offset, B's frames 50 ms after A's."""
    out = []
    for k in range(n):
        for src, c in (("A", k), ("B", k + offset)):
            out.append((src, codec.encode_measurement(Measurement(c % 15, -5.0, 3.3))))
    return out


@pytest.mark.parametrize("offset", range(15))
def test_two_interleaved_senders_one_sequence_is_used(codec, offset):
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    used, periods = [], []
    for src, f in interleaved(codec, offset, 60):
        try:
            periods.append(v.accept(f)[1])
            used.append(src)
        except FrameError as exc:
            assert exc.reason == "counter"
    assert len(set(used[2:])) == 1  # locked to one sender after at most two samples
    assert periods[2:] == [1] * (len(periods) - 2)  # one period per sample: real time
    assert sum(periods) <= len(periods) + 3
    assert v.foreign_frames >= 55


def random_frames(codec, rng, n, protected_share):
    """``n`` random 8-byte frames on 0x120; ``protected_share`` of them get a valid E2E CRC
    over a random counter 0..14 (the others pass the 8-bit CRC by chance, 1 in 256)."""
    data_id = codec.data_id(codec.message(MEASUREMENT))
    out = []
    for _ in range(n):
        data = bytearray(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
        if rng.random() < protected_share:
            e2e.protect(data, data_id, int(rng.integers(0, e2e.COUNTER_MODULO)))
        out.append(can.Message(arbitration_id=0x120, is_extended_id=False, data=data))
    return out


@pytest.mark.parametrize("protected_share", [0.0, 0.125, 1.0])
def test_random_frames_passing_the_crc_cannot_move_the_counter_reference(codec,
                                                                         protected_share):
    """A `cangen -I 120 -L 8 -g 0`-like flood, 100 random frames between two samples of a
    real 10 Hz UDDS stream (1000/s), some with a deliberately valid CRC: >= 99 % of the
    real samples are accepted, one period each (measured 100 %; it was 90.7 % with chance
    CRCs only, 32.0 % with 1 in 8 valid, 30.5 % with all valid: the random counters moved
    the reference), and no random frame counts as a second sender."""
    from sim import scenario
    rec = scenario.make_recording("udds", soc0=0.9, seed=1).slice(0, 1000)
    rng = np.random.default_rng(5)
    v = InputValidator(codec, InputLimits(), max_counter_jump=3)
    periods, crc_passed = [], 0
    for k, (i, u) in enumerate(zip(rec.current_a, rec.voltage_v, strict=True)):
        with contextlib.suppress(FrameError):
            periods.append(v.accept(codec.encode_measurement(
                Measurement(k % 15, float(i), float(u))))[1])
        for frame in random_frames(codec, rng, 100, protected_share):
            with pytest.raises(FrameError) as info:
                v.accept(frame)
            crc_passed += info.value.reason not in ("crc", "dlc")
    expected = len(rec) * 100 * (protected_share + (1.0 - protected_share) / 256)
    assert crc_passed >= 0.8 * expected  # the flood is what it says
    assert len(periods) >= 0.99 * len(rec)
    assert sum(periods) == len(periods)
    assert v.foreign_frames == 0
