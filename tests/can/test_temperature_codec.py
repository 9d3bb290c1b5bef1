"""The temperature frames: round trips at 0.1 K, E2E, groups beyond the pack refused."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node.can.codec import DbcError, FrameError
from bms_node.can.temperature import PackTemperature, TemperatureCodec, TemperatureUsed


def test_cell_temperatures_round_trip_at_0p1_k():
    codec = TemperatureCodec(16)
    temps = np.linspace(-20.0, 45.0, 16) + 0.01
    frames = codec.encode_cell_temperatures(9, temps)
    assert len(frames) == 4  # four cells per frame
    got = np.full(16, np.nan)
    for f in frames:
        assert f.arbitration_id == 336
        g = codec.decode_cell_temperatures(f)
        assert g.counter == 9
        got[g.first:g.first + len(g.values)] = g.values
    np.testing.assert_allclose(got, temps, atol=0.05 + 1e-9)
    bad = frames[1]
    bad.data[4] ^= 0x10
    with pytest.raises(FrameError, match="CRC"):
        codec.decode_cell_temperatures(bad)


def test_a_sensor_reading_minus_40_decodes_as_minus_40_and_a_group_past_the_pack_is_refused():
    codec = TemperatureCodec(5)
    frames = codec.encode_cell_temperatures(0, [-40.0, -60.0, 25.0, 200.0, 10.0])
    g = codec.decode_cell_temperatures(frames[0])
    assert g.values == pytest.approx((-40.0, -40.0, 25.0, 164.7))  # saturated to the range
    big = TemperatureCodec(16).encode_cell_temperatures(0, np.zeros(16))
    with pytest.raises(FrameError, match="beyond the pack"):
        codec.decode_cell_temperatures(big[3])


def test_pack_temperature_used_and_truth_round_trip():
    codec = TemperatureCodec(3)
    frame = codec.encode_pack_temperature(4, readings_c=np.array([1.0, 3.2, 2.0]),
                                          ambient_c=-5.0)
    assert frame.arbitration_id == 320
    got = codec.decode_pack_temperature(frame)
    assert got == PackTemperature(4, pytest.approx(1.0), pytest.approx(3.2),
                                  pytest.approx(-5.0), 3)
    used = TemperatureUsed(0.5, 3.1, 2, 1)
    out = codec.encode_temperature_used(used)
    assert out.arbitration_id == 806
    back = codec.decode_temperature_used(out)
    assert (back.status, back.substituted) == (2, 1)
    assert (back.min_c, back.max_c) == pytest.approx((0.5, 3.1))
    truth = codec.encode_thermal_truth(2, [10.0, 11.0, 12.5])
    assert [f.arbitration_id for f in truth] == [1968]
    assert codec.decode_thermal_truth(truth[0]).values == pytest.approx((10.0, 11.0, 12.5))
    with pytest.raises(FrameError, match="not PACK_Temperature"):
        codec.decode_pack_temperature(out)


def test_more_cells_than_the_dbc_carries_is_a_dbc_error():
    with pytest.raises(DbcError, match="201"):
        TemperatureCodec(201)
