"""Starts through Node with the shipped estimator (ekpf-dpr) on the simulated cell
(issue 11, items 2 and 3): a start under load, a state saved before the pack was charged
with the daemon off, and a fresh state."""

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
from kernels import kernel

from bms_node.can.codec import BmsCodec, Measurement, Status
from bms_node.estimation import load_config as load_estimator_config
from bms_node.model.cell import load_cell
from bms_node.recording import Recording
from bms_node.service.config import load_config
from bms_node.service.node import Node
from sim import profiles
from sim.scenario import make_recording

NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"
CFG = load_config(NODE_YAML)
CELL = load_cell(CFG.cell)
CODEC = BmsCodec()


def feed(node: Node, rec: Recording) -> tuple[np.ndarray, ...]:
    """Every sample of ``rec`` at 10 Hz; returns the published SOC, σ and status per sample
    (index 0: before the first sample)."""
    soc, std, status = [node.estimate.soc[0]], [node.estimate.soc_std[0]], [node.status]
    for k, (i, u) in enumerate(zip(rec.current_a, rec.voltage_v, strict=True)):
        node.on_frame(CODEC.encode_measurement(Measurement(k % 15, float(i), float(u))),
                      0.1 * k)
        soc.append(node.estimate.soc[0])
        std.append(node.estimate.soc_std[0])
        status.append(node.status)
    return np.array(soc), np.array(std), np.array(status)


def untrue_tracking(soc, std, status, truth) -> np.ndarray:
    """Samples published as TRACKING with |error| > 2σ."""
    return (status == Status.TRACKING) & (np.abs(soc - truth) > 2.0 * std)


def saved_state(soc: float) -> dict:
    """A converged state at ``soc`` (σ ≈ 1 %, 10 s at rest), as the node saves it."""
    config = load_estimator_config(CFG.estimator)
    narrow = dataclasses.replace(config, soc0_std=0.01, particles=dataclasses.replace(
        config.particles, initial_uniform=0.0))
    node = Node(kernel(narrow, CELL, soc0=soc, seed=4), CODEC,
                dataclasses.replace(CFG, initial_soc=soc), 0.0)
    feed(node, make_recording(profiles.concatenate([profiles.rest(10.0)]), soc0=soc, seed=2))
    assert abs(node.estimate.soc[0] - soc) < 0.005 and node.estimate.soc_std[0] < 0.012
    return node.snapshot()


def fresh_node() -> Node:
    return Node(kernel(CFG.estimator, CELL, seed=0), CODEC, CFG, 0.0)


@pytest.fixture(scope="module")
def charged_offline() -> Recording:
    """The pack at 20 %, charged at 1C to 90 % and left 1 h with the daemon off (6120 s),
    then what the daemon sees: 10 min at rest, the first 10 min of a UDDS."""
    off = [profiles.constant(8.0, 0.7 * 3600.0, "charge"), profiles.rest(3600.0)]
    rec = make_recording(profiles.concatenate(
        [*off, profiles.rest(600.0), profiles.drive_cycle("udds")]), soc0=0.2, seed=1)
    start = sum(len(s.current_a) for s in off)
    return rec.slice(start, start + 12000)


def test_a_state_from_before_an_offline_charge_is_not_resumed(charged_offline, caplog):
    """Saved at 20 %, the pack charged to 90 % in the 6120 s the daemon was off: 32 A for
    that long could have moved the SOC anywhere, so the state is refused (it resumed at
    20 % ± 1 %: TRACKING with |e| > 2σ on 8738 of these 12 000 samples, -69.6 % after the
    rest). The start from the voltage never reports TRACKING with |e| > 2σ; the pack has
    rested an hour, so 120 s into the rest its voltage moves < 1 µV/s (relaxation left
    -4.4 to +1.8 mV) and narrows the SOC to 82.7-94.1 %, and again at 240 s and 480 s of
    the same rest: measured after the 10 min at rest -0.8 % ± 2.2 %, after 10 min of UDDS
    -0.8 % ± 2.2 % (checked at 120 s only: -1.3 % ± 3.5 %; with a fixed 50 mV allowance for
    relaxation instead: -19.6 % ± 16.9 %)."""
    rec = charged_offline
    node = fresh_node()
    with pytest.raises(ValueError, match=r"saved 6120 s ago; at up to 32 A .* 100 % since"):
        node.restore(saved_state(0.2), off_s=6120.0)
    with caplog.at_level(logging.INFO):
        soc, std, status = feed(node, rec)
    truth = np.r_[rec.soc_true[0], rec.soc_true]
    e = soc - truth
    print(f"after 10 min at rest: error {100 * e[6000]:+.1f} % ± {100 * std[6000]:.1f} %; "
          f"after 10 min of UDDS {100 * e[-1]:+.1f} % ± {100 * std[-1]:.1f} %")
    assert not untrue_tracking(soc, std, status, truth)[1:].any()
    assert ("estimate from the first voltage agrees with the rested voltage, which narrows "
            "it") in caplog.text
    assert "the estimate agrees with the rested voltage, which narrows it" in caplog.text
    assert abs(e[6000]) < 0.02 and abs(e[-1]) < 0.02 and std[6000] < 0.03


