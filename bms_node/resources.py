"""The files bms-node ships with: DBC, cells, estimator configurations, node.yaml template,
drive cycles, the vcan sandbox and the systemd unit. Every lookup is here.

In the source tree they live at the top (``dbc/``, ``config/``, ``deploy/``, ``tools/``);
``pyproject.toml`` maps those directories into the wheel as ``bms_node/_data/<dir>/``.
:func:`data_root` picks the packaged copy when there is one (a wheel install) and the
source tree's top level otherwise (an editable install, or the tree run in place with
``PYTHONPATH``). The drive cycles and the simulated cell are package data of ``sim``.
"""

from __future__ import annotations

import functools
import importlib.resources
from pathlib import Path

DEFAULT_CELL = "lfp-8ah"
DEFAULT_DBC = "bms"


def _package_dir(package: str) -> Path:
    """The directory of an installed (unpacked: pip never installs zipped) package."""
    return Path(str(importlib.resources.files(package)))


@functools.cache
def data_root() -> Path:
    """The directory holding ``dbc/``, ``config/``, ``deploy/`` and ``tools/``."""
    packaged = _package_dir("bms_node") / "_data"
    return packaged if packaged.is_dir() else _package_dir("bms_node").parent


def is_name(value: str, suffixes: tuple[str, ...]) -> bool:
    """True if ``value`` names a shipped file (``ekpf-dpr``) rather than being a path: no
    directory part (``./x`` is a path) and none of ``suffixes``."""
    return "/" not in value and Path(value).suffix not in suffixes


def dbc_path(name: str = DEFAULT_DBC) -> Path:
    """A shipped DBC by name (``bms`` → ``dbc/bms.dbc``, the CAN contract)."""
    return data_root() / "dbc" / f"{name}.dbc"


def dbc_names() -> list[str]:
    """Names of the shipped DBC files."""
    return sorted(p.stem for p in (data_root() / "dbc").glob("*.dbc"))


def node_yaml_path() -> Path:
    """The default daemon configuration, ``config/node.yaml``."""
    return data_root() / "config" / "node.yaml"


def cell_path(name: str = DEFAULT_CELL) -> Path:
    """A shipped cell parameter file by name (``lfp-8ah`` → ``config/cells/lfp-8ah.yaml``)."""
    return data_root() / "config" / "cells" / f"{name}.yaml"


def cell_names() -> list[str]:
    """Names of the shipped cell parameter files."""
    return sorted(p.stem for p in (data_root() / "config" / "cells").glob("*.yaml"))


def estimator_path(name: str) -> Path:
    """A shipped estimator configuration by name (``config/estimators/<name>.yaml``)."""
    return data_root() / "config" / "estimators" / f"{name}.yaml"


def estimator_names() -> list[str]:
    """Names of the shipped estimator configurations."""
    return sorted(p.stem for p in (data_root() / "config" / "estimators").glob("*.yaml"))


def sandbox_path() -> Path:
    """``tools/vcan-sandbox``: runs a command with vcan0 up (natively or in User-Mode Linux)."""
    return data_root() / "tools" / "vcan-sandbox"


def unit_file_path() -> Path:
    """The systemd unit, ``deploy/bms-node.service``."""
    return data_root() / "deploy" / "bms-node.service"


def drive_cycle_path(name: str) -> Path:
    """An EPA drive cycle's speed trace (``sim/data/<name>.csv``; see its README)."""
    return _package_dir("sim") / "data" / f"{name}.csv"


def sim_cell_path() -> Path:
    """The simulated cell's parameters, ``sim/cells/lfp-8ah-sim.yaml``."""
    return _package_dir("sim") / "cells" / "lfp-8ah-sim.yaml"
