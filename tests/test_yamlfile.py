"""The one bounded YAML reader (bms_node.yamlfile) and the four loaders that use it: node
file, cell file, estimator configuration, signal map. Issue 23: an alias bomb, duplicate
keys, YAML 1.2 floats, 1e400, a 5001-digit integer, a non-UTF-8 file, a FIFO, and error
messages that quote at most ~80 characters of a value."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from bms_node.can.signal_map import SignalMapError, load_signal_map
from bms_node.estimation.config import EstimatorConfigError
from bms_node.estimation.config import load_config as load_estimator
from bms_node.model.cell import CellFileError, load_cell
from bms_node.service.config import ConfigError, load_config
from bms_node.yamlfile import MAX_QUOTE_CHARS, YamlFileError, parse_yaml, read_yaml, short

ROOT = Path(__file__).resolve().parents[1]
NODE_YAML = ROOT / "config" / "node.yaml"
CELL_YAML = ROOT / "config" / "cells" / "lfp-8ah.yaml"
ESTIMATOR_YAML = ROOT / "config" / "estimators" / "ekpf-dpr.yaml"
SIGNAL_MAP = {"message": "BMS_Pack", "current": "PackCurrent", "current_sign": "discharge-positive",
              "pack_voltage": "PackVoltage", "series": 4}


def _bomb() -> str:
    """The 340-byte "billion laughs": 9 levels of 9 aliases each, 9**9 strings expanded."""
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for prev, name in zip("abcdefgh", "bcdefghi", strict=True):
        lines.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def _node_data() -> dict:
    data = yaml.safe_load(NODE_YAML.read_text())
    data["cell"], data["dbc"] = str(CELL_YAML), str(ROOT / "dbc" / "bms.dbc")
    return data


LOADERS = {  # kind: (loader, its error, a valid document as text)
    "node": (load_config, ConfigError, lambda: yaml.safe_dump(_node_data())),
    "cell": (load_cell, CellFileError, CELL_YAML.read_text),
    "estimator": (load_estimator, EstimatorConfigError, ESTIMATOR_YAML.read_text),
    "signal map": (load_signal_map, SignalMapError, lambda: yaml.safe_dump(SIGNAL_MAP)),
}


def _one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text and "Traceback" not in text
    return text


@pytest.mark.parametrize("kind", LOADERS)
def test_alias_bomb_is_refused_at_once_in_every_file(kind, tmp_path):
    loader, error, _ = LOADERS[kind]
    path = tmp_path / "bomb.yaml"
    path.write_text(_bomb())
    start = time.monotonic()
    with pytest.raises(error) as info:
        loader(path)
    assert time.monotonic() - start < 1.0
    text = _one_line(info.value)
    assert text.startswith(str(path)) and "line 2, column 8: alias *a refused" in text
    assert len(text) < 200


#: ``bms-node run`` in a child that caps its own address space at 2 GB (an expansion then
#: fails fast instead of eating the machine) and reports its peak RSS (VmHWM, kB) at exit:
#: the child's own, after exec (wait4's ru_maxrss also counts the forked parent's pages)
_RUN_MEASURED = """
import atexit, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))
def peak():
    with open("/proc/self/status") as fh:
        hwm = next(line.split()[1] for line in fh if line.startswith("VmHWM:"))
    print(f"VmHWM {hwm}", file=sys.stderr)
atexit.register(peak)
from bms_node.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("option", ["--config", "--cell", "--estimator", "--signal-map"])
def test_alias_bomb_through_run_is_one_line_exit_78_in_1_s_and_under_100_mb(option, tmp_path):
    """The process as systemd would start it: one line, exit 78, peak RSS < 100 MB (main
    bbd2446: 9.3 GB and 52 s for a 2.1 GB error line)."""
    path = tmp_path / "bomb.yaml"
    path.write_text(_bomb())
    argv = [sys.executable, "-c", _RUN_MEASURED, "run", "--interface", "virtual", option,
            str(path)]
    start = time.monotonic()
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=tmp_path, timeout=120,
                          check=False)
    elapsed = time.monotonic() - start
    assert proc.returncode == 78, proc.stderr
    *lines, peak = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "bomb.yaml: line 2, column 8: alias *a refused" in lines[0]
    assert peak.startswith("VmHWM ") and int(peak.split()[1]) < 100 * 1024  # kB
    assert elapsed < 10.0  # the interpreter and imports included; the refusal itself < 1 s