def test_a_wrong_clock_is_caught_by_the_first_rest(charged_offline, caplog):
    """The same state stamped 5 s ago (a clock that went back, a copied state file): the
    widening is 0.3 %, so it resumes at 20 % ± 1 % and is TRACKING and wrong until the
    first 30 s at rest; there the rested voltage contradicts it and the SOC restarts on the
    range it allows (69.6-96.8 %), narrowed at 120 s to 82.7-94.1 %: no TRACKING with
    |e| > 2σ from then on; after the 10 min at rest -0.5 % ± 2.3 % (restarted from the
    voltage with a fixed 50 mV allowance instead: -17.9 % ± 15.7 %)."""
    rec = charged_offline
    node = fresh_node()
    extra = node.restore(saved_state(0.2), off_s=5.0)
    assert extra == pytest.approx(32.0 * 5.0 / CELL.capacity_c / np.sqrt(3.0), rel=1e-3)
    with caplog.at_level(logging.INFO):
        soc, std, status = feed(node, rec)
    truth = np.r_[rec.soc_true[0], rec.soc_true]
    bad = untrue_tracking(soc, std, status, truth)
    print(f"untrue TRACKING on {bad.sum()} samples, the last at {np.flatnonzero(bad)[-1]}; "
          f"after 10 min at rest: error {100 * (soc - truth)[6000]:+.1f} % ± "
          f"{100 * std[6000]:.1f} %")
    assert bad[1:300].all() and not bad[301:].any()
    assert "resumed state contradicts the rested voltage: 3.3555 V after 30 s" in caplog.text
    assert "resumed state agrees with the rested voltage, which narrows it" in caplog.text
    assert abs(soc - truth)[6000] < 0.02


def test_a_fresh_state_resumes_with_its_sigma(caplog):
    """Saved at 90 % 5 s ago and the pack still there: resumed with σ widened by 0.3 %, the
    first rest agrees at 120 s (no restart, no restriction: on the plateau its range is
    wider than the estimate), and the estimate stays within 0.2 % for 150 s."""
    rec = make_recording(profiles.concatenate([profiles.rest(150.0)]), soc0=0.9, seed=1)
    node = fresh_node()
    payload = saved_state(0.9)
    node.restore(payload, off_s=5.0)
    saved_std = payload["estimate"]["soc_std"][0]
    assert node.estimate.soc_std[0] == pytest.approx(np.hypot(saved_std, 0.0032), rel=0.01)
    calls: list = []
    node.estimator.init_from_voltage = calls.append
    with caplog.at_level(logging.INFO):
        soc, std, status = feed(node, rec)
    assert calls == []  # not re-initialized from the voltage
    assert "contradicts" not in caplog.text  # nor restarted by the estimator's rest check
    assert "resumed state agrees with the rested voltage: 3.350" in caplog.text
    assert "after 120 s at rest" in caplog.text and "narrows" not in caplog.text
    assert np.max(np.abs(soc - 0.9)) < 0.002 and std[-1] < 0.015
    assert status[-1] == Status.TRACKING


def test_a_start_under_30_a_without_state_is_honest():
    """No state, no initial SOC, the first sample under -30 A (true 90 %): the estimate
    starts from knowing nothing and is never TRACKING with |e| > 2σ through 60 s at -30 A,
    10 min of UDDS and 10 min at rest, and the rest, its voltage less the cell file's slow
    branch, places it within 3 % (issue 11): measured at the rest's end +0.5 % ± 2.3 %, the
    rest check taking the hysteresis on its discharge side after 23 % of SOC discharged
    (either side, ± the 4.6 mV half-gap: -3.2 % ± 3.9 %; without the slow branch either:
    -12.0 % ± 10.1 %, the rested voltage on the plateau still 20 mV below the OCV)."""
    udds = profiles.drive_cycle("udds")
    segments = [profiles.constant(-30.0, 60.0, "d30"),
                profiles.Segment(udds.current_a[:6000], "udds"), profiles.rest(600.0)]
    rec = make_recording(profiles.concatenate(segments), soc0=0.9, seed=1)
    assert rec.current_a[0] < -29.0
    node = fresh_node()
    soc, std, status = feed(node, rec)
    truth = np.r_[rec.soc_true[0], rec.soc_true]
    e = soc - truth
    print(f"first sample: {100 * e[1]:+.1f} % ± {100 * std[1]:.1f} %; end of the rest: "
          f"{100 * e[-1]:+.1f} % ± {100 * std[-1]:.1f} %")
    assert not untrue_tracking(soc, std, status, truth)[1:].any()
    assert abs(e[-1]) <= 2.0 * std[-1] and abs(e[-1]) < 0.03 and std[-1] < 0.03
