"""Daemon configuration: the shipped file loads; every error names file and key."""

import os
from pathlib import Path

import pytest
import yaml

from bms_node import resources
from bms_node.service import config
from bms_node.service.config import (
    ConfigError,
    find_config,
    from_dict,
    load_config,
    with_overrides,
)

ROOT = Path(__file__).resolve().parents[2]
NODE_YAML = ROOT / "config" / "node.yaml"


def base() -> dict:
    return yaml.safe_load(NODE_YAML.read_text())


def test_shipped_config_loads_and_resolves_paths_against_its_folder(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    cfg = load_config(NODE_YAML)
    assert cfg.cell == ROOT / "config" / "cells" / "lfp-8ah.yaml"
    assert cfg.dbc == ROOT / "dbc" / "bms.dbc"
    assert (cfg.bus.interface, cfg.bus.channel) == ("socketcan", "vcan0")
    assert cfg.timing.sample_period_s == 0.1 and cfg.timing.stale_timeout_s == 0.3
    assert cfg.estimator == "ekpf-dpr" and cfg.initial_soc is None
    assert cfg.state_file is None and cfg.state_save_interval_s == 0.5
    assert cfg.current_sensor.identity


def test_state_file_resolves_against_the_file_then_the_command_line(monkeypatch, tmp_path):
    data = base()
    data["state_file"] = "state/s.json"
    assert from_dict(data, "node.yaml", NODE_YAML.parent).state_file == (
        NODE_YAML.parent / "state" / "s.json")
    monkeypatch.chdir(tmp_path)
    cfg = with_overrides(load_config(NODE_YAML), state_file="s.json")
    assert cfg.state_file == tmp_path / "s.json"


@pytest.mark.parametrize(("edit", "key", "words"), [
    (lambda d: d.update(colour="red"), "colour", "unknown key"),
    (lambda d: d["bus"].update(chanel="vcan1"), "bus.chanel", "unknown key"),
    (lambda d: d["timing"].update(stale_timeout_s="fast"), "timing.stale_timeout_s",
     "expected a number"),
    (lambda d: d["timing"].update(stale_timeout_s=0), "timing.stale_timeout_s",
     "must be in [0.002, 600] s"),
    (lambda d: d["timing"].update(max_counter_jump=15), "timing.max_counter_jump", "1..14"),
    (lambda d: d.update(initial_soc=1.5), "initial_soc", "[0, 1]"),
    (lambda d: d.update(cell="nope.yaml"), "cell", "no such file"),
    (lambda d: d.update(cell="nope"), "cell", "'nope' is not a shipped cell (shipped: lfp-8ah"),
    (lambda d: d.update(dbc="other"), "dbc", "'other' is not a shipped dbc (shipped: bms;"),
    (lambda d: d.pop("dbc"), "dbc", "missing"),
    (lambda d: d.update(log_level="loud"), "log_level", "one of"),
    (lambda d: d.update(seed=True), "seed", "integer"),
    (lambda d: d["input_limits"].update(current_min_a=500.0), "input_limits.current_max_a",
     "> current_min_a"),
    (lambda d: d.update(state_file="."), "state_file", "is a directory"),
    (lambda d: d.update(state_save_interval_s=2.0), "state_save_interval_s", "(0, 1]"),
    (lambda d: d["bus"].update(receive_buffer_bytes=-1), "bus.receive_buffer_bytes", "[0, "),
    (lambda d: d["bus"].update(reopen_max_backoff_s=0), "bus.reopen_max_backoff_s",
     "(0, 10]"),
    (lambda d: d["current_sensor"].update(gain=0.0), "current_sensor.gain", "[0.5, 2.0]"),
    (lambda d: d["current_sensor"].update(offset_a=float("nan")), "current_sensor.offset_a",
     "smaller than the input current limits"),
    (lambda d: d["current_sensor"].update(zero_a=0.1), "current_sensor.zero_a", "unknown key"),
    # issue 11: absurd and non-finite values
    (lambda d: d["timing"].update(watchdog_period_s=1e-9), "timing.watchdog_period_s",
     "must be in [0.01, 10] s"),
    (lambda d: d["timing"].update(watchdog_period_s=float("inf")), "timing.watchdog_period_s",
     "got inf"),
    (lambda d: d["timing"].update(stale_timeout_s=float("inf")), "timing.stale_timeout_s",
     "must be in [0.002, 600] s"),
    (lambda d: d["timing"].update(sample_period_s=float("nan")), "timing.sample_period_s",
     "got nan"),
    (lambda d: d["timing"].update(sample_period_s=0.2), "timing.stale_timeout_s",
     ">= 2 × timing.sample_period_s"),
    (lambda d: d["input_limits"].update(current_max_a=float("inf")),
     "input_limits.current_max_a", "must be finite"),
    (lambda d: d["bus"].update(receive_buffer_bytes=2**31), "bus.receive_buffer_bytes",
     "[0, 134217728]"),
    (lambda d: d.update(seed=-1), "seed", "[0, 2**32 - 1], got -1"),
    (lambda d: d.update(seed=2**32), "seed", "[0, 2**32 - 1]"),
    (lambda d: d.update(state_file="/dev/null"), "state_file", "is a character device"),
    (lambda d: d.update(rest_check={"current_c": 0.05}), "rest_check",
     "moved to the estimator configuration"),
])
def test_bad_values_name_file_and_key(edit, key, words):
    data = base()
    edit(data)
    with pytest.raises(ConfigError) as info:
        from_dict(data, "node.yaml", NODE_YAML.parent)
    assert f"node.yaml: key {key!r}" in str(info.value)
    assert words in str(info.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "absent.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("bus: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML"):
        load_config(bad)


def test_command_line_overrides_win():
    cfg = with_overrides(load_config(NODE_YAML), interface="virtual", channel="x",
                         initial_soc=0.5, seed=7, estimator=None)
    assert (cfg.bus.interface, cfg.bus.channel, cfg.initial_soc, cfg.seed) == (
        "virtual", "x", 0.5, 7)
    assert cfg.estimator == "ekpf-dpr"
    with pytest.raises(ConfigError, match="command line: key 'initial_soc'"):
        with_overrides(cfg, initial_soc=-0.1)


@pytest.mark.parametrize("kind", ["symlink", "fifo", "foreign owner"])
def test_hostile_state_file_paths_are_config_errors(tmp_path, kind, monkeypatch):
    """Checked with lstat only (a FIFO is never opened), before anything else starts; the
    path is not resolve()d, so a symlink is seen as one."""
    path = tmp_path / "state.json"
    if kind == "symlink":
        (tmp_path / "target").write_text("keep")
        path.symlink_to(tmp_path / "target")
        words = "is a symbolic link"
    elif kind == "fifo":
        os.mkfifo(path)
        words = "is a FIFO"
    else:
        path.write_text("{}")
        monkeypatch.setattr(os, "geteuid", lambda: os.stat(path).st_uid + 1)
        words = "not by this process"
    data = base()
    data["state_file"] = str(path)
    with pytest.raises(ConfigError, match="key 'state_file'") as info:
        from_dict(data, "node.yaml", NODE_YAML.parent)
    assert words in str(info.value) and str(path) in str(info.value)
    with pytest.raises(ConfigError, match=words):
        with_overrides(load_config(NODE_YAML), state_file=str(path))
    if kind == "symlink":
        assert (tmp_path / "target").read_text() == "keep"


def test_cell_and_dbc_names_and_paths_resolve_from_anywhere(tmp_path, monkeypatch):
    """The shipped file names them (a copy elsewhere still finds them); paths stay paths,
    relative to the file, or to the working directory for a flag."""
    copy = tmp_path / "node.yaml"
    copy.write_bytes(NODE_YAML.read_bytes())
    cfg = load_config(copy)
    assert (cfg.cell, cfg.dbc) == (resources.cell_path("lfp-8ah"), resources.dbc_path("bms"))
    data = base()
    data["cell"] = "cells/mine.yaml"
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / "mine.yaml").write_text("x")
    assert from_dict(data, "n.yaml", tmp_path).cell == tmp_path / "cells" / "mine.yaml"
    monkeypatch.chdir(tmp_path / "cells")
    assert with_overrides(cfg, cell="mine.yaml").cell == tmp_path / "cells" / "mine.yaml"
    assert with_overrides(cfg, dbc="bms").dbc == resources.dbc_path()
    with pytest.raises(ConfigError, match="command line: key 'cell': 'mine' is not a shipped"):
        with_overrides(cfg, cell="mine")


def test_config_lookup_order(tmp_path, monkeypatch):
    """--config, then $BMS_NODE_CONFIG, then /etc/bms-node/node.yaml, then the shipped one."""
    system = tmp_path / "etc-node.yaml"
    monkeypatch.setattr(config, "SYSTEM_CONFIG", system)
    assert find_config(None, {}) == (resources.node_yaml_path(), "shipped default")
    system.write_text("")
    assert find_config(None, {}) == (system, "system configuration")
    assert find_config(None, {"BMS_NODE_CONFIG": ""}) == (system, "system configuration")
    env = {"BMS_NODE_CONFIG": "/srv/n.yaml"}
    assert find_config(None, env) == (Path("/srv/n.yaml"), "$BMS_NODE_CONFIG")
    assert find_config(Path("a.yaml"), env) == (Path("a.yaml"), "--config")


def test_signal_map_resolves_against_the_file_and_must_exist(monkeypatch, tmp_path):
    (tmp_path / "vehicle.yaml").write_text("message: X\n")
    data = {**base(), "signal_map": "vehicle.yaml", "cell": str(NODE_YAML.parent / "cells" /
                                                               "lfp-8ah.yaml"),
            "dbc": str(ROOT / "dbc" / "bms.dbc")}
    assert from_dict(data, "node.yaml", tmp_path).signal_map == tmp_path / "vehicle.yaml"
    assert load_config(NODE_YAML).signal_map is None
    with pytest.raises(ConfigError, match=r"node\.yaml: key 'signal_map': no such file: "):
        from_dict({**data, "signal_map": "absent.yaml"}, "node.yaml", tmp_path)
    monkeypatch.chdir(tmp_path)
    cfg = with_overrides(load_config(NODE_YAML), signal_map="vehicle.yaml")
    assert cfg.signal_map == tmp_path / "vehicle.yaml"