@pytest.mark.parametrize("kind", LOADERS)
def test_duplicate_key_names_file_key_and_both_lines(kind, tmp_path):
    loader, error, valid = LOADERS[kind]
    text = valid()
    lines = text.splitlines()
    number, first = next((i, line) for i, line in enumerate(lines, 1)
                         if line[:1].isalpha() and ":" in line)  # a top-level "key: value"
    key = first.split(":")[0]
    path = tmp_path / "dup.yaml"
    path.write_text(text + first + "\n")
    with pytest.raises(error) as info:
        loader(path)
    message = _one_line(info.value)
    assert message.startswith(f"{path}: line {len(lines) + 1}, column 1: duplicate key "
                              f"{key!r} (first on line {number})")


def test_duplicate_key_in_a_nested_section(tmp_path):
    path = tmp_path / "node.yaml"
    path.write_text(yaml.safe_dump(_node_data()) + "timing:\n  max_pace: 60\n  max_pace: 30\n")
    with pytest.raises(ConfigError, match=r"node\.yaml: line \d+, column 1: duplicate key "
                                          r"'timing'"):
        load_config(path)
    data = _node_data()
    data.pop("timing", None)
    path.write_text(yaml.safe_dump(data) + "timing:\n  max_pace: 60\n  max_pace: 30\n")
    with pytest.raises(ConfigError, match=r"line \d+, column 3: duplicate key 'max_pace'"):
        load_config(path)


@pytest.mark.parametrize(("text", "value"), [
    ("1e-3", 1e-3), (".5", 0.5), ("-2E+3", -2000.0), ("1e3", 1000.0), ("+1.5e2", 150.0),
    ("1.", 1.0), ("3.25", 3.25), ("6.8e+5", 6.8e5), ("-.inf", float("-inf")),
    ("12", 12), ("0x10", 16), ("-7", -7),
])
def test_numbers_read_as_numbers(text, value):
    got = parse_yaml(f"x: {text}")["x"]
    assert got == value and type(got) is type(value)


@pytest.mark.parametrize("text", ["'1e-3'", "1e", "e3", "1.2.3", "1e-3x", "1_0.5", "."])
def test_not_numbers_stay_strings(text):
    assert isinstance(parse_yaml(f"x: {text}")["x"], str)


def test_1e400_is_inf_and_every_loader_refuses_it(tmp_path):
    assert parse_yaml("x: 1e400")["x"] == float("inf")
    node = tmp_path / "node.yaml"
    node.write_text(yaml.safe_dump(_node_data()).replace("max_pace: ", "max_pace: 1e400 #"))
    with pytest.raises(ConfigError, match=r"node\.yaml: key 'timing\.max_pace': must be in "
                                          r"\[1, 1000\], got inf"):
        load_config(node)
    cell = tmp_path / "cell.yaml"
    cell.write_text(CELL_YAML.read_text().replace("capacity_ah: ", "capacity_ah: 1e400 #"))
    with pytest.raises(CellFileError, match=r"cell\.yaml: key 'capacity_ah': not finite: inf"):
        load_cell(cell)
    est = tmp_path / "est.yaml"
    data = yaml.safe_load(ESTIMATOR_YAML.read_text())
    data["process_noise"]["bias_adapt_tau_s"] = "HUGE"
    est.write_text(yaml.safe_dump(data).replace("HUGE", "1e400"))
    with pytest.raises(EstimatorConfigError, match=r"est\.yaml: key 'process_noise\."
                                                   r"bias_adapt_tau_s': inf outside \[0\.0, "
                                                   r"inf\] \(must be finite\)"):
        load_estimator(est)
    smap = tmp_path / "map.yaml"
    smap.write_text(yaml.safe_dump(SIGNAL_MAP) + "sample_period_s: 1e400\n")
    with pytest.raises(SignalMapError, match=r"map\.yaml: key 'sample_period_s': must be in "
                                             r".* s, got inf"):
        load_signal_map(smap)


