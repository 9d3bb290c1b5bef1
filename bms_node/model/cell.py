"""Cell parameter files (``config/cells/*.yaml``, schema in ``config/cells/README.md``).

:func:`load_cell` validates and returns a :class:`CellParams`; every error names the file and
the key. :func:`dump_cell` writes the same schema (``to_dict`` is its inverse of loading).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bms_node.model.params import CellParams, Limits, ModelError, SlowBranch, WpLaw
from bms_node.model.temperature import AXIS_RANGE_C, TemperatureAxis, check_error_tables
from bms_node.yamlfile import KeyChecker, YamlFileError, read_yaml, short

__all__ = ["CellFileError", "CellParams", "Limits", "SlowBranch", "WpLaw", "dump_cell",
           "from_dict", "load_cell", "to_dict"]

FORMAT_VERSION = 1
TOP_KEYS = ("format_version", "name", "source", "capacity_ah", "coulombic_efficiency",
            "limits", "soc_axis", "ocv_v", "rb_ohm", "rpt_ohm", "cp_f", "rpc", "wp_law")
LIMIT_KEYS = ("voltage_min_v", "voltage_max_v", "current_min_a", "current_max_a")
OPTIONAL_KEYS = ("rb_step_ratio", "ocv_hysteresis_v", "slow_branch", "model_error",
                 "temperature")
TEMPERATURE_KEYS = ("axis_c", "reference_c", "rb_factor", "rp_factor", "tau_factor",
                    "rpc_factor")
TEMPERATURE_OPTIONAL = ("bias_std_v",)
ERROR_KEYS = ("window_s", "bias_tau_s", "bias_soc_length", "current_tau_s",
              "voltage_std_v", "soc_edges", "current_edges_c", "bias_std_v", "scored")
SLOW_KEYS = ("r_ohm", "tau_s")
#: A slow branch's time constant must lie in this range (s): slower than any pulse-fitted
#: branch, faster than a day.
SLOW_TAU_RANGE_S = (30.0, 86400.0)
RPC_KEYS = ("current_axis_a", "rpc_ohm")
#: Largest cell file read (bytes); the shipped one is 11 kB.
MAX_CELL_BYTES = 1 << 20
WP_KEYS = ("window_s", "e30_threshold_c", "didt_hold_c_per_s", "didt_fall_c_per_s",
           "rise_poly", "fall_step_per_s", "fall_fluct_per_s")


class CellFileError(ValueError):
    """A cell file is malformed; the message names the file and the key."""


class _Checker(KeyChecker):
    def __init__(self, source: str) -> None:
        super().__init__(source, CellFileError)

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"expected a number, got {type(value).__name__} "
                                 f"{short(value)}")
        if not np.isfinite(value):  # 1e400 reads as inf
            raise self.fail(key, f"not finite: {value!r}")
        return float(value)

    def text(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise self.fail(key, f"expected a string, got {type(value).__name__}")
        return value

    def vector(self, value: Any, key: str, length: int | None = None,
               why: str = "len(soc_axis)") -> np.ndarray:
        if not isinstance(value, list | tuple):
            raise self.fail(key, f"expected a list of numbers, got {type(value).__name__}")
        out = np.array([self.number(v, f"{key}[{i}]") for i, v in enumerate(value)])
        if length is not None and len(out) != length:
            raise self.fail(key, f"expected {length} values ({why}), got {len(out)}")
        return out

    def increasing(self, values: np.ndarray, key: str) -> None:
        bad = np.flatnonzero(np.diff(values) <= 0)
        if bad.size:
            i = bad[0]
            raise self.fail(key, f"axis not strictly increasing at index {i + 1} "
                                 f"({values[i]!r} then {values[i + 1]!r})")

    def positive(self, values: np.ndarray, key: str, allow_zero: bool = False) -> None:
        bad = np.flatnonzero(values < 0 if allow_zero else values <= 0)
        if bad.size:
            what = "negative" if values[bad[0]] < 0 else "zero"
            raise self.fail(f"{key}[{bad[0]}]", f"{what} value {values[bad[0]]!r} "
                                                f"(must be {'>=' if allow_zero else '>'} 0)")


def from_dict(data: Any, source: str = "<memory>") -> CellParams:
    """Validate a parsed cell file and build :class:`CellParams`; ``source`` names the file."""
    c = _Checker(source)
    top = c.mapping(data, "", TOP_KEYS, OPTIONAL_KEYS)
    version = top["format_version"]
    if isinstance(version, bool) or version != FORMAT_VERSION:
        raise c.fail("format_version", f"expected {FORMAT_VERSION}, got {short(version)}")
    capacity = c.number(top["capacity_ah"], "capacity_ah")
    if capacity <= 0:
        raise c.fail("capacity_ah", f"must be > 0, got {capacity!r}")
    step_ratio = c.number(top.get("rb_step_ratio", 1.0), "rb_step_ratio")
    if not 0.2 <= step_ratio <= 5.0:
        raise c.fail("rb_step_ratio", f"must be in [0.2, 5], got {step_ratio!r}")
    eta = c.number(top["coulombic_efficiency"], "coulombic_efficiency")
    if not 0 < eta <= 1:
        raise c.fail("coulombic_efficiency", f"must be in (0, 1], got {eta!r}")

    lim = c.mapping(top["limits"], "limits", LIMIT_KEYS)
    limits = Limits(*(c.number(lim[k], f"limits.{k}") for k in LIMIT_KEYS))
    if limits.voltage_min_v >= limits.voltage_max_v:
        raise c.fail("limits.voltage_max_v", "must be greater than limits.voltage_min_v")
    if limits.current_min_a >= 0:
        raise c.fail("limits.current_min_a", f"must be < 0, got {limits.current_min_a!r}")
    if limits.current_max_a <= 0:
        raise c.fail("limits.current_max_a", f"must be > 0, got {limits.current_max_a!r}")

    soc_axis = c.vector(top["soc_axis"], "soc_axis")
    if len(soc_axis) < 2:
        raise c.fail("soc_axis", f"needs at least 2 points, got {len(soc_axis)}")
    c.increasing(soc_axis, "soc_axis")
    if soc_axis[0] < 0 or soc_axis[-1] > 1:
        raise c.fail("soc_axis", f"outside [0, 1]: [{soc_axis[0]!r}, {soc_axis[-1]!r}]")
    n = len(soc_axis)
    ocv_v = c.vector(top["ocv_v"], "ocv_v", n)
    c.increasing(ocv_v, "ocv_v")
    tables = {}
    for key in ("rb_ohm", "rpt_ohm", "cp_f"):
        tables[key] = c.vector(top[key], key, n)
        c.positive(tables[key], key)

    rpc = c.mapping(top["rpc"], "rpc", RPC_KEYS)
    current_axis = c.vector(rpc["current_axis_a"], "rpc.current_axis_a")
    c.increasing(current_axis, "rpc.current_axis_a")
    if np.any(current_axis == 0):
        raise c.fail("rpc.current_axis_a", "must not contain 0 (Rp,c is undefined at I = 0)")
    if not (np.any(current_axis < 0) and np.any(current_axis > 0)):
        raise c.fail("rpc.current_axis_a", "needs at least one discharge (< 0) and one "
                                           "charge (> 0) current")
    rows = rpc["rpc_ohm"]
    if not isinstance(rows, list) or len(rows) != len(current_axis):
        got = len(rows) if isinstance(rows, list) else type(rows).__name__
        raise c.fail("rpc.rpc_ohm", f"expected {len(current_axis)} rows (one per "
                                    f"rpc.current_axis_a entry), got {got}")
    rpc_ohm = np.array([c.vector(r, f"rpc.rpc_ohm[{i}]", n) for i, r in enumerate(rows)])
    for i, row in enumerate(rpc_ohm):
        c.positive(row, f"rpc.rpc_ohm[{i}]")
    hysteresis = top.get("ocv_hysteresis_v", 0.0)
    if isinstance(hysteresis, list | tuple):
        hysteresis = c.vector(hysteresis, "ocv_hysteresis_v", n)
        c.positive(hysteresis, "ocv_hysteresis_v", allow_zero=True)
    else:
        hysteresis = c.number(hysteresis, "ocv_hysteresis_v")
        if hysteresis < 0:
            raise c.fail("ocv_hysteresis_v", f"must be >= 0, got {hysteresis!r}")

    slow = None
    if "slow_branch" in top:
        branch = c.mapping(top["slow_branch"], "slow_branch", SLOW_KEYS)
        slow = SlowBranch(*(c.number(branch[k], f"slow_branch.{k}") for k in SLOW_KEYS))
        if slow.r_ohm <= 0:
            raise c.fail("slow_branch.r_ohm", f"must be > 0, got {slow.r_ohm!r}")
        low, high = SLOW_TAU_RANGE_S
        if not low <= slow.tau_s <= high:
            raise c.fail("slow_branch.tau_s", f"must be in [{low:g}, {high:g}] s, got "
                                              f"{slow.tau_s!r}")

    error = _model_error(c, top["model_error"]) if "model_error" in top else None
    thermal = (_temperature(c, top["temperature"], error, len(current_axis))
               if "temperature" in top else None)

    wp = c.mapping(top["wp_law"], "wp_law", WP_KEYS)
    poly = c.vector(wp["rise_poly"], "wp_law.rise_poly")
    if len(poly) != 3:
        raise c.fail("wp_law.rise_poly", f"expected 3 coefficients (a, b, c), got {len(poly)}")
    law = WpLaw(
        window_s=c.number(wp["window_s"], "wp_law.window_s"),
        e30_threshold_c=c.number(wp["e30_threshold_c"], "wp_law.e30_threshold_c"),
        didt_hold_c_per_s=c.number(wp["didt_hold_c_per_s"], "wp_law.didt_hold_c_per_s"),
        didt_fall_c_per_s=c.number(wp["didt_fall_c_per_s"], "wp_law.didt_fall_c_per_s"),
        rise_poly=(float(poly[0]), float(poly[1]), float(poly[2])),
        fall_step_per_s=c.number(wp["fall_step_per_s"], "wp_law.fall_step_per_s"),
        fall_fluct_per_s=c.number(wp["fall_fluct_per_s"], "wp_law.fall_fluct_per_s"),
    )
    if law.window_s <= 0:
        raise c.fail("wp_law.window_s", f"must be > 0, got {law.window_s!r}")
    if law.e30_threshold_c <= 0:
        raise c.fail("wp_law.e30_threshold_c", f"must be > 0, got {law.e30_threshold_c!r}")
    if law.didt_hold_c_per_s < 0:
        raise c.fail("wp_law.didt_hold_c_per_s", "must be >= 0")
    if law.didt_fall_c_per_s < law.didt_hold_c_per_s:
        raise c.fail("wp_law.didt_fall_c_per_s", "must be >= wp_law.didt_hold_c_per_s")
    for key in ("fall_step_per_s", "fall_fluct_per_s"):
        if getattr(law, key) > 0:
            raise c.fail(f"wp_law.{key}", f"must be <= 0 (a fall rate), got {getattr(law, key)!r}")

    return CellParams(
        name=c.text(top["name"], "name"), source=c.text(top["source"], "source"),
        capacity_ah=capacity, coulombic_efficiency=eta, limits=limits,
        soc_axis=soc_axis, ocv_v=ocv_v, rb_ohm=tables["rb_ohm"], rpt_ohm=tables["rpt_ohm"],
        cp_f=tables["cp_f"], rpc_current_axis_a=current_axis, rpc_ohm=rpc_ohm, wp_law=law,
        rb_step_ratio=step_ratio, ocv_hysteresis_v=hysteresis, slow_branch=slow,
        model_error=error, temperature=thermal,
    )


def _temperature(c: _Checker, value: Any, error: ModelError | None,
                 rpc_rows: int) -> TemperatureAxis:
    """The ``temperature`` section (:class:`TemperatureAxis`), checked."""
    m = c.mapping(value, "temperature", TEMPERATURE_KEYS, TEMPERATURE_OPTIONAL)
    axis = c.vector(m["axis_c"], "temperature.axis_c")
    if len(axis) < 2:
        raise c.fail("temperature.axis_c", f"needs at least 2 temperatures, got {len(axis)}")
    c.increasing(axis, "temperature.axis_c")
    low, high = AXIS_RANGE_C
    if axis[0] < low or axis[-1] > high:
        raise c.fail("temperature.axis_c", f"outside [{low:g}, {high:g}] °C: "
                                           f"[{axis[0]!r}, {axis[-1]!r}]")
    reference = c.number(m["reference_c"], "temperature.reference_c")
    if reference not in axis.tolist():
        raise c.fail("temperature.reference_c", f"{reference!r} is not a point of "
                                                f"temperature.axis_c {axis.tolist()}")
    factors = {}
    for key in ("rb_factor", "rp_factor", "tau_factor"):
        factors[key] = c.vector(m[key], f"temperature.{key}", len(axis), "len(axis_c)")
        c.positive(factors[key], f"temperature.{key}")
        at_reference = factors[key][axis.tolist().index(reference)]
        if at_reference != 1.0:
            raise c.fail(f"temperature.{key}", f"must be 1 at reference_c, got "
                                               f"{at_reference!r}")
    rows = m["rpc_factor"]
    if not isinstance(rows, list) or len(rows) != len(axis):
        raise c.fail("temperature.rpc_factor", f"expected {len(axis)} rows (one per axis_c "
                                               "point)")
    rpc = np.array([c.vector(r, f"temperature.rpc_factor[{k}]", rpc_rows,
                             "len(rpc.current_axis_a)") for k, r in enumerate(rows)])
    for k, row in enumerate(rpc):
        c.positive(row, f"temperature.rpc_factor[{k}]")
    if np.any(rpc[axis.tolist().index(reference)] != 1.0):
        raise c.fail("temperature.rpc_factor", "must be 1 at reference_c")
    tables: tuple[np.ndarray, ...] = ()
    if "bias_std_v" in m:
        rows = m["bias_std_v"]
        if not isinstance(rows, list):
            raise c.fail("temperature.bias_std_v", "expected one table per axis point")
        for k, t in enumerate(rows):
            if not isinstance(t, list):
                raise c.fail(f"temperature.bias_std_v[{k}]", "expected a table (rows of "
                                                             "numbers, as model_error.bias_std_v)")
        tables = tuple(np.array([c.vector(r, f"temperature.bias_std_v[{k}][{i}]")
                                 for i, r in enumerate(t)]) for k, t in enumerate(rows))
        for k, t in enumerate(tables):
            c.positive(t.ravel(), f"temperature.bias_std_v[{k}]")
    out = TemperatureAxis(axis, reference, factors["rb_factor"], factors["rp_factor"],
                          factors["tau_factor"], rpc, tables)
    problem = check_error_tables(out, error)
    if problem is not None:
        key, _, why = problem.partition(": ")
        raise c.fail(key, why)
    return out


def _model_error(c: _Checker, value: Any) -> ModelError:
    """The ``model_error`` section (:class:`ModelError`), checked."""
    m = c.mapping(value, "model_error", ERROR_KEYS)
    scalars = {k: c.number(m[k], f"model_error.{k}")
               for k in ("window_s", "bias_tau_s", "bias_soc_length", "current_tau_s",
                         "voltage_std_v")}
    for key, number in scalars.items():
        if number <= 0:
            raise c.fail(f"model_error.{key}", f"must be > 0, got {number!r}")
    soc_edges = c.vector(m["soc_edges"], "model_error.soc_edges")
    current_edges = c.vector(m["current_edges_c"], "model_error.current_edges_c")
    for key, edges in (("soc_edges", soc_edges), ("current_edges_c", current_edges)):
        if len(edges) < 2:
            raise c.fail(f"model_error.{key}", f"needs at least 2 edges, got {len(edges)}")
        c.increasing(edges, f"model_error.{key}")
    if soc_edges[0] != 0.0 or soc_edges[-1] != 1.0:
        raise c.fail("model_error.soc_edges", f"must run from 0 to 1, got [{soc_edges[0]!r}, "
                                              f"{soc_edges[-1]!r}]")
    if current_edges[0] != 0.0:
        raise c.fail("model_error.current_edges_c", f"must start at 0, got {current_edges[0]!r}")
    rows = m["bias_std_v"]
    if not isinstance(rows, list) or len(rows) != len(soc_edges) - 1:
        got = len(rows) if isinstance(rows, list) else type(rows).__name__
        raise c.fail("model_error.bias_std_v", f"expected {len(soc_edges) - 1} rows (one per "
                                               f"SOC band), got {got}")
    table = np.array([c.vector(r, f"model_error.bias_std_v[{i}]", len(current_edges),
                               "one per current band")
                      for i, r in enumerate(rows)])
    for i, row in enumerate(table):
        c.positive(row, f"model_error.bias_std_v[{i}]")
    scored = m["scored"]
    if not isinstance(scored, list) or not all(isinstance(v, str) for v in scored):
        raise c.fail("model_error.scored", "expected a list of strings (where it was measured)")
    return ModelError(bias_std_v=table, soc_edges=soc_edges, current_edges_c=current_edges,
                      bias_tau_s=scalars["bias_tau_s"],
                      bias_soc_length=scalars["bias_soc_length"],
                      current_tau_s=scalars["current_tau_s"],
                      voltage_std_v=scalars["voltage_std_v"],
                      window_s=scalars["window_s"], scored=tuple(scored))


def load_cell(path: str | Path) -> CellParams:
    """Read and validate a cell YAML file; raises :class:`CellFileError`."""
    path = Path(path)
    try:
        data = read_yaml(path, MAX_CELL_BYTES, "cell file")
    except YamlFileError as exc:
        raise CellFileError(str(exc)) from None
    return from_dict(data, str(path))


def to_dict(cell: CellParams) -> dict[str, Any]:
    """The cell as plain Python data in the file schema (``from_dict`` reads it back)."""
    def floats(a: np.ndarray | float) -> list:
        return np.asarray(a, dtype=float).tolist()

    law = cell.wp_law
    slow = ({"slow_branch": {"r_ohm": float(cell.slow_branch.r_ohm),
                             "tau_s": float(cell.slow_branch.tau_s)}}
            if cell.slow_branch is not None else {})
    error = cell.model_error
    errors = ({"model_error": {
        "window_s": float(error.window_s), "bias_tau_s": float(error.bias_tau_s),
        "bias_soc_length": float(error.bias_soc_length),
        "current_tau_s": float(error.current_tau_s),
        "voltage_std_v": float(error.voltage_std_v), "soc_edges": floats(error.soc_edges),
        "current_edges_c": floats(error.current_edges_c),
        "bias_std_v": floats(error.bias_std_v), "scored": list(error.scored)}}
        if error is not None else {})
    thermal = cell.temperature
    temperatures = ({"temperature": {
        "axis_c": floats(thermal.axis_c), "reference_c": float(thermal.reference_c),
        "rb_factor": floats(thermal.rb_factor), "rp_factor": floats(thermal.rp_factor),
        "tau_factor": floats(thermal.tau_factor), "rpc_factor": floats(thermal.rpc_factor),
        **({"bias_std_v": [floats(t) for t in thermal.bias_std_v]}
           if thermal.bias_std_v else {})}}
        if thermal is not None else {})
    return {
        "format_version": FORMAT_VERSION,
        "name": cell.name,
        "source": cell.source,
        "capacity_ah": float(cell.capacity_ah),
        "coulombic_efficiency": float(cell.coulombic_efficiency),
        "limits": {k: float(getattr(cell.limits, k)) for k in LIMIT_KEYS},
        "soc_axis": floats(cell.soc_axis),
        "ocv_v": floats(cell.ocv_v),
        "rb_ohm": floats(cell.rb_ohm),
        "rpt_ohm": floats(cell.rpt_ohm),
        "cp_f": floats(cell.cp_f),
        "rpc": {"current_axis_a": floats(cell.rpc_current_axis_a),
                "rpc_ohm": floats(cell.rpc_ohm)},
        "wp_law": {k: (list(map(float, law.rise_poly)) if k == "rise_poly"
                       else float(getattr(law, k))) for k in WP_KEYS},
        "rb_step_ratio": float(cell.rb_step_ratio),
        "ocv_hysteresis_v": (float(cell.ocv_hysteresis_v) if np.ndim(cell.ocv_hysteresis_v) == 0
                             else floats(cell.ocv_hysteresis_v)),
        **slow,
        **errors,
        **temperatures,
    }


def dump_cell(cell: CellParams, path: str | Path, header: str = "") -> None:
    """Write ``cell`` as a YAML file in the schema; ``header`` becomes leading comment lines.

    The data are validated as :func:`load_cell` would first (raises :class:`CellFileError`
    naming ``path`` and the key), so no file that cannot be loaded is ever written."""
    from_dict(to_dict(cell), str(path))
    comment = "".join(f"# {line}\n" for line in header.splitlines())
    body = yaml.safe_dump(to_dict(cell), sort_keys=False, default_flow_style=None, width=100)
    Path(path).write_text(comment + body)
