"""Frame codec: SI ↔ DBC units, E2E protection, rejection reasons."""

import can
import pytest

from bms_node.can import e2e
from bms_node.can.codec import (
    BmsCodec,
    DiagnosticsOut,
    EstimateOut,
    FrameError,
    Measurement,
    Status,
    Truth,
    counter_signal,
)


@pytest.fixture(scope="module")
def codec():
    return BmsCodec()


@pytest.mark.parametrize(("current_a", "voltage_v"), [(0.0, 0.0), (-500.0, 3.2915),
                                                      (8388.607, 1048.575), (-8388.608, 3.6),
                                                      (0.001, 0.001), (-12.345, 2.501)])
def test_measurement_round_trip_to_1ma_1mv(codec, current_a, voltage_v):
    frame = codec.encode_measurement(Measurement(9, current_a, voltage_v))
    assert frame.arbitration_id == 0x120 and len(frame.data) == 8
    got = codec.decode_measurement(frame)
    assert got.counter == 9
    assert got.current_a == pytest.approx(current_a, abs=0.0005 + 1e-9)
    assert got.voltage_v == pytest.approx(voltage_v, abs=0.0005 + 1e-9)


def test_current_sign_convention_is_kept(codec):
    got = codec.decode_measurement(codec.encode_measurement(Measurement(0, -8.0, 3.3)))
    assert got.current_a == pytest.approx(-8.0)


def test_truth_round_trip(codec):
    got = codec.decode_truth(codec.encode_truth(Truth(4, 0.123456, -0.0123)))
    assert (got.counter, got.soc, got.up_v) == (4, pytest.approx(0.12346, abs=6e-6),
                                                pytest.approx(-0.0123, abs=6e-5))


def _frame(codec, **kw):
    frame = codec.encode_measurement(Measurement(1, 1.0, 3.3))
    data = bytearray(frame.data)
    for i, b in kw.get("set", {}).items():
        data[i] = b
    return can.Message(arbitration_id=kw.get("arbitration_id", 0x120), is_extended_id=False,
                       data=data[: kw.get("dlc", 8)], is_remote_frame=kw.get("rtr", False))


def test_wrong_length_is_dlc(codec):
    with pytest.raises(FrameError, match=r"PACK_Measurement \(0x120\): length 7") as info:
        codec.decode_measurement(_frame(codec, dlc=7))
    assert info.value.reason == "dlc"


def test_remote_frame_is_dlc(codec):
    with pytest.raises(FrameError) as info:
        codec.decode_measurement(_frame(codec, rtr=True))
    assert info.value.reason == "dlc"


def test_bad_crc_is_crc(codec):
    with pytest.raises(FrameError, match="E2E CRC mismatch") as info:
        codec.decode_measurement(_frame(codec, set={5: 0x55}))
    assert info.value.reason == "crc"


def test_crc_covers_data_id(codec):
    # a valid measurement payload under the truth frame's ID must fail (masquerading)
    frame = _frame(codec, arbitration_id=0x7A0)
    with pytest.raises(FrameError) as info:
        codec.decode(frame)
    assert info.value.reason == "crc"


def test_unknown_id_named(codec):
    with pytest.raises(FrameError, match="0x555"):
        codec.decode(_frame(codec, arbitration_id=0x555))


def test_outputs_saturate_and_count(codec):
    est = EstimateOut(Status.TRACKING, soc=1.2, soc_std=float("nan"), wp=0.5, up_v=-9.0,
                      rp_ohm=0.0123, innovation_v=0.001)
    diag = DiagnosticsOut(rx_accepted=70000, step_time_s=1.0, missed_cycles=3,
                          rejected={"crc": 4097, "dlc": 2})
    fresh = BmsCodec()
    first = [fresh.decode(f) for f in fresh.encode_outputs(est, diag)]
    second = [fresh.decode(f) for f in fresh.encode_outputs(est, diag)]
    (_, soc), (_, model), (_, d), (_, rx) = first
    assert soc["SOC"] == 100 and soc["SOC_Std"] == 0 and soc["Status"] == Status.TRACKING
    assert soc["Wp"] == pytest.approx(0.5)
    assert model["Up"] == pytest.approx(-3276.8) and model["Rp"] == pytest.approx(12.3)
    assert d["RxAccepted"] == 70000 - 65536 and d["StepTime"] == 65535
    assert rx["RejCrc"] == 1 and rx["RejDlc"] == 2 and rx["RejRange"] == 0
    assert [s[counter_signal(name)] for name, s in first] == [0, 0, 0, 0]
    assert [s[counter_signal(name)] for name, s in second] == [1, 1, 1, 1]


def test_every_output_frame_passes_e2e_check(codec):
    frames = codec.encode_outputs(EstimateOut(Status.CONVERGING, 0.5, 0.05, 0.1, 0.0, 0.001, 0),
                                  DiagnosticsOut(1, 0.001, 0))
    for f in frames:
        assert e2e.check(f.data, f.arbitration_id)