def test_1e_minus_3_is_accepted_where_a_small_number_belongs(tmp_path):
    """Read as a string before (YAML 1.1): "expected a number, got '1e-3'"."""
    node = tmp_path / "node.yaml"
    data = _node_data()
    data.setdefault("input_limits", {})["current_step_tolerance_v"] = "SMALL"
    node.write_text(yaml.safe_dump(data).replace("SMALL", "1e-3"))
    assert load_config(node).input_limits.current_step_tolerance_v == 1e-3


@pytest.mark.parametrize("kind", LOADERS)
def test_5001_digit_integer_is_one_line(kind, tmp_path):
    loader, error, valid = LOADERS[kind]
    path = tmp_path / "long.yaml"
    path.write_text(valid() + "x: " + "9" * 5001 + "\n")
    with pytest.raises(error) as info:
        loader(path)
    message = _one_line(info.value)
    assert message.startswith(f"{path}: line ") and "an integer of 5001 characters" in message
    assert len(message) < 200


@pytest.mark.parametrize("kind", LOADERS)
def test_not_utf8_names_the_file_and_byte(kind, tmp_path):
    loader, error, _ = LOADERS[kind]
    path = tmp_path / "latin1.yaml"
    path.write_bytes(b"name: caf\xe9\n")
    with pytest.raises(error, match=rf"^{path}: not UTF-8 text \(byte 9\)$"):
        loader(path)


@pytest.mark.parametrize("kind", LOADERS)
def test_fifo_is_refused_without_waiting(kind, tmp_path):
    loader, error, _ = LOADERS[kind]
    path = tmp_path / "fifo.yaml"
    os.mkfifo(path)
    start = time.monotonic()
    with pytest.raises(error, match=rf"^{path}: not a regular file"):
        loader(path)  # a blocking open would wait here for a writer forever
    assert time.monotonic() - start < 1.0


def test_fifo_as_the_cell_of_a_node_file_is_not_called_missing(tmp_path):
    os.mkfifo(tmp_path / "cell.yaml")
    data = _node_data()
    data["cell"] = "cell.yaml"
    node = tmp_path / "node.yaml"
    node.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"key 'cell': not a regular file: .*cell\.yaml$"):
        load_config(node)


def test_size_bound_and_missing(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text("x: 1\n" * 300)
    with pytest.raises(YamlFileError, match="larger than 1000 bytes, not a test file"):
        read_yaml(path, 1000, "test file")
    with pytest.raises(YamlFileError, match="no such file") as info:
        read_yaml(tmp_path / "absent.yaml", 1000, "test file")
    assert info.value.missing
    with pytest.raises(YamlFileError, match="is a directory, not a test file"):
        read_yaml(tmp_path, 1000, "test file")


def test_short_bounds_every_quotation():
    for value in ("x" * 10**6, list(range(10**5)), {str(i): i for i in range(10**4)},
                  [[[[[[1]]]]]], 10**3000, "short"):
        assert len(short(value)) <= MAX_QUOTE_CHARS
    assert short("short") == "'short'"
    assert short(0.25) == "0.25"


@pytest.mark.parametrize(("kind", "key", "edit"), [
    ("node", "log_level", lambda t: t.replace("log_level: info", "log_level: " + "x" * 10**5)),
    ("node", "x" * 50_000, lambda t: t + "? " + "x" * 50_000 + "\n: 1\n"),
    ("estimator", "filter", lambda t: t.replace("filter: ekpf", "filter: " + "y" * 100_000)),
    ("cell", "format_version", lambda t: t.replace("format_version: 1",
                                                   "format_version: [" + "7," * 50_000 + "]")),
    ("signal map", "current_sign", lambda t: t.replace("current_sign: discharge-positive",
                                                       "current_sign: " + "z" * 30_000)),
])
def test_error_messages_quote_at_most_80_characters_of_a_value(kind, key, edit, tmp_path):
    loader, error, valid = LOADERS[kind]
    path = tmp_path / "long.yaml"
    text = valid()
    path.write_text(edit(text))
    assert path.read_text() != text
    with pytest.raises(error) as info:
        loader(path)
    message = _one_line(info.value)
    assert message.startswith(f"{path}: key {short(key)}")
    assert len(message) < len(str(path)) + 300
