"""Current profiles at 10 Hz: drive cycles, CC/pulse/rest, Table 6 and identification tests.

``build(name, **options) -> Profile``. Currents in A, positive = charge; C-rates are
converted with ``capacity_ah`` (default 8 Ah, the paper's cell). Each profile's sample
``k`` is the current over ``(t[k−1], t[k]]`` (see :mod:`sim.cell`); time starts at 0.

Names and options (all keyword, all optional unless marked):

- ``udds``, ``us06``, ``hwfet``: drive cycle through :class:`sim.vehicle.Vehicle`, scaled
  so that one UDDS removes ``udds_soc_drop`` (0.4) of capacity; US06/HWFET use the same
  scale (same vehicle). ``repeat`` (1).
- ``cc``: ``c_rate`` or ``current_a`` (required), ``duration_s`` (3600).
- ``pulse``: ``c_rate`` or ``current_a`` (required), ``duration_s`` (30),
  ``rest_before_s`` (60), ``rest_after_s`` (300).
- ``rest``: ``duration_s`` (600).
- ``validation``: Table 6, ``cycles`` (4) of: charge 1.5C 1620 s → UDDS → charge 1C 1200 s
  → UDDS → discharge 2.5C 300 s → rest 620 s. Start at SOC 0.1.
- ``ident-pulse``: Section 3.1 pulse test. Start full and rested (SOC 1). At each SOC
  ``0.9, 0.8, …, 0.1``: step down 10 % at 0.5C, rest ``step_rest_s`` (1800), then for each
  rate in ``rates_c`` (0.5, 1, 2, 3): discharge pulse 30 s, rest ``pulse_rest_s`` (300),
  charge pulse 30 s, rest ``pulse_rest_s`` (net zero charge per pair).
- ``ident-cc``: constant-current runs between SOC 0.9 and 0.1 (clear of the steep OCV
  ends). Start full and rested; discharge 10 % at 0.5C and rest. For each rate in
  ``rates_c`` (0.5, 1, 2): a 30 s ±1.5C dither (so the run starts from a fluctuating
  current, as after driving), discharge 80 % of capacity, rest ``rest_s`` (1800), dither,
  charge 80 %, rest.
- ``ident-ocv``: low-rate OCV run. Start full and rested. Rest ``rest_s`` (3600), discharge
  at ``rate_c`` (0.05) from full to empty, rest, charge back to full, rest.

Every name also takes ``park_s`` (0): after the profile, this long at 0 A (the vehicle
parked, its BMS still awake), as ``bms-sim`` plays by default.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim import vehicle

RATE_HZ = 10.0
DT_S = 1.0 / RATE_HZ
DEFAULT_CAPACITY_AH = 8.0
#: share of capacity one UDDS draws; sets the vehicle's power scale for every drive cycle
UDDS_SOC_DROP = 0.4


@dataclass(frozen=True)
class Profile:
    """A current profile: ``time_s`` (s, from 0, 10 Hz), ``current_a`` (A, charge > 0),
    ``segment`` (a label per sample, object array of str)."""

    time_s: np.ndarray
    current_a: np.ndarray
    segment: np.ndarray

    def __len__(self) -> int:
        return len(self.time_s)


@dataclass(frozen=True)
class Segment:
    """A piece of a profile before concatenation: currents (A) at 10 Hz and a label."""

    current_a: np.ndarray
    label: str


def constant(current_a: float, duration_s: float, label: str) -> Segment:
    """A constant current (A) held for ``duration_s`` (rounded to whole 0.1 s samples)."""
    if duration_s <= 0:
        raise ValueError(f"segment {label!r}: duration_s must be > 0, got {duration_s}")
    return Segment(np.full(round(duration_s * RATE_HZ), float(current_a)), label)


def rest(duration_s: float) -> Segment:
    """Open circuit for ``duration_s``."""
    return constant(0.0, duration_s, "rest")


def concatenate(segments: Sequence[Segment]) -> Profile:
    """Join segments into one :class:`Profile` with time from 0 at 10 Hz."""
    current = np.concatenate([s.current_a for s in segments])
    labels = np.concatenate([np.full(len(s.current_a), s.label, dtype=object)
                             for s in segments])
    return Profile(np.arange(len(current)) * DT_S, current, labels)


def _udds_watts_per_amp(capacity_ah: float, soc_drop: float) -> float:
    """Pack watts per cell ampere so that one UDDS removes ``soc_drop`` of capacity."""
    energy_j = float(np.sum(vehicle.drive_cycle_power_w("udds")) * DT_S)
    return energy_j / (soc_drop * capacity_ah * 3600.0)


def drive_cycle(name: str, capacity_ah: float = DEFAULT_CAPACITY_AH,
                udds_soc_drop: float = UDDS_SOC_DROP) -> Segment:
    """Cell current of one drive cycle (see module docstring)."""
    scale = _udds_watts_per_amp(capacity_ah, udds_soc_drop)
    return Segment(vehicle.cell_current_a(vehicle.drive_cycle_power_w(name), scale), name)


def _current(options: dict[str, Any], capacity_ah: float, name: str) -> float:
    if ("c_rate" in options) == ("current_a" in options):
        raise ValueError(f"profile {name!r}: give exactly one of c_rate or current_a")
    if "current_a" in options:
        return float(options.pop("current_a"))
    return float(options.pop("c_rate")) * capacity_ah


def _label(kind: str, c_rate: float) -> str:
    return f"{kind}_{abs(c_rate):g}c"


def _dither(capacity_ah: float) -> list[Segment]:
    amp = 1.5 * capacity_ah
    return [constant(amp if i % 2 else -amp, 2.5, "dither") for i in range(12)]


def _validation(capacity_ah: float, cycles: int = 4, udds_soc_drop: float = UDDS_SOC_DROP
                ) -> list[Segment]:
    udds = drive_cycle("udds", capacity_ah, udds_soc_drop)
    c = capacity_ah
    cycle = [constant(1.5 * c, 1620, "charge_1.5c"), udds, constant(1.0 * c, 1200, "charge_1c"),
             udds, constant(-2.5 * c, 300, "discharge_2.5c"), rest(620)]
    return cycle * int(cycles)


def _ident_pulse(capacity_ah: float, rates_c: Sequence[float] = (0.5, 1.0, 2.0, 3.0),
                 step_rest_s: float = 1800.0, pulse_rest_s: float = 300.0) -> list[Segment]:
    out = [rest(step_rest_s)]
    for _ in range(9):
        out += [constant(-0.5 * capacity_ah, 720, "step_discharge"), rest(step_rest_s)]
        for rate in rates_c:
            out += [constant(-rate * capacity_ah, 30, _label("pulse_discharge", rate)),
                    rest(pulse_rest_s),
                    constant(rate * capacity_ah, 30, _label("pulse_charge", rate)),
                    rest(pulse_rest_s)]
    return out


def _ident_cc(capacity_ah: float, rates_c: Sequence[float] = (0.5, 1.0, 2.0),
              rest_s: float = 1800.0) -> list[Segment]:
    out = [rest(rest_s), constant(-0.5 * capacity_ah, 720, "step_discharge"), rest(rest_s)]
    for rate in rates_c:
        duration = 0.8 * 3600.0 / rate
        out += [*_dither(capacity_ah), constant(-rate * capacity_ah, duration,
                                                _label("cc_discharge", rate)), rest(rest_s),
                *_dither(capacity_ah), constant(rate * capacity_ah, duration,
                                                _label("cc_charge", rate)), rest(rest_s)]
    return out


def _ident_ocv(capacity_ah: float, rate_c: float = 0.05, rest_s: float = 3600.0
               ) -> list[Segment]:
    duration = 3600.0 / rate_c
    return [rest(rest_s), constant(-rate_c * capacity_ah, duration, "ocv_discharge"),
            rest(rest_s), constant(rate_c * capacity_ah, duration, "ocv_charge"), rest(rest_s)]


def _single(kind: str) -> Callable[..., list[Segment]]:
    def build_one(capacity_ah: float, **options: Any) -> list[Segment]:
        if kind == "rest":
            return [rest(options.pop("duration_s", 600.0), **options)]
        current = _current(options, capacity_ah, kind)
        c_rate = current / capacity_ah
        label = _label("charge" if current > 0 else "discharge", c_rate)
        if kind == "cc":
            segment = constant(current, options.pop("duration_s", 3600.0), label)
            if options:
                raise TypeError(f"unknown options {sorted(options)}")
            return [segment]
        before = options.pop("rest_before_s", 60.0)
        after = options.pop("rest_after_s", 300.0)
        pulse = constant(current, options.pop("duration_s", 30.0), "pulse_" + label)
        if options:
            raise TypeError(f"unknown options {sorted(options)}")
        return [*([rest(before)] if before > 0 else []), pulse,
                *([rest(after)] if after > 0 else [])]
    return build_one


def _cycle(name: str) -> Callable[..., list[Segment]]:
    def build_cycle(capacity_ah: float, repeat: int = 1, udds_soc_drop: float = UDDS_SOC_DROP
                    ) -> list[Segment]:
        return [drive_cycle(name, capacity_ah, udds_soc_drop)] * int(repeat)
    return build_cycle


BUILDERS: dict[str, Callable[..., list[Segment]]] = {
    **{name: _cycle(name) for name in vehicle.CYCLES},
    "cc": _single("cc"), "pulse": _single("pulse"), "rest": _single("rest"),
    "validation": _validation, "ident-pulse": _ident_pulse, "ident-cc": _ident_cc,
    "ident-ocv": _ident_ocv,
}

#: Start SOC each profile is designed for (used when the caller gives none).
DEFAULT_SOC0 = {"validation": 0.1, "ident-pulse": 1.0, "ident-cc": 1.0, "ident-ocv": 1.0,
                "udds": 0.9, "us06": 0.9, "hwfet": 0.9, "cc": 0.5, "pulse": 0.5, "rest": 0.5}


def build(name: str, **options: Any) -> Profile:
    """Build profile ``name`` (see module docstring for names and options)."""
    if name not in BUILDERS:
        raise ValueError(f"unknown profile {name!r} (have {', '.join(sorted(BUILDERS))})")
    capacity_ah = float(options.pop("capacity_ah", DEFAULT_CAPACITY_AH))
    if capacity_ah <= 0:
        raise ValueError(f"profile {name!r}: capacity_ah must be > 0, got {capacity_ah}")
    park_s = float(options.pop("park_s", 0.0))
    if not (math.isfinite(park_s) and park_s >= 0.0):
        raise ValueError(f"profile {name!r}: park_s must be finite and >= 0, got {park_s}")
    try:
        segments = BUILDERS[name](capacity_ah, **options)
    except TypeError as exc:
        raise ValueError(f"profile {name!r}: bad option: {exc}") from None
    return park(concatenate(segments), park_s)


def park(profile: Profile, park_s: float) -> Profile:
    """``profile`` followed by ``park_s`` at 0 A (labelled ``park``; whole 0.1 s samples,
    none for 0)."""
    samples = round(park_s * RATE_HZ)
    if samples <= 0:
        return profile
    start = profile.time_s[-1] + DT_S if len(profile.time_s) else 0.0
    return Profile(np.concatenate([profile.time_s, start + np.arange(samples) * DT_S]),
                   np.concatenate([profile.current_a, np.zeros(samples)]),
                   np.concatenate([profile.segment, np.full(samples, "park", dtype=object)]))
