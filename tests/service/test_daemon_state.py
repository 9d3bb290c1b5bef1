"""The daemon in-process on python-can's ``virtual`` bus with a state file: it resumes the
saved SOC, survives a corrupted file (OCV start, a clear log line), and saves at exit."""

import dataclasses
import logging
import os
import re
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from kernels import kernel

from bms_node import persistence
from bms_node.can.codec import BmsCodec, Status
from bms_node.can.cycles import CycleAssembler
from bms_node.cli import main
from bms_node.model.cell import load_cell
from bms_node.service.config import load_config, with_overrides
from bms_node.service.daemon import Daemon
from sim.node import PackNode
from sim.scenario import make_recording

NODE_YAML = Path(__file__).resolve().parents[2] / "config" / "node.yaml"


class Running:
    """A daemon on its own thread plus a monitor and a pack-node bus on ``channel``."""

    def __init__(self, channel: str, state: Path, initial_soc: float | None) -> None:
        cfg = with_overrides(load_config(NODE_YAML), interface="virtual", channel=channel,
                             estimator="ekf-dpr", initial_soc=initial_soc, state_file=state)
        self.cfg = dataclasses.replace(cfg, log_level="warning")
        cell = load_cell(cfg.cell)
        self.daemon = Daemon(self.cfg, lambda: kernel("ekf-dpr", cell,
                                                              soc0=initial_soc))
        self.monitor = can.Bus(interface="virtual", channel=channel)
        self.pack = can.Bus(interface="virtual", channel=channel)
        self.asm, self.cycles = CycleAssembler(BmsCodec()), []
        self.thread = threading.Thread(target=self.daemon.run)
        self.thread.start()

    def collect(self, until, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not until():
            frame = self.monitor.recv(0.05)
            if frame is not None and (c := self.asm.add(frame)) is not None:
                self.cycles.append(c)
        assert until()

    def play(self, samples: int, start: int = 0) -> None:
        rec = make_recording("udds", seed=1).slice(start, start + samples)
        PackNode(self.pack, BmsCodec(), rec, time_scale=20).play()

    def stop(self) -> None:
        self.daemon.stop()
        self.thread.join(10.0)
        self.monitor.shutdown()
        self.pack.shutdown()
        assert not self.thread.is_alive()


@pytest.fixture
def channel():
    return f"bms-state-{uuid.uuid4().hex[:8]}"


def test_resume_corrupt_and_save_at_exit(channel, tmp_path, caplog):
    state = tmp_path / "state.json"
    first = Running(channel, state, initial_soc=0.7)
    try:
        first.collect(lambda: first.cycles)
        first.play(40)
        first.collect(lambda: first.cycles[-1].rx_accepted == 40)
    finally:
        first.stop()
    last = first.cycles[-1]
    saved = persistence.StateStore(state).load()  # written at exit (and while running)
    assert saved["estimate"]["soc"] == [pytest.approx(last.soc, abs=1e-4)]  # one per cell

    second = Running(channel, state, initial_soc=None)
    try:
        second.collect(lambda: second.cycles)
        resumed = second.cycles[0]  # published before any sample: the saved SOC
        assert resumed.status is not Status.INITIALIZING
        assert resumed.soc == pytest.approx(last.soc, abs=1e-4)
    finally:
        second.stop()

    state.write_text(state.read_text().replace('"soc"', '"sOc"', 1))
    with caplog.at_level(logging.ERROR, logger="bms_node"):
        third = Running(channel, state, initial_soc=None)
        try:
            third.collect(lambda: third.cycles)
            assert third.cycles[0].status is Status.INITIALIZING
            third.play(5, start=40)
            third.collect(lambda: third.cycles[-1].rx_accepted == 5)
            assert third.cycles[-1].status in (Status.CONVERGING, Status.TRACKING)
        finally:
            third.stop()
    assert any("cannot resume: state file" in r.getMessage() and "checksum" in r.getMessage()
               and "(OCV)" in r.getMessage() for r in caplog.records), caplog.text


def test_resume_widens_for_the_time_off_and_refuses_an_old_state(channel, tmp_path, caplog):
    """The same state file stamped 2 s ago resumes with the SOC σ widened (log line) and
    stamped 1 h ago (32 A could have moved the SOC anywhere) is refused: OCV start; the
    save at exit carries the last sample's time, not the exit's."""
    state = tmp_path / "state.json"
    first = Running(channel, state, initial_soc=0.7)
    try:
        first.collect(lambda: first.cycles)
        first.play(20)
        first.collect(lambda: first.cycles[-1].rx_accepted == 20)
        time.sleep(1.0)  # no input for 1 s before the exit
    finally:
        first.stop()
    store = persistence.StateStore(state)
    saved = store.read()
    assert time.time() - saved.saved_at_unix_s >= 1.0
    std = saved.payload["estimate"]["soc_std"][0]
    for age_s, words in ((2.0, "resumed from state file"), (3600.0, "cannot resume")):
        store.save(saved.payload, time.time() - age_s)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="bms_node"):
            run = Running(channel, state, initial_soc=None)
            try:
                run.collect(lambda r=run: r.cycles)
            finally:
                run.stop()
        line = next(r.getMessage() for r in caplog.records if words in r.getMessage())
        print(line)
        if age_s == 2.0:
            assert run.cycles[0].soc_std > std and "1σ widened by" in line
        else:
            assert run.cycles[0].status is Status.INITIALIZING
            # the age is measured at the daemon's start, a second or so after the stamp
            age = re.search(r"saved (\d+) s ago; at up to 32 A", line)
            assert age is not None and 3600 <= int(age.group(1)) <= 3610, line
            assert "(OCV)" in line


