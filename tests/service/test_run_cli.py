"""``bms-node run`` exits with a clear message before touching the bus on bad input."""

import logging
import os
from pathlib import Path

import pytest
import yaml

from bms_node.cli import main
from bms_node.service import daemon

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "bms.dbc"
NODE_YAML = ROOT / "config" / "node.yaml"


@pytest.fixture(autouse=True)
def restore_logging():
    """``bms-node run`` configures the bms_node logger; undo it for the other tests."""
    logger = logging.getLogger("bms_node")
    saved = logger.handlers[:], logger.level, logger.propagate
    yield
    logger.handlers[:], logger.level, logger.propagate = saved


@pytest.mark.parametrize(("argv", "status", "words"), [
    (["--config", "/nonexistent/node.yaml"], 78, "/nonexistent/node.yaml: no such file"),
    (["--initial-soc", "2"], 78, "key 'initial_soc': must be in [0, 1]"),
    (["--estimator", "nope", "--interface", "virtual"], 78, "known names: "),
    (["--interface", "nosuch"], 78, 'nosuch vcan0: interface \'nosuch\' unavailable'),
])
def test_errors(argv, status, words, capsys):
    assert main(["run", *argv]) == status
    assert words in capsys.readouterr().err


@pytest.fixture
def never_serve(monkeypatch):
    """A case that should fail at start-up must never reach the serving loop (it would run
    until stopped): if it does, the test fails at once instead of hanging."""
    def serve(self):
        raise AssertionError("the daemon started serving: the error was not caught")
    monkeypatch.setattr(daemon.Daemon, "_serve", serve)


def _dbc(tmp_path, edit):
    path = tmp_path / "edited.dbc"
    path.write_bytes(edit(DBC.read_bytes()))
    return ["--dbc", str(path)]


def _node(tmp_path, edit):
    data = yaml.safe_load(NODE_YAML.read_text())
    data["dbc"], data["cell"] = str(DBC), str(ROOT / "config" / "cells" / "lfp-8ah.yaml")
    edit(data)
    path = tmp_path / "node.yaml"
    path.write_text(yaml.safe_dump(data))
    return ["--config", str(path)]


def _drop_lines(word):
    return lambda b: b"\n".join(ln for ln in b.split(b"\n") if word not in ln)


def _write(path, data):
    path.write_bytes(data)
    return path


