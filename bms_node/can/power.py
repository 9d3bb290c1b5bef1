"""The state-of-power frames (``dbc/bms.dbc``): BMS_PowerLimits (charge and discharge
current limits and the limiting cells) and BMS_PowerLimitsW (the pack power at them), one
of each per horizon. Values go on the bus as magnitudes rounded down to the signal's
resolution (a limit is never published larger than computed); cells 1-based. E2E as every
frame of the DBC (:meth:`.BmsCodec.encode`).
"""

from __future__ import annotations

import math

import can

from bms_node.can.codec import BmsCodec
from bms_node.estimation.power import PowerLimits

POWER_LIMITS = "BMS_PowerLimits"
POWER_LIMITS_W = "BMS_PowerLimitsW"
#: the messages a codec must be made with to encode these (``BmsCodec(messages=...)``)
MESSAGES = (POWER_LIMITS, POWER_LIMITS_W)


def floored(value: float, step: float) -> float:
    """|``value``| rounded down to a multiple of ``step`` (a hair of float error allowed)."""
    return math.floor(abs(value) / step + 1e-9) * step


def encode_power_limits(codec: BmsCodec, limits: PowerLimits,
                        timestamp: float = 0.0) -> list[can.Message]:
    """The pack's limits as frames: per horizon (in :attr:`PowerLimits.horizons_s` order)
    a BMS_PowerLimits and a BMS_PowerLimitsW, each with its own next alive counter."""
    current = codec.message(POWER_LIMITS).get_signal_by_name("ChargeCurrentLimit").scale
    watts = codec.message(POWER_LIMITS_W).get_signal_by_name("ChargePowerLimit").scale
    frames = []
    for k, horizon in enumerate(limits.horizons_s):
        frames.append(codec.encode(POWER_LIMITS, {
            "PowLim_Horizon": horizon,
            "ChargeCurrentLimit": floored(limits.pack_charge_current_a[k], current),
            "DischargeCurrentLimit": floored(limits.pack_discharge_current_a[k], current),
            "ChargeLimitCell": int(limits.charge_cell[k]) + 1,
            "DischargeLimitCell": int(limits.discharge_cell[k]) + 1}, timestamp=timestamp))
        frames.append(codec.encode(POWER_LIMITS_W, {
            "PowLimW_Horizon": horizon,
            "ChargePowerLimit": floored(limits.charge_power_w[k], watts),
            "DischargePowerLimit": floored(limits.discharge_power_w[k], watts)},
            timestamp=timestamp))
    return frames
