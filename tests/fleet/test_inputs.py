"""The fleet's inputs and manifest (no cluster), and one task run in-process on a log that
is only reachable by fsspec URL."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import fsspec
import pytest

from bms_node.fleet.inputs import InputError, expand, load_manifest, plan
from bms_node.fleet.task import LogSpec, run_log
from bms_node.recording import write_csv
from sim.scenario import make_recording


@pytest.fixture
def tree(tmp_path) -> Path:
    for name in ("v1/a.csv", "v1/b.asc.gz", "v2/c.blf", "v2/notes.txt", "v2/d.csv.gz"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text("x")
    return tmp_path


def test_a_directory_gives_its_logs_a_glob_its_matches_a_name_itself(tree):
    assert expand([str(tree)]) == [str(tree / n) for n in
                                   ("v1/a.csv", "v1/b.asc.gz", "v2/c.blf", "v2/d.csv.gz")]
    assert expand([str(tree / "v2/*"), f"file://{tree}/v1/a.csv", str(tree / "v2/c.blf"),
                   str(tree / "missing.asc")]) == [
        str(tree / "v2/c.blf"), str(tree / "v2/d.csv.gz"), str(tree / "v1/a.csv"),
        str(tree / "missing.asc")]
    with pytest.raises(InputError, match="names no log"):
        expand([str(tree / "v2/*.txt")])


def test_csv_manifest_sets_what_it_says_and_leaves_the_rest_to_the_flags(tree):
    (tree / "m.csv").write_text("log,vehicle,signal_map,cells,soc0_est,config\n"
                                "v1/a.csv,VIN1,maps/x.yaml,,0.7,\n"
                                "v2/c.blf,,,4,,my.yaml\n"
                                "elsewhere/e.asc,VIN9,,,,\n")
    manifest = load_manifest(tree / "m.csv")
    defaults = LogSpec(input="", vehicle="", out=str(tree / "out"), soc0_est=0.5)
    specs = {Path(s.input).name: s for s in plan(expand([str(tree / "v1")]), manifest,
                                                  defaults)}
    assert set(specs) == {"a.csv", "b.asc.gz", "c.blf", "e.asc"}  # the manifest's logs too
    assert specs["a.csv"] == dataclasses.replace(
        defaults, input=str(tree / "v1/a.csv"), vehicle="VIN1", soc0_est=0.7,
        signal_map=str(tree / "maps/x.yaml"))
    assert specs["b.asc.gz"] == dataclasses.replace(defaults, input=str(tree / "v1/b.asc.gz"),
                                                    vehicle="v1")
    assert (specs["c.blf"].cells, specs["c.blf"].config, specs["c.blf"].vehicle) == (
        4, str(tree / "my.yaml"), "v2")
    assert specs["e.asc"].vehicle == "VIN9"


@pytest.mark.parametrize(("text", "message"), [
    ("log,colour\na.csv,red\n", "unknown"),
    ("log,soc0_est\na.csv,1.5\n", "line 2: soc0_est must be in"),
    ("log,cells\na.csv,three\n", "line 2: cells must be an integer"),
    ("log,cells,signal_map\na.csv,3,m.yaml\n", "not a signal map"),
    ("log\na.csv\n./a.csv\n", "line 3: .* listed twice"),
])
def test_a_bad_manifest_names_its_line(tree, text, message):
    (tree / "m.csv").write_text(text)
    with pytest.raises(InputError, match=message):
        load_manifest(tree / "m.csv")


def test_yaml_manifest_and_its_errors(tree):
    (tree / "m.yaml").write_text("- {log: v1/a.csv, vehicle: 7, soc0_est: 0.2}\n")
    [(log, entry)] = load_manifest(tree / "m.yaml").items()
    assert log == str(tree / "v1/a.csv") and (entry.vehicle, entry.soc0_est) == ("7", 0.2)
    (tree / "m.yaml").write_text("logs:\n  - {log: a.csv, dbc_file: x.dbc}\n")
    with pytest.raises(InputError, match="entry 1: unknown keys"):
        load_manifest(tree / "m.yaml")


def test_a_log_behind_a_url_is_copied_hashed_and_scored_as_the_local_file(tmp_path):
    write_csv(make_recording("us06", soc0=0.6, seed=2).slice(0, 1200), tmp_path / "r.csv")
    with fsspec.open("memory://fleet-test/r.csv", "wb") as fh:
        fh.write((tmp_path / "r.csv").read_bytes())
    spec = LogSpec(input=str(tmp_path / "r.csv"), vehicle="V", out=str(tmp_path / "out"))
    local = run_log(spec)
    (tmp_path / "out" / local["trace"]).unlink()  # not reused: run again from the URL
    remote = run_log(dataclasses.replace(spec, input="memory://fleet-test/r.csv"))
    assert local["status"] == "ok" and not remote["reused"]
    ignore = {"input": None, "elapsed_s": None}
    assert {**remote, **ignore} == {**local, **ignore}
