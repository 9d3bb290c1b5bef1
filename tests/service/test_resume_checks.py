"""A resumed state's numbers are range-checked against the cell file and the input limits
(bms_node.persistence.check_resumable, limits from bms_node.service.daemon.resume_limits),
and a re-initialization after a failed step resets whatever a state could have poisoned
(issue 23: ``previous_current_a: 1e308`` with a recomputed checksum FAULTed every sample)."""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import pytest
from kernels import kernel

from bms_node import persistence
from bms_node.can.codec import BmsCodec, Measurement, Status
from bms_node.estimation import gaussian
from bms_node.model.cell import load_cell
from bms_node.service.config import load_config
from bms_node.service.daemon import resume_limits
from bms_node.service.node import Node
from sim.scenario import make_recording

NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"
CFG = load_config(NODE_YAML)
CELL = load_cell(CFG.cell)
CODEC = BmsCodec()


def _driven(name: str, samples: int = 3000) -> Node:
    """A node with a real estimator after ``samples`` UDDS samples (10 Hz)."""
    node = Node(kernel(name, CELL, soc0=0.8, seed=1), CODEC, CFG, 0.0)
    rec = make_recording("udds", seed=1).slice(0, samples)
    for k in range(samples):
        frame = CODEC.encode_measurement(Measurement(k % 15, float(rec.current_a[k]),
                                                     float(rec.voltage_v[k])))
        node.on_frame(frame, 0.1 * k)
    assert node.initialized and not node.fault
    return node


@pytest.fixture(scope="module")
def payloads() -> dict[str, dict]:
    return {name: _driven(name).snapshot() for name in ("ekpf-dpr", "ekf-dpr", "ekf-thevenin")}


def test_state_rows_checked_are_the_estimators():
    assert (persistence._UP_ROW, persistence._BIAS_ROW, persistence._P00_ROW,
            persistence._P11_ROW, persistence._P22_ROW) == (
        gaussian.UP, gaussian.BIAS, gaussian.P00, gaussian.P11, gaussian.P22)


@pytest.mark.parametrize("name", ["ekpf-dpr", "ekf-dpr", "ekf-thevenin"])
def test_states_of_real_runs_pass(payloads, name, tmp_path):
    est = kernel(name, CELL)
    persistence.check_resumable(tmp_path, payloads[name], resume_limits(CFG, est))


def _set(path: tuple, value):
    def edit(payload: dict) -> None:
        target = payload
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return edit


@pytest.mark.parametrize(("edit", "field"), [
    (_set(("estimator", "previous_current_a"), 1e308), "estimator.previous_current_a = 1e+308"),
    (_set(("estimator", "previous_current_a"), -150.0), "estimator.previous_current_a = -150.0"),
    (_set(("estimator", "transient_a"), 1e9), "estimator.transient_a = 1000000000.0"),
    (_set(("estimator", "transient_a"), -1.0), "estimator.transient_a = -1.0"),
    (_set(("estimator", "excess_v2"), [1e3, 0.0]), "estimator.excess_v2[0] = 1000.0"),
    (_set(("estimator", "excess_v2"), [0.0, -1e-3]), "estimator.excess_v2[1] = -0.001"),
    (_set(("estimator", "slow_v"), 50.0), "estimator.slow_v = 50.0"),
    (_set(("estimator", "state", gaussian.UP, 0), 1e3), "estimator.state[1][0] (Up)"),
    (_set(("estimator", "state", gaussian.BIAS, 3), -7.0), "estimator.state[2][3] (bias)"),
    (_set(("estimator", "state", gaussian.P00, 0), 2.0), "(SOC variance) = 2.0"),
    (_set(("estimator", "state", gaussian.P11, 0), 1e6), "(Up variance)"),
    (_set(("estimator", "wp_tracker", "previous_current_a"), 1e308),
     "estimator.wp_tracker.previous_current_a"),
    (_set(("estimator", "wp_tracker", "window", 0, 0), 1e5), "wp_tracker.window[0] current"),
    (_set(("estimator", "wp_tracker", "sums", 2), 1e300), "estimator.wp_tracker.sums[2]"),
    (_set(("estimate", "rp_ohm"), 1e6), "estimate.rp_ohm = 1000000.0"),
    (_set(("estimate", "up_v"), -1e9), "estimate.up_v"),
    (_set(("estimate", "soc_std"), 5.0), "estimate.soc_std = 5.0"),
    (_set(("estimate", "wp"), float("inf")), "estimate.wp = inf"),
])
def test_absurd_values_are_refused_naming_the_field(payloads, edit, field, tmp_path):
    payload = copy.deepcopy(payloads["ekpf-dpr"])
    edit(payload)
    est = kernel("ekpf-dpr", CELL)
    with pytest.raises(persistence.StatePayloadError) as info:
        persistence.check_resumable(tmp_path / "state.json", payload, resume_limits(CFG, est))
    message = str(info.value)
    assert message.startswith(f"state file {tmp_path / 'state.json'}: ") and field in message
    assert "no run gives that, not resumed" in message and "\n" not in message


def test_limits_come_from_the_cell_the_input_limits_and_the_sensor():
    est = kernel("ekf-dpr", CELL)
    limits = resume_limits(CFG, est)
    lim = CFG.input_limits
    assert limits.current_min_a == min(CELL.limits.current_min_a, lim.current_min_a)
    assert limits.current_max_a == max(CELL.limits.current_max_a, lim.current_max_a)
    assert limits.voltage_max_v == CELL.limits.voltage_max_v
    span = limits.current_max_a - limits.current_min_a
    assert limits.transient_max_a == pytest.approx(
        span * (1 + est.config.transient_tau_s / CFG.timing.sample_period_s))


def test_reinit_after_a_failed_step_resets_what_a_state_poisoned(payloads, caplog):
    """Resumed (unchecked, as from an older daemon) with previous_current_a 1e308: the first
    step fails (FAULT), the re-initialization from the voltage starts from the estimator as
    made, and every later step succeeds (on main bbd2446 every sample FAULTed)."""
    payload = copy.deepcopy(payloads["ekf-dpr"])
    payload["estimator"]["previous_current_a"] = 1e308
    node = Node(kernel("ekf-dpr", CELL, soc0=0.5), CODEC, CFG, 0.0)
    node.restore(payload, 0.0)
    statuses = []
    with caplog.at_level(logging.ERROR, logger="bms_node"):
        for k in range(20):
            frame = CODEC.encode_measurement(Measurement(k % 15, -2.0, 3.3))
            statuses.append(node.on_frame(frame, 0.1 * k) and node.status)
    failures = [r for r in caplog.records if "estimator step failed" in r.getMessage()]
    assert len(failures) == 1
    assert statuses[0] is Status.FAULT and Status.FAULT not in statuses[1:]
    saved = node.estimator.snapshot()
    assert saved["previous_current_a"] == -2.0
    assert saved["wp_tracker"]["previous_current_a"] == -2.0