def _fifo(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    return tmp_path / "fifo"


def _symlink(tmp_path):
    (tmp_path / "target").write_text("keep me")
    (tmp_path / "link").symlink_to(tmp_path / "target")
    return tmp_path / "link"


# each case: argv maker (tmp_path -> extra argv), exit status, words the one line must hold
START_UP_CASES = {
    "dbc without PACK_Measurement": (
        lambda t: _dbc(t, lambda b: b.replace(b"PACK_Measurement", b"PACK_Other")),
        78, ["key 'dbc'", "message PACK_Measurement is missing"]),
    "dbc without BMS_SOC": (lambda t: _dbc(t, lambda b: b.replace(b" BMS_SOC:", b" BMS_X:")),
                            78, ["key 'dbc'", "message BMS_SOC is missing"]),
    "dbc without E2EDataID": (lambda t: _dbc(t, _drop_lines(b"E2EDataID")),
                              78, ["key 'dbc'", "attribute E2EDataID is missing"]),
    "unparsable dbc": (lambda t: _dbc(t, lambda b: b"BO_ {{{ garbage\n" + b),
                       78, ["key 'dbc'", "not a valid DBC"]),
    "binary dbc": (lambda t: _dbc(t, lambda b: b"\xff\xfe\x00" * 100),
                   78, ["key 'dbc'", "edited.dbc"]),
    "Voltage renamed": (lambda t: _dbc(t, lambda b: b.replace(b" Voltage :", b" Volts :")),
                        78, ["PACK_Measurement: signal Voltage is missing"]),
    "Counter renamed": (
        lambda t: _dbc(t, lambda b: b.replace(b" Meas_Counter :", b" Alive :")),
        78, ["PACK_Measurement: signal Meas_Counter is missing"]),
    "config a directory": (lambda t: ["--config", str(t)], 78, ["is a directory"]),
    "config not UTF-8": (lambda t: ["--config", str(_write(t / "n.yaml", b"cell: \xff\n"))],
                         78, ["n.yaml: not UTF-8"]),
    "config a FIFO": (lambda t: ["--config", str(_fifo(t))], 78, ["fifo: not a regular file"]),
    "interface kvaser": (lambda t: ["--interface", "kvaser"], 78,
                         ["bus.interface", "kvaser"]),
    "socketcan nosuchiface": (lambda t: ["--interface", "socketcan", "--channel",
                                         "nosuchiface"], 78, ["bus.interface", "nosuchiface"]),
    "receive buffer 2**31": (lambda t: _node(t, lambda d: d["bus"].update(
        receive_buffer_bytes=2**31)), 78, ["key 'bus.receive_buffer_bytes'"]),
    "watchdog 1e-9": (lambda t: _node(t, lambda d: d["timing"].update(watchdog_period_s=1e-9)),
                      78, ["key 'timing.watchdog_period_s'", "[0.01, 10] s"]),
    "stale timeout inf": (lambda t: _node(t, lambda d: d["timing"].update(
        stale_timeout_s=float("inf"))), 78, ["key 'timing.stale_timeout_s'", "inf"]),
    "sample period nan": (lambda t: _node(t, lambda d: d["timing"].update(
        sample_period_s=float("nan"))), 78, ["key 'timing.sample_period_s'"]),
    "seed -1": (lambda t: ["--seed", "-1"], 78, ["key 'seed'", "got -1"]),
    "state file /dev/null": (lambda t: ["--state-file", "/dev/null"], 78,
                             ["key 'state_file'", "/dev/null is a character device"]),
    "state file a FIFO": (lambda t: ["--state-file", str(_fifo(t))], 78,
                          ["key 'state_file'", "is a FIFO"]),
    "state file a symlink": (lambda t: ["--state-file", str(_symlink(t))], 78,
                             ["key 'state_file'", "is a symbolic link"]),
    "state file a node.yaml": (lambda t: ["--state-file", str(_write(
        t / "node.yaml", NODE_YAML.read_bytes()))], 78,
        ["node.yaml: holds something else", "never overwritten", "key 'state_file'"]),
    "cell not UTF-8": (lambda t: ["--cell", str(_write(t / "c.yaml", b"name: caf\xe9\n"))],
                       78, ["c.yaml: not UTF-8 text (byte 9)"]),
    "cell with a duplicate key": (lambda t: ["--cell", str(_write(
        t / "c.yaml", (ROOT / "config" / "cells" / "lfp-8ah.yaml").read_bytes()
        + b"capacity_ah: 9\n"))], 78, ["c.yaml: line", "duplicate key 'capacity_ah'"]),
}


@pytest.mark.parametrize("case", START_UP_CASES)
def test_start_up_errors_are_one_line_and_the_right_status(case, tmp_path, capsys,
                                                           never_serve):
    argv, status, words = START_UP_CASES[case]
    extra = argv(tmp_path)
    if "--interface" not in extra:
        extra = ["--interface", "virtual", *extra]
    assert main(["run", *extra]) == status
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    for word in words:
        assert word in err
    if case == "state file a symlink":
        assert (tmp_path / "target").read_text() == "keep me"
    if case == "state file a node.yaml":  # refused before anything was written to it
        assert (tmp_path / "node.yaml").read_bytes() == NODE_YAML.read_bytes()
        assert not list(tmp_path.glob(".node.yaml.*.tmp"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_unreadable_config_is_a_config_error(tmp_path, capsys):
    path = tmp_path / "node.yaml"
    path.write_text("cell: x\n")
    path.chmod(0)
    assert main(["run", "--config", str(path)]) == 78
    assert "node.yaml: cannot read" in capsys.readouterr().err
