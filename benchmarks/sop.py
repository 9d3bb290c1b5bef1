"""State of power, closed loop on the simulated cell (issue 25).

Per seed: the simulated cell (``sim/cells/lfp-8ah-sim.yaml``), parked (``--park-s``,
10 min), drives three UDDS cycles (from a point of the cycle drawn by the seed) from a start
SOC between 92 and 97 % (drawn by the seed) down to 6 % SOC (10 Hz, sensor noise of that
seed). The filter (``--config``, the shipped cell file ``lfp-8ah``) runs on the measured
samples, started as the daemon starts without ``initial_soc`` (``--start voltage``: from
the first voltage) or from the configuration's prior (``--start prior``: 50 ± 30 % for
``ekpf-dpr``). At ``--moments`` instants spaced ``--spacing-s`` apart around each of
90/50/10 % true SOC, the filter's 10 s charge and discharge limits
(:mod:`bms_node.estimation.power`) are applied to a copy of the plant for 10 s (a constant
current, its true voltage every 0.1 s). Reported per SOC and direction: how often the
voltage crossed its limit, how far inside it the voltage ended where a voltage limit set
the published current and it did not cross (mean and worst), the published current over
the true limit (bisection on the plant, same cap), and the filter's SOC error and |e|/σ.
Two caps: the cell file's current limits (the published limits; where they bind the voltage
ends far from its limit) and ``--wide-c`` times the capacity (the voltage limits bind
everywhere: the model's prediction itself is tested). Temperature: 25 °C only (the
temperature axis has not landed; 0 °C is pending).

    python benchmarks/sop.py --seeds 0-11 --moments 6
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import code_version  # noqa: E402
from bms_node.estimation import power  # noqa: E402
from bms_node.estimation.config import load_config  # noqa: E402
from bms_node.estimation.kernel import PackEstimator  # noqa: E402
from bms_node.model.cell import load_cell  # noqa: E402
from bms_node.model.params import CellParams  # noqa: E402
from sim import profiles  # noqa: E402
from sim.cell import SimCellParams, _integrate, _State, load_params, simulate  # noqa: E402
from sim.sensor import Sensor  # noqa: E402

TARGETS = (0.9, 0.5, 0.1)
HORIZON_S = 10.0
DT_S = 0.1
START_SOC, END_SOC = 0.97, 0.06  # the drive: three UDDS cycles between them ...
START_SPREAD = 0.05  # ... from a start SOC up to this much lower (per seed) ...
PARK_S = 600.0  # ... after this long parked (default; the filter's rest check reads the OCV)


def seeds(text: str) -> list[int]:
    """``0-4`` or ``0,3,5`` → seeds."""
    if "-" in text:
        low, high = text.split("-")
        return list(range(int(low), int(high) + 1))
    return [int(v) for v in text.split(",")]


def pulse_extreme(plant: SimCellParams, state: _State, current_a: float) -> float:
    """The plant's lowest (discharge) or highest (charge) true voltage (V) over a constant
    ``current_a`` (A) for HORIZON_S from ``state``."""
    n = round(HORIZON_S / DT_S)
    t = np.arange(1, n + 1) * DT_S
    arrays, _ = _integrate(plant, t, np.full(n, current_a), state, dt0_s=DT_S)
    v = arrays["voltage_v"]
    return float(v.max() if current_a > 0 else v.min())


def true_limit(plant: SimCellParams, cell: CellParams, state: _State, sign: float,
               cap_a: float) -> float:
    """The largest |I| (A, up to ``cap_a``) the plant carries for HORIZON_S without
    crossing the cell file's voltage limit, by bisection."""
    def holds(magnitude: float) -> bool:
        v = pulse_extreme(plant, state, sign * magnitude)
        return (v <= cell.limits.voltage_max_v if sign > 0
                else v >= cell.limits.voltage_min_v)

    if holds(cap_a):
        return cap_a
    lo, hi = 0.0, cap_a
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if holds(mid) else (lo, mid)
    return lo