@pytest.fixture
def restore_logging():
    """``bms-node run`` configures the bms_node logger: start from none (a handler an earlier
    test's run left behind writes to that test's closed capture: tests/can/test_signal_map
    calls run), undo it for the other tests."""
    logger = logging.getLogger("bms_node")
    saved = logger.handlers[:], logger.level, logger.propagate
    logger.handlers[:], logger.level, logger.propagate = [], logging.NOTSET, True
    yield
    logger.handlers[:], logger.level, logger.propagate = saved


def test_a_second_daemon_on_the_same_state_file_refuses(channel, tmp_path, capsys,
                                                        restore_logging):
    state = tmp_path / "state.json"
    first = Running(channel, state, initial_soc=0.7)
    try:
        first.collect(lambda: first.cycles)
        status = main(["run", "--config", str(NODE_YAML), "--interface", "virtual",
                       "--channel", channel, "--estimator", "ekf-dpr", "--initial-soc", "0.7",
                       "--state-file", str(state)])
        # (the first daemon, in this process, logs through the handler run installed)
        captured = capsys.readouterr().err
        err = [line for line in captured.splitlines()
               if "bms_node.run" in line or "Traceback" in line]
        first.play(10)
        first.collect(lambda: first.cycles[-1].rx_accepted == 10)  # the first one unharmed
    finally:
        first.stop()
    assert status == 78
    assert len(err) == 1, captured
    assert (f"state file {state}: is in use by another process (pid {os.getpid()}; lock "
            f"{tmp_path / '.state.json.lock'}): refused") in err[0]
    assert persistence.StateStore(state).load()["estimate"]["soc"] == [pytest.approx(
        first.cycles[-1].soc, abs=1e-4)]  # saved at exit by the first daemon


def test_a_hand_edited_state_with_a_recomputed_checksum_is_not_resumed(channel, tmp_path,
                                                                       caplog):
    """previous_current_a 1e308, saved through StateStore (so the checksum fits): refused
    at the start (OCV start, one ERROR line naming the field), no FAULT afterwards."""
    state = tmp_path / "state.json"
    first = Running(channel, state, initial_soc=0.7)
    try:
        first.collect(lambda: first.cycles)
        first.play(20)
        first.collect(lambda: first.cycles[-1].rx_accepted == 20)
    finally:
        first.stop()
    store = persistence.StateStore(state)
    saved = store.read()
    saved.payload["estimator"]["previous_current_a"] = 1e308
    store.save(saved.payload, saved.saved_at_unix_s)
    with caplog.at_level(logging.INFO, logger="bms_node"):
        second = Running(channel, state, initial_soc=None)
        try:
            second.collect(lambda: second.cycles)
            assert second.cycles[0].status is Status.INITIALIZING
            second.play(10, start=20)
            second.collect(lambda: second.cycles[-1].rx_accepted == 10)
        finally:
            second.stop()
    assert Status.FAULT not in {c.status for c in second.cycles}
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"cannot resume: state file {state}: "
                               "estimator.previous_current_a = 1e+308 outside [-100, 100] A")
    assert lines[0].endswith("(OCV)")
