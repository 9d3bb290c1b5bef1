"""A synthetic fleet for ``bms-node fleet``: N vehicles' logs, with their truths and manifest.

``python -m sim.fleet OUT --logs N [--duration-s S] [--seed K]`` writes ``OUT/logs/vNNN/*``
and ``OUT/manifest.csv``. Each log is drawn from the seed: a drive cycle (udds, us06 or
hwfet, from its start), a cell age (capacity 80-100 % of new, resistance 100-150 %), a true
start SOC (0.6-0.95; a cycle takes out up to 40 % of the aged capacity) and a sensor noise
seed. The logs take turns through four layouts: the recording CSV (with ``soc_true``), the
same gzip-compressed, and two foreign CAN buses as Vector ``.asc`` logs, each with its own
DBC and signal map (a 4s2p pack on a 29-bit ID, Motorola voltage, discharge-positive
current; a 1s1p cell on an 11-bit ID, Intel, charge-positive). CAN logs carry no truth, so
only the CSV logs are scored against one. The manifest gives every log its vehicle, map and
DBC, and the estimator's start SOC (0.5: the start-SOC policy of a back-test that does not
trust the pack's last state).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import numpy as np

from bms_node.recording import Recording, write_csv
from sim import profiles
from sim.cell import load_params
from sim.pack import cell_params
from sim.scenario import make_recording

DRIVES = ("udds", "us06", "hwfet")
LAYOUTS = ("csv", "csv.gz", "asc-4s2p", "asc-1s1p")
ESTIMATOR_SOC0 = 0.5


@dataclass(frozen=True)
class Bus:
    """A foreign CAN layout: its DBC text, signal map YAML, message, series and parallel
    count, and whether its current is discharge-positive."""

    dbc: str
    signal_map: str
    message: str
    series: int
    parallel: int
    discharge_positive: bool


BUSES = {
    "asc-4s2p": Bus('''VERSION ""

BS_:

BU_: BATT VCU

BO_ 2566869221 BATT_PackStatus: 8 BATT
 SG_ PackCurrent : 0|32@1- (1,0) [-2147483648|2147483647] "mA" VCU
 SG_ PackVoltage : 39|16@0+ (0.001,0) [0|65.535] "V" VCU
''', """message: BATT_PackStatus
current: PackCurrent
current_sign: discharge-positive
pack_voltage: PackVoltage
series: 4
parallel: 2
e2e: false
sample_period_s: 0.1
""", "BATT_PackStatus", 4, 2, True),
    "asc-1s1p": Bus('''VERSION ""

BS_:

BU_: CELL HOST

BO_ 801 CELL_Meas: 8 CELL
 SG_ CellCurrent : 0|16@1- (0.01,0) [-327.68|327.67] "A" HOST
 SG_ CellVoltage : 16|16@1+ (0.0001,0) [0|6.5535] "V" HOST
''', """message: CELL_Meas
current: CellCurrent
current_sign: charge-positive
pack_voltage: CellVoltage
series: 1
parallel: 1
e2e: false
sample_period_s: 0.1
""", "CELL_Meas", 1, 1, False),
}


@dataclass(frozen=True)
class Vehicle:
    """One log's draw: drive cycle, capacity and resistance factors of the aged cell, true
    start SOC (fraction), sensor noise seed, layout."""

    drive: str
    capacity_factor: float
    resistance_factor: float
    soc0_true: float
    noise_seed: int
    layout: str


def draw(index: int, seed: int) -> Vehicle:
    """Log ``index``'s vehicle, the same for the same ``seed``."""
    rng = np.random.default_rng([seed, index])
    return Vehicle(drive=DRIVES[int(rng.integers(len(DRIVES)))],
                   capacity_factor=float(rng.uniform(0.8, 1.0)),
                   resistance_factor=float(rng.uniform(1.0, 1.5)),
                   soc0_true=float(rng.uniform(0.6, 0.95)), noise_seed=int(rng.integers(2**31)),
                   layout=LAYOUTS[index % len(LAYOUTS)])