def run_seed(seed: int, config: str, cell: CellParams, plant: SimCellParams,
             moments: int, spacing_s: float, wide_c: float, start: str,
             park_s: float) -> list[dict]:
    """All trials of one seed (module docstring)."""
    rng = np.random.default_rng(seed)  # each seed: its own start SOC and drive phase
    soc0 = START_SOC - START_SPREAD * rng.random()
    udds = profiles.drive_cycle("udds", plant.capacity_ah, (soc0 - END_SOC) / 3)
    phase = np.roll(udds.current_a, int(rng.integers(len(udds.current_a))))
    drive = profiles.Segment(phase, "udds")
    parked = [profiles.rest(park_s)] if park_s > 0 else []
    profile = profiles.concatenate([*parked, drive, drive, drive])
    truth = simulate(profile, soc0, plant)
    measured = Sensor(seed=seed).apply(truth)
    soc_true = np.asarray(truth.soc_true)
    stop = len(soc_true)
    picks: dict[int, float] = {}
    step = round(spacing_s / DT_S)
    for target in TARGETS:
        centre = int(np.argmax(soc_true <= target))
        for j in range(moments):
            picks[centre + (j - (moments - 1) // 2) * step] = target
    est = PackEstimator(load_config(config), cell, 1, seed=seed)
    settings = power.PowerSettings(horizons_s=(HORIZON_S,))
    t = np.asarray(measured.time_s)
    dt = np.diff(t, prepend=t[0] - DT_S)
    current, voltage = np.asarray(measured.current_a), np.asarray(measured.voltage_v)
    true_current = np.asarray(truth.current_a)
    if start == "voltage":
        est.init_from_voltage([float(voltage[0])])
    out = []
    for k in range(stop):
        est.step(float(current[k]), [float(voltage[k])], float(dt[k]))
        if k not in picks:
            continue
        _, state = _integrate(plant, t[:k + 1], true_current[:k + 1],
                              _State(soc0, 0.0, (0.0,) * len(plant.branches)))
        view = est.power_view()
        for cap_name, low, high in (("file", None, None),
                                    ("wide", -wide_c * cell.capacity_ah,
                                     wide_c * cell.capacity_ah)):
            lim = power.limits(cell, view, settings, low, high)
            for sign, limit, by_current, cap in (
                    (1.0, lim.charge_current_a[0, 0], lim.charge_by_current[0, 0],
                     high or cell.limits.current_max_a),
                    (-1.0, lim.discharge_current_a[0, 0], lim.discharge_by_current[0, 0],
                     -(low or cell.limits.current_min_a))):
                v = pulse_extreme(plant, copy.copy(state), float(limit))
                bound = cell.limits.voltage_max_v if sign > 0 else cell.limits.voltage_min_v
                margin = sign * (bound - v)  # >= 0: inside the limit
                best = true_limit(plant, cell, state, sign, cap)
                out.append({"seed": seed, "target": picks[k], "soc_true": soc_true[k],
                            "soc": float(view.soc[0]), "soc_std": float(view.soc_std[0]),
                            "cap": cap_name, "direction": "charge" if sign > 0 else "discharge",
                            "limit_a": abs(float(limit)), "true_a": best,
                            "by_current": bool(by_current), "margin_v": margin})
    return out


def summarize(rows: list[dict]) -> list[str]:
    """One line per cap, SOC and direction."""
    lines = [f"{'cap':<5} {'SOC':>4} {'dir':<9} {'n':>4} {'cross':>7} {'by I':>5} "
             f"{'end margin mV mean/max':>23} {'limit/true min/mean':>20} {'SOC err max':>11} "
             f"{'|e|/σ max':>9}"]
    for cap in ("file", "wide"):
        for target in TARGETS:
            for direction in ("discharge", "charge"):
                sel = [r for r in rows if r["cap"] == cap and r["target"] == target
                       and r["direction"] == direction]
                if not sel:
                    continue
                margin = np.array([r["margin_v"] for r in sel])
                volt = np.array([not r["by_current"] for r in sel])
                ratio = np.array([r["limit_a"] / r["true_a"] if r["true_a"] > 0 else 1.0
                                  for r in sel])
                err = max(abs(r["soc"] - r["soc_true"]) for r in sel)
                z = max(abs(r["soc"] - r["soc_true"]) / r["soc_std"] for r in sel)
                inside = volt & (margin >= 0.0)
                ends = (f"{1e3 * margin[inside].mean():7.1f} / {1e3 * margin[inside].max():6.1f}"
                        if inside.any() else "   (current-limited)")
                lines.append(f"{cap:<5} {100 * target:>3.0f}% {direction:<9} {len(sel):>4} "
                             f"{100 * np.mean(margin < 0):6.1f}% {np.sum(~volt):>5} "
                             f"{ends:>23} {ratio.min():9.3f} / {ratio.mean():5.3f} "
                             f"{100 * err:10.2f}% {z:9.2f}")
    n = len(rows)
    crossed = sum(r["margin_v"] < 0 for r in rows)
    lines.append(f"all: {n} trials, {crossed} crossed ({100 * crossed / max(n, 1):.2f} %)")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-11")
    parser.add_argument("--config", default="ekpf-dpr")
    parser.add_argument("--cell", default=str(ROOT / "config/cells/lfp-8ah.yaml"))
    parser.add_argument("--moments", type=int, default=6, help="trials per SOC per seed")
    parser.add_argument("--spacing-s", type=float, default=30.0)
    parser.add_argument("--start", choices=("voltage", "prior"), default="voltage")
    parser.add_argument("--park-s", type=float, default=PARK_S,
                        help="parked before the drive (s; 0: the filter starts under load)")
    parser.add_argument("--wide-c", type=float, default=10.0,
                        help="current cap of the voltage-limit rows (C-rate)")
    args = parser.parse_args()
    cell, plant = load_cell(args.cell), load_params()
    start = time.time()
    rows: list[dict] = []
    for seed in seeds(args.seeds):
        rows += run_seed(seed, args.config, cell, plant, args.moments, args.spacing_s,
                         args.wide_c, args.start, args.park_s)
    print(f"# benchmarks/sop.py at {code_version(ROOT)}: config {args.config}, cell "
          f"{cell.name}, plant {plant.name}, seeds {args.seeds}, {args.moments} moments "
          f"{args.spacing_s:g} s apart per SOC, park {args.park_s:g} s, start {args.start}, "
          f"horizon {HORIZON_S:g} s, 25 °C (0 °C pending: no temperature axis yet), "
          f"{time.time() - start:.0f} s")
    print("\n".join(summarize(rows)))


if __name__ == "__main__":
    main()
