"""Input acceptance: counter semantics and rejection reasons."""

import can
import pytest

from bms_node.can.codec import BmsCodec, FrameError, Measurement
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
