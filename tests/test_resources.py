"""Shipped files: every one bms_node.resources names exists and is in the wheel's package
data (pyproject.toml), the package list is the tree's, and the lookup prefers the packaged
copy. Builds nothing: a file left out of the package data fails here, not only in CI."""

import os
import tomllib
from pathlib import Path

import pytest

from bms_node import resources
from bms_node.evaluation.evaluate import DEFAULT_CONFIGS
from sim.vehicle import CYCLES

ROOT = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def shipped_files() -> set[Path]:
    """What setuptools puts in the wheel besides modules: each package's package-data globs
    expanded in its source directory (package-dir mapping, else the dotted path)."""
    out = set()
    for package, globs in SETUPTOOLS["package-data"].items():
        source = ROOT / SETUPTOOLS["package-dir"].get(package, package.replace(".", "/"))
        out.update(p for glob in globs for p in source.glob(glob) if p.is_file())
    return out


def named_resources() -> list[Path]:
    """Every file bms_node.resources can name, and py.typed."""
    return [resources.dbc_path(), resources.node_yaml_path(), resources.sandbox_path(),
            resources.sandbox_path().with_name("vcan_setup.py"),
            resources.unit_file_path(), resources.sim_cell_path(),
            *map(resources.dbc_path, resources.dbc_names()),
            *map(resources.cell_path, resources.cell_names()),
            *map(resources.estimator_path, resources.estimator_names()),
            *map(resources.drive_cycle_path, CYCLES),
            ROOT / "bms_node" / "py.typed"]


def test_the_source_tree_is_the_data_root_here():
    assert resources.data_root() == ROOT


@pytest.mark.parametrize("path", named_resources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_named_resource_exists_and_is_package_data(path):
    assert path.is_file()
    assert path in shipped_files(), f"{path} is not in pyproject.toml's package-data"


def test_the_defaults_the_commands_use_are_shipped():
    assert resources.cell_path() in shipped_files()
    assert set(DEFAULT_CONFIGS) <= set(resources.estimator_names())
    assert resources.dbc_names() == ["bms"]


def test_the_sandbox_ships_executable():
    assert os.access(resources.sandbox_path(), os.X_OK)


def test_the_package_list_is_the_tree_and_the_mapped_data():
    """setuptools finds nothing by itself here: a new subpackage must be listed."""
    tree = {str(p.parent.relative_to(ROOT)).replace("/", ".")
            for top in ("bms_node", "sim") for p in (ROOT / top).rglob("__init__.py")}
    assert set(SETUPTOOLS["packages"]) == tree | set(SETUPTOOLS["package-dir"])
    for package, source in SETUPTOOLS["package-dir"].items():
        assert package.startswith("bms_node._data.") and (ROOT / source).is_dir()
        assert (resources.data_root() / source).is_dir()


def test_an_installed_copy_wins_over_the_tree(monkeypatch, tmp_path):
    (tmp_path / "bms_node" / "_data").mkdir(parents=True)
    monkeypatch.setattr(resources, "_package_dir", lambda package: tmp_path / package)
    resources.data_root.cache_clear()
    try:
        assert resources.dbc_path() == tmp_path / "bms_node" / "_data" / "dbc" / "bms.dbc"
    finally:
        resources.data_root.cache_clear()


@pytest.mark.parametrize(("value", "name"), [
    ("ekpf-dpr", True), ("lfp-8ah", True), ("bms", True), ("cell.yaml", False),
    ("./lfp-8ah", False), ("/etc/x", False), ("my.dbc", False),
])
def test_a_name_has_no_directory_and_no_file_suffix(value, name):
    assert resources.is_name(value, (".yaml", ".yml", ".dbc")) is name
