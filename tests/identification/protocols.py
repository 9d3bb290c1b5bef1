"""Section 3.1 style test protocols (lists of sim.profiles segments) the identification
tests run through the ground-truth cell."""

from sim import profiles


def pulse_steps(capacity_ah: float) -> list:
    """A discharge pulse test: 3 × (0.5C step of 1440 s, 1200 s rest, ±1C and ±2C 30 s
    pulses, each followed by 300 s rest), after a 600 s rest (currents in A)."""
    c = capacity_ah
    steps = [profiles.rest(600)]
    for _ in range(3):
        steps += [profiles.constant(-0.5 * c, 1440, "step"), profiles.rest(1200)]
        for rate in (1.0, 2.0):
            steps += [profiles.constant(-rate * c, 30, "p"), profiles.rest(300),
                      profiles.constant(rate * c, 30, "p"), profiles.rest(300)]
    return steps


def cc_steps(capacity_ah: float) -> list:
    """A 1C discharge and a 1C charge of 2880 s each, between rests."""
    c = capacity_ah
    return [profiles.rest(300), profiles.constant(-c, 2880, "cc_discharge"), profiles.rest(600),
            profiles.constant(c, 2880, "cc_charge"), profiles.rest(300)]