def simulate(vehicle: Vehicle, samples: int) -> Recording:
    """The vehicle's first ``samples`` samples (10 Hz) of its drive, with sensor noise. A log
    longer than one cycle repeats it, the vehicle's power scaled down by the repeats so the
    whole log draws the charge one cycle draws (an hour of UDDS from 60 % stays above 20 %)."""
    params = cell_params(load_params(), vehicle.capacity_factor, vehicle.resistance_factor)
    options = {"soc0": vehicle.soc0_true, "seed": vehicle.noise_seed, "cell_params": params,
               "capacity_ah": params.capacity_ah}
    rec = make_recording(vehicle.drive, **options)
    if len(rec) < samples:
        repeat = math.ceil(samples / len(rec))
        rec = make_recording(vehicle.drive, repeat=repeat,
                             udds_soc_drop=profiles.UDDS_SOC_DROP / repeat, **options)
    return rec.slice(0, samples)


def write_asc(rec: Recording, bus: Bus, path: Path) -> None:
    """``rec`` as the bus's frames (one a sample, 0.1 s apart) in a Vector .asc log."""
    msg = cantools.database.load_string(bus.dbc).get_message_by_name(bus.message)
    names = [s.name for s in msg.signals]
    current_name, voltage_name = names if "Current" in names[0] else names[::-1]
    current = msg.get_signal_by_name(current_name)
    per_a = 1000.0 if current.unit == "mA" else 1.0
    step = float(current.scale)
    sign = -1.0 if bus.discharge_positive else 1.0
    with can.Logger(str(path)) as writer:
        for k, (i, v) in enumerate(zip(rec.current_a.tolist(), rec.voltage_v.tolist(),
                                       strict=True)):
            reading = round(sign * bus.parallel * i * per_a / step) * step  # on its resolution
            data = msg.encode({current_name: reading, voltage_name: bus.series * v})
            writer.on_message_received(can.Message(
                timestamp=1e9 + 0.1 * k, arbitration_id=msg.frame_id & 0x1FFFFFFF,
                is_extended_id=msg.is_extended_frame, data=data, channel=1))


def write_fleet(out: Path, logs: int, samples: int, seed: int = 0) -> list[dict[str, str]]:
    """Write the fleet (see the module docstring); returns the manifest's rows."""
    for name, bus in BUSES.items():
        (out / f"{name}.dbc").write_text(bus.dbc)
        (out / f"{name}.yaml").write_text(bus.signal_map)
    rows = []
    for index in range(logs):
        vehicle = draw(index, seed)
        folder = out / "logs" / f"v{index:03d}"
        folder.mkdir(parents=True, exist_ok=True)
        rec = simulate(vehicle, samples)
        row = {"log": "", "vehicle": f"v{index:03d}", "signal_map": "", "dbc": "",
               "soc0_est": str(ESTIMATOR_SOC0)}
        if vehicle.layout in BUSES:
            path = folder / f"{vehicle.drive}.asc"
            write_asc(rec, BUSES[vehicle.layout], path)
            row.update(signal_map=f"{vehicle.layout}.yaml", dbc=f"{vehicle.layout}.dbc")
        else:
            path = folder / f"{vehicle.drive}.csv"
            write_csv(rec, path)
            if vehicle.layout == "csv.gz":
                path = path.with_name(path.name + ".gz")
                path.write_bytes(gzip.compress(path.with_suffix("").read_bytes(), mtime=0))
                path.with_suffix("").unlink()
        row["log"] = path.relative_to(out).as_posix()
        rows.append(row)
    with (out / "manifest.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["log"])
        writer.writeheader()
        writer.writerows(rows)
    return rows


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.fleet``; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m sim.fleet", description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path, help="output directory (created)")
    p.add_argument("--logs", type=int, default=20, help="how many logs (default 20)")
    p.add_argument("--duration-s", type=float, default=600.0,
                   help="length of each log, s at 10 Hz (default 600; us06 is 600 s long)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    args = p.parse_args(argv)
    samples = round(10 * args.duration_s)
    if args.logs < 1 or not 2 <= samples <= 6000:
        print("python -m sim.fleet: --logs must be >= 1 and --duration-s in [0.2, 600]",
              file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    write_fleet(args.out, args.logs, samples, args.seed)
    print(f"wrote {args.logs} logs of {samples / 10:g} s and {args.out / 'manifest.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
