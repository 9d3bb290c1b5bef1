"""BMS_PowerLimits / BMS_PowerLimitsW (bms_node.can.power): what a receiver decodes from
the frames of a pack's limits, through the DBC with its E2E check."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node import resources
from bms_node.can import power as frames
from bms_node.can.codec import BmsCodec, FrameError
from bms_node.estimation import power
from bms_node.model.cell import load_cell


@pytest.fixture(scope="module")
def limits() -> power.PowerLimits:
    cell = load_cell(resources.cell_path("lfp-8ah"))
    soc = np.array([0.5, 0.08, 0.97, 0.6])
    c = soc.size
    view = power.FilterView(
        soc=soc, soc_std=np.full(c, 0.01), up_v=np.zeros(c), up_std_v=np.full(c, 0.002),
        soc_up_cov=np.zeros(c), capacity_ah=np.full(c, cell.capacity_ah), rb_factor=np.ones(c),
        rp_factor=np.ones(c), slow_v=np.zeros(c), effective_current_c=np.zeros(c), wp=0.0,
        fast_std_v=0.01, model_std_v=0.04)
    return power.limits(cell, view, power.PowerSettings())


def test_frames_carry_the_pack_limits_rounded_down(limits: power.PowerLimits) -> None:
    codec = BmsCodec(messages=frames.MESSAGES)
    out = frames.encode_power_limits(codec, limits)
    assert [f.arbitration_id for f in out] == [812, 813] * 3
    decoded = [codec.decode(f) for f in out]
    for k, horizon in enumerate(limits.horizons_s):
        (name, amps), (name_w, watts) = decoded[2 * k], decoded[2 * k + 1]
        assert (name, name_w) == (frames.POWER_LIMITS, frames.POWER_LIMITS_W)
        assert amps["PowLim_Horizon"] == watts["PowLimW_Horizon"] == horizon
        for signal, value in (("ChargeCurrentLimit", limits.pack_charge_current_a[k]),
                              ("DischargeCurrentLimit", limits.pack_discharge_current_a[k])):
            assert abs(value) - 0.1 < amps[signal] <= abs(value) + 1e-9, signal
        for signal, value in (("ChargePowerLimit", limits.charge_power_w[k]),
                              ("DischargePowerLimit", limits.discharge_power_w[k])):
            assert abs(value) - 1.0 < watts[signal] <= abs(value) + 1e-9, signal
        # cell 3 (0.97) fills first, cell 2 (0.08) empties first: 1-based on the bus
        assert (amps["ChargeLimitCell"], amps["DischargeLimitCell"]) == (3, 2)
    counters = [codec.decode(f)[1]["PowLim_Counter"]
                for f in frames.encode_power_limits(codec, limits)[::2]]
    assert counters == [3, 4, 5]  # one counter per message, on from the first cycle's


def test_a_corrupted_frame_is_refused(limits: power.PowerLimits) -> None:
    codec = BmsCodec(messages=frames.MESSAGES)
    frame = frames.encode_power_limits(codec, limits)[0]
    frame.data[3] ^= 0x10
    with pytest.raises(FrameError, match="CRC") as info:
        codec.decode(frame)
    assert info.value.reason == "crc"
