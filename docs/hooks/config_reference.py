"""MkDocs hook: the configuration reference page, generated from the code's declarations.

Nothing here is a copy of an option table: every key, default, bound and allowed value comes
from the declarations the loaders validate against (``bms_node.service.config``'s dataclasses
and bounds, ``bms_node.estimation.config.SCHEMA`` and ``REST_CHECK_BOUNDS``,
``bms_node.model.cell``'s key tuples, ``bms_node.can.signal_map``'s ``KEYS``), the help
from the dataclasses' docstrings and the comments of the shipped files (``config/node.yaml``,
``config/estimators/*.yaml``), and the cell schema and the sandbox's environment from
``config/cells/README.md`` and ``tools/vcan-sandbox``'s header. The page is built into the
site as ``reference/configuration.md``; it is never written to ``docs/``.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml
from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files

PAGE = "reference/configuration.md"
ROOT = Path(__file__).resolve().parents[2]


def on_files(files: Files, config: MkDocsConfig) -> Files:
    """Add the generated page to the site's files."""
    files.append(File.generated(config, PAGE, content=render()))
    return files


# -- helpers ---------------------------------------------------------------------------------

def _cell(text: object) -> str:
    """``text`` fit for one cell of a Markdown table."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _value(value: Any) -> str:
    if value is None:
        return "`null`"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, list | tuple):
        return f"list of {len(value)}" if len(value) > 4 else f"`{list(value)}`"
    if isinstance(value, Mapping):
        return "section"
    if isinstance(value, float):
        return f"`{value:.6g}`"
    return f"`{value}`"


def _table(header: Iterable[str], rows: Iterable[Iterable[object]]) -> str:
    head = list(header)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _doc(obj: object) -> str:
    """A docstring as Markdown prose: Sphinx roles to code spans, ``:param`` lines out."""
    text = inspect.getdoc(obj) or ""
    text = text.split("\n:param", 1)[0].strip()
    return _roles(text)


def _roles(text: str) -> str:
    text = re.sub(r":(?:class|func|mod|data|meth|attr):`~?\.?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def _literal_blocks(text: str, language: str) -> str:
    """A docstring whose ``::`` literal blocks (indented) become fenced code blocks."""
    out: list[str] = []
    block: list[str] | None = None
    for line in text.splitlines():
        if block is not None:
            if line.startswith("    ") or not line.strip():
                block.append(line[4:])
                continue
            while block and not block[-1].strip():
                block.pop()
            while block and not block[0].strip():
                block.pop(0)
            out += ["", f"```{language}", *block, "```", ""]
            block = None
        if line.endswith("::"):
            out.append(_roles(line[:-1]))
            block = []
            continue
        out.append(_roles(line))
    if block is not None:
        out += [f"```{language}", *block, "```"]
    return "\n".join(out)


def _params(obj: object) -> dict[str, str]:
    """``:param name: text`` entries of a docstring."""
    text = inspect.getdoc(obj) or ""
    out = {}
    for m in re.finditer(r":param (\w+):(.*?)(?=\n:param |\n:raises |\Z)", text, re.S):
        out[m.group(1)] = _roles(" ".join(m.group(2).split()))
    return out


def _comments(path: Path) -> dict[str, str]:
    """``section.key`` → the trailing comment of its line in a shipped YAML file."""
    out: dict[str, str] = {}
    section = ""
    for line in path.read_text().splitlines():
        m = re.match(r"^( *)([A-Za-z_]\w*):(.*)$", line)
        if not m:
            continue
        indent, key, rest = m.groups()
        if not indent:
            section = key if not rest.split("#", 1)[0].strip() else ""
            name = key
        else:
            name = f"{section}.{key}" if section else key
        if "#" in rest:
            out[name] = rest.split("#", 1)[1].strip()
    return out


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return "section"
    return "required"


def _type(f: dataclasses.Field) -> str:
    return str(f.type).replace("Path", "path").replace("tuple[float, ...]", "list of numbers")


# -- node.yaml -------------------------------------------------------------------------------

def node_section() -> str:
    from bms_node import resources
    from bms_node.calibration import GAIN_MAX, GAIN_MIN, CurrentSensor
    from bms_node.service import config as node

    shipped_path = resources.node_yaml_path()
    shipped = yaml.safe_load(shipped_path.read_text())
    comments = _comments(shipped_path)
    sections = dict(node._SECTIONS)
    out = ["## node.yaml (`bms-node run`)", "",
           _doc(node).split("\n\n")[0] + " " + _doc(node.NodeConfig), "",
           "Which file is read: " + _doc(node.find_config).replace(
               "`SYSTEM_CONFIG`", f"`{node.SYSTEM_CONFIG}`"), "",
           "Top-level keys (fields of `NodeConfig`; a section's keys follow below):", ""]
    bounds = {**{f"timing.{k}": f"[{lo:g}, {hi:g}]" for k, (lo, hi) in
                 node.TIMING_BOUNDS_S.items()},
              "bus.receive_buffer_bytes": f"[0, {node.MAX_RECEIVE_BUFFER_BYTES}]",
              "current_sensor.gain": f"[{GAIN_MIN:g}, {GAIN_MAX:g}]",
              "log_level": ", ".join(node.LOG_LEVELS)}
    rows: list[tuple[str, ...]] = []
    for f in dataclasses.fields(node.NodeConfig):
        if f.name == "source":
            continue
        rows.append((f"`{f.name}`", _type(f), _value(_default(f)),
                     _value(shipped[f.name]) if f.name in shipped else "—",
                     bounds.get(f.name, ""), comments.get(f.name, "")))
    out += [_table(("key", "type", "default", "shipped", "accepted", "shipped file's comment"),
                   rows), ""]
    for name, cls in sections.items():
        out += [f"### `{name}`", "", _doc(cls), ""]
        rows = []
        for f in dataclasses.fields(cls):
            key = f"{name}.{f.name}"
            value = shipped.get(name, {}).get(f.name, "(absent)")
            rows.append((f"`{f.name}`", _type(f), _value(_default(f)), _value(value),
                         bounds.get(key, ""), comments.get(key, "")))
        out += [_table(("key", "type", "default", "shipped", "accepted", "shipped file's comment"),
                       rows), ""]
    out += ["### `pack`", "", _doc(node.PackConfig), "",
            _table(("key", "type", "default"), [(f"`{f.name}`", _type(f), _value(_default(f)))
                                                for f in dataclasses.fields(node.PackConfig)]),
            "", f"`cells` is at most {node.MAX_PACK_CELLS}.", "",
            "### `security`", "", _doc(node.SecurityConfig), ""]
    security = shipped.get("security", {})
    rows = []
    for f in dataclasses.fields(node.SecurityConfig):
        key = "mode" if f.name == "enabled" else f.name
        rows.append((f"`{key}`", _type(f), _value(_default(f)),
                     _value(security.get(key, "(absent)")),
                     f"[1, {node.MAX_FRESHNESS_WINDOW}]" if key == "freshness_window" else "",
                     comments.get(f"security.{key}", "")))
    out += [_table(("key", "type", "default", "shipped", "accepted", "shipped file's comment"),
                   rows), "",
            f"`log_level` is one of {', '.join(node.LOG_LEVELS)}. "
            f"`current_sensor`: {_doc(CurrentSensor)}", ""]
    return "\n".join(out)


# -- estimator configurations ----------------------------------------------------------------

def estimator_section() -> str:
    from bms_node import resources
    from bms_node.estimation import config as est
    from bms_node.estimation import power
    from bms_node.estimation.ohmic import OhmicSettings
    from bms_node.estimation.rest import RestSettings

    names = resources.estimator_names()
    files = {n: resources.estimator_path(n) for n in names}
    data = {n: yaml.safe_load(p.read_text()) for n, p in files.items()}
    comments: dict[str, str] = {}
    for n in reversed(names):  # the first file's comment wins
        comments.update(_comments(files[n]))
    help_ = {**{f"particles.{k}": v for k, v in _params(est.ParticleConfig).items()},
             **{f"ohmic_tracking.{k}": v for k, v in _params(OhmicSettings).items()},
             **{f"rest_check.{k}": v for k, v in _params(RestSettings).items()},
             **{f"state_of_power.{k}": v for k, v in _params(power.PowerSettings).items()}}
    bounds = {f"rest_check.{k}": f"[{lo:g}, {hi:g}]" for k, (lo, hi) in
              est.REST_CHECK_BOUNDS.items()}
    defaults = power.PowerSettings()
    bounds["state_of_power.horizons_s"] = (
        f"1 to {power.MAX_HORIZONS} whole seconds in [{power.HORIZON_BOUNDS_S[0]:g}, "
        f"{power.HORIZON_BOUNDS_S[1]:g}] (default {list(map(int, defaults.horizons_s))})")
    bounds["state_of_power.confidence"] = (
        f"[{power.CONFIDENCE_BOUNDS[0]:g}, {power.CONFIDENCE_BOUNDS[1]:g}] (default "
        f"{defaults.confidence:g})")
    out = ["## Estimator configurations (`config/estimators/*.yaml`)", "",
           _doc(est).split("\n\n")[0], "", _doc(est.EstimatorConfig), "",
           f"`filter` is one of {', '.join(est.FILTERS)}; `model` one of "
           f"{', '.join(est.MODELS)}; `noise_source` one of {', '.join(est.NOISE_SOURCES)}; "
           f"`format_version` is {est.FORMAT_VERSION}.", "",
           "Keys `SCHEMA` requires are marked *required*; the others are the keys the shipped "
           "files add (optional: the loader has a default for them, or the feature is off "
           "without the section); `particles` is required with `filter: ekpf` and refused "
           "otherwise. Values are the shipped configurations'.", ""]
    header = ("key", "", *[f"`{n}`" for n in names], "accepted", "help")
    for section, required in est.SCHEMA.items():
        keys = list(required)
        for n in names:
            block = data[n] if not section else (data[n].get(section) or {})
            keys += [k for k in block if k not in keys]
        rows = []
        for k in keys:
            full = f"{section}.{k}" if section else k
            values = []
            for n in names:
                block = data[n] if not section else data[n].get(section)
                values.append("—" if block is None or k not in block else _value(block[k]))
            rows.append((f"`{k}`", "required" if k in required else "optional", *values,
                         bounds.get(full, ""), help_.get(full) or comments.get(full, "")))
        out += [f"### `{section}`" if section else "### top level", "",
                _table(header, rows), ""]
    return "\n".join(out)


# -- cell files ------------------------------------------------------------------------------

def cell_section() -> str:
    from bms_node import resources
    from bms_node.model import cell

    shipped = yaml.safe_load(resources.cell_path().read_text())
    readme = (ROOT / "config" / "cells" / "README.md").read_text()
    readme = re.sub(r"^# .*\n", "", readme)  # its own title
    groups = (("top level", cell.TOP_KEYS, shipped), ("`limits`", cell.LIMIT_KEYS,
              shipped["limits"]), ("`rpc`", cell.RPC_KEYS, shipped["rpc"]),
              ("`wp_law`", cell.WP_KEYS, shipped["wp_law"]),
              ("optional", cell.OPTIONAL_KEYS, shipped),
              ("`slow_branch` (optional)", cell.SLOW_KEYS, shipped.get("slow_branch") or {}))
    rows = [(where, f"`{k}`", _value(block.get(k, "(absent)")) if k in block else "—")
            for where, keys, block in groups for k in keys]
    lo, hi = cell.SLOW_TAU_RANGE_S
    return "\n".join([
        "## Cell files (`config/cells/*.yaml`)", "", _doc(cell).split("\n\n")[0], "",
        f"The keys `bms_node.model.cell` accepts, with the shipped `{shipped['name']}` "
        f"(format_version {cell.FORMAT_VERSION}); `slow_branch.tau_s` must lie in "
        f"[{lo:g}, {hi:g}] s:", "",
        _table(("where", "key", f"`{shipped['name']}`"), rows), "",
        "The schema as `config/cells/README.md` gives it:", "", readme.strip(), ""])


# -- signal map ------------------------------------------------------------------------------

def signal_map_section() -> str:
    from bms_node.can import signal_map as sm

    lo, hi = sm.PERIOD_BOUNDS_S
    return "\n".join([
        "## Signal maps (`--signal-map`, `signal_map:`)", "", _literal_blocks(
            inspect.getdoc(sm) or "", "yaml"), "",
        _table(("key", "accepted"), [
            ("keys", ", ".join(f"`{k}`" for k in sm.KEYS)),
            ("`current_sign`", ", ".join(sm.SIGNS)),
            ("`current_unit`", ", ".join(sm.CURRENT_UNITS)),
            ("`voltage_unit`", ", ".join(sm.VOLTAGE_UNITS)),
            ("`series`, `parallel`", f"1 to {sm.MAX_CELLS}"),
            ("`sample_period_s`", f"[{lo:g}, {hi:g}] s"),
            ("file size", f"at most {sm.MAX_MAP_BYTES} bytes")]), ""])


# -- the sandbox's environment ---------------------------------------------------------------

def sandbox_section() -> str:
    lines = (ROOT / "tools" / "vcan-sandbox").read_text().splitlines()
    start = lines.index("# Environment:")
    block = []
    for line in lines[start + 1:]:
        if not line.startswith("#"):
            break
        block.append(line[2:] if line.startswith("# ") else line[1:])
    return "\n".join(["## Environment of `tools/vcan-sandbox`", "",
                      "From the script's own header:", "", "```text", *block, "```", ""])


def render() -> str:
    """The whole page."""
    return "\n".join([
        "# Configuration reference", "",
        "Generated at build time by `docs/hooks/config_reference.py` from the code's "
        "declarations and the shipped files, so it cannot drift from what the loaders "
        "accept. Every loader names the file and the key on an error.", "",
        node_section(), estimator_section(), cell_section(), signal_map_section(),
        sandbox_section()])
