"""``bms-sim``: the simulated pack node. Plays a profile onto a CAN bus at 10 Hz.

Each sample ``k`` becomes one PACK_Measurement frame (current and voltage, alive counter
``k mod 15``) followed by one SIM_Truth frame (the simulated cell's true SOC and Up, same
counter). Samples come from :func:`sim.scenario.make_recording` (the same function
``bms-node evaluate --profile`` uses, so the same name, SOC and seed give the same samples),
or from a CSV file: ``time_s,current_a`` (a current profile, run through the simulated cell)
or ``time_s,current_a,voltage_v[,soc_true][,up_true_v]`` (a recording, sent as it is).
After a simulated profile the pack stays on the bus at 0 A for ``--park-s`` (600 s): the
vehicle parked, its BMS awake, so a receiver sees the rest that follows a drive.
A pack with ``--ambient-c T`` self-heats (:mod:`sim.thermal`) and each sample also carries
PACK_Temperature, the PACK_CellTemperature frames and the SIM_ThermalTruth frames;
``--sensor-fault`` breaks one cell's temperature sensor from a given time.

Sending schedule: sample ``k`` leaves at ``t0 + k · 0.1 s / time_scale`` on the monotonic
clock (absolute deadlines, so no drift accumulates; a late sample is sent at once and the
next deadline is unchanged). python-can's BCM periodic tasks are not used: they repeat a
fixed payload, and every frame here carries a new sample.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from bms_node import __version__
from bms_node.can.bus import open_bus, send
from bms_node.can.codec import BmsCodec, Measurement, Truth
from bms_node.can.pack_codec import PackCodec
from bms_node.can.temperature import TEMPERATURE_CELLS, TemperatureCodec
from bms_node.estimation.pack import pack_soc
from bms_node.recording import LIMITS, Recording, RecordingError, is_csv, open_text, read_csv
from bms_node.service.collector import IdleCollector
from bms_node.service.logs import setup_logging
from sim.pack import PackRecording
from sim.thermal import AMBIENT_RANGE_C

log = logging.getLogger("bms_node.sim")
SAMPLE_PERIOD_S = 0.1
PARK_S = 600.0  # default --park-s for simulated profiles (s)
MAX_CELLS = 200  # the DBC's cell signals (tools/pack-dbc)


def load_samples(profile: str, soc0: float | None, seed: int, noise: bool,
                 park_s: float | None = None) -> Recording:
    """The samples to play: a profile name for :mod:`sim.profiles` or a CSV path.

    :param park_s: 0 A after a simulated profile (s); default :data:`PARK_S`, none for a
        recording (its voltage cannot be extended).
    :raises RecordingError: a bad CSV, or ``park_s`` > 0 with a recording.
    """
    from sim import profiles, scenario

    path = Path(profile)
    simulated_park_s = PARK_S if park_s is None else park_s
    if not is_csv(path):
        return scenario.make_recording(profile, soc0=soc0, seed=seed, noise=noise,
                                       park_s=simulated_park_s)
    try:
        with open_text(path) as fh:
            header = [h.strip() for h in next(csv.reader(fh))]
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except StopIteration:
        raise RecordingError(f"{path}: empty file (no header row)") from None
    except (OSError, EOFError, UnicodeDecodeError, csv.Error) as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    if "voltage_v" in header:
        if park_s:
            raise RecordingError(f"{path}: a recording (it has voltage_v) is sent as it is: "
                                 f"--park-s {park_s:g} needs a profile name or a "
                                 "time_s,current_a file")
        rec = read_csv(path)
    else:
        rec = read_csv(path, columns={"voltage_v": "current_a"},  # voltage unused
                       limits={"voltage_v": LIMITS["current_a"]})
        prof = profiles.park(profiles.Profile(rec.time_s - rec.time_s[0], rec.current_a,
                                              np.full(len(rec), path.stem, dtype=object)),
                             simulated_park_s)
        rec = scenario.make_recording(prof, soc0=soc0, seed=seed, noise=noise)
    if len(rec) > 1:
        dt = np.diff(rec.time_s)
        bad = np.flatnonzero(np.abs(dt - SAMPLE_PERIOD_S) > 1e-3)
        if bad.size:
            raise RecordingError(f"{path}: row {bad[0] + 3}: time step {dt[bad[0]]:.4f} s, "
                                 f"expected {SAMPLE_PERIOD_S} s (10 Hz)")
    return rec


class PackNode:
    """Sends a recording's samples on absolute monotonic deadlines.

    :param time_scale: run this many times faster than real time.
    :param on_idle: called after each sample's frames are sent, while the next deadline is
        ahead (``bms-sim`` runs its :class:`IdleCollector` there).
    """

    def __init__(self, bus: can.BusABC, codec: BmsCodec, rec: Recording,
                 time_scale: float = 1.0, on_idle: Callable[[], object] | None = None) -> None:
        self.bus = bus
        self.codec = codec
        self.rec = rec
        self.period_s = SAMPLE_PERIOD_S / time_scale
        self.stopped = threading.Event()
        self.sent = 0
        self.max_late_s = 0.0
        self.on_idle = on_idle
        #: applied to each frame before it is sent (``--key-file``: SecOC, sim.secoc)
        self.secure: Callable[[can.Message], can.Message] | None = None

    def frames(self, k: int) -> list[can.Message]:
        """The frames of sample ``k``: measurement, then truth if the recording has it."""
        rec, counter = self.rec, k % 15
        out = [self.codec.encode_measurement(
            Measurement(counter, float(rec.current_a[k]), float(rec.voltage_v[k])))]
        if rec.soc_true is not None:
            up = float(rec.up_true_v[k]) if rec.up_true_v is not None else 0.0
            out.append(self.codec.encode_truth(Truth(counter, float(rec.soc_true[k]), up)))
        return out

    def play(self, samples: int | None = None) -> int:
        """Send samples until the end (or ``samples`` of them) or :meth:`stop`; returns the
        number sent."""
        n = len(self.rec) if samples is None else min(samples, len(self.rec))
        t0 = time.monotonic()
        for k in range(n):
            deadline = t0 + k * self.period_s
            wait = deadline - time.monotonic()
            if wait > 0 and self.stopped.wait(wait):
                break
            if self.stopped.is_set():
                break
            self.max_late_s = max(self.max_late_s, time.monotonic() - deadline)
            for frame in self.frames(k):
                send(self.bus, frame if self.secure is None else self.secure(frame),
                     timeout_s=1.0)
            self.sent = k + 1
            if self.on_idle is not None:
                self.on_idle()
        return self.sent

    def stop(self, *_: object) -> None:
        """Stop after the current sample (signal-handler safe)."""
        self.stopped.set()


class SeriesPackNode(PackNode):
    """A pack of series cells (:mod:`sim.pack`): each sample is PACK_Measurement (pack
    current, pack voltage = the sum of the cells'), the PACK_CellVoltage frames, SIM_Truth
    (the pack's true usable SOC, :func:`bms_node.estimation.pack.pack_soc` of the true cell
    SOCs and capacities) and the SIM_CellTruth frames, all with the sample's counter."""

    def __init__(self, bus: can.BusABC, codec: PackCodec, pack: PackRecording,
                 capacity_ah: np.ndarray, time_scale: float = 1.0,
                 on_idle: Callable[[], object] | None = None) -> None:
        truth = np.array([pack_soc(row, np.zeros_like(row), capacity_ah).soc
                          for row in pack.soc_true])
        rec = Recording(pack.time_s, pack.current_a, pack.voltage_v.sum(axis=1), truth,
                        np.zeros(len(truth)), source="sim pack")
        super().__init__(bus, codec, rec, time_scale, on_idle)
        self.pack_codec = codec
        self.pack = pack

    def frames(self, k: int) -> list[can.Message]:
        """Measurement, cell voltages, pack truth, cell truths of sample ``k``."""
        counter = k % 15
        first, *truth = super().frames(k)
        return [first, *self.pack_codec.encode_cell_voltages(counter, self.pack.voltage_v[k]),
                *truth, *self.pack_codec.encode_cell_truth(counter, self.pack.soc_true[k]),
                *self.temperature_frames(k)]

    #: set with a thermal pack (``--ambient-c``): its temperature frames go out
    temperature_codec: TemperatureCodec | None = None
    sensor_fault: SensorFault | None = None

    def temperature_frames(self, k: int) -> list[can.Message]:
        """PACK_Temperature, PACK_CellTemperature and SIM_ThermalTruth of sample ``k`` (none
        without temperatures); a :attr:`sensor_fault` applied to the measured ones."""
        codec, pack = self.temperature_codec, self.pack
        if codec is None or pack.temperature_c is None or pack.temperature_true_c is None:
            return []
        counter = k % 15
        readings = pack.temperature_c[k].copy()
        fault = self.sensor_fault
        active = fault is not None and float(pack.time_s[k]) >= fault.from_s
        if active and fault is not None and fault.kind == "open":
            readings[fault.cell] = OPEN_SENSOR_C
        cells = codec.encode_cell_temperatures(counter, readings)
        if active and fault is not None and fault.kind == "stop":
            del cells[fault.cell // TEMPERATURE_CELLS]
        ambient = pack.ambient_c if pack.ambient_c is not None else float("nan")
        return [codec.encode_pack_temperature(counter, readings_c=readings, ambient_c=ambient),
                *cells, *codec.encode_thermal_truth(counter, pack.temperature_true_c[k])]


OPEN_SENSOR_C = -40.0  # what an open (disconnected) NTC reads: the bus signal's minimum
SENSOR_FAULTS = ("open", "stop")


@dataclass(frozen=True)
class SensorFault:
    """One cell's temperature sensor broken from profile time ``from_s`` (s): ``open``
    reads :data:`OPEN_SENSOR_C`, ``stop``: its PACK_CellTemperature frame (its group of
    four cells) is no longer sent. ``cell`` 0-based."""

    cell: int
    kind: str
    from_s: float


def parse_sensor_fault(text: str, cells: int) -> SensorFault:
    """``N:KIND:S`` (cell N from 1, KIND open or stop, from S seconds of profile time).

    :raises ValueError: naming the part that is wrong."""
    parts = text.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        cell, kind, from_s = int(parts[0]) - 1, parts[1], float(parts[2])
    except ValueError:
        raise ValueError(f"--sensor-fault {text!r}: expected N:KIND:S, e.g. 5:open:30") from None
    if not 0 <= cell < cells:
        raise ValueError(f"--sensor-fault {text!r}: cell must be in 1..{cells}")
    if kind not in SENSOR_FAULTS:
        raise ValueError(f"--sensor-fault {text!r}: KIND must be one of {', '.join(SENSOR_FAULTS)}")
    if not (math.isfinite(from_s) and from_s >= 0):
        raise ValueError(f"--sensor-fault {text!r}: S must be finite and >= 0")
    return SensorFault(cell, kind, from_s)


def build_parser() -> argparse.ArgumentParser:
    """Command-line parser of ``bms-sim``."""
    p = argparse.ArgumentParser(
        prog="bms-sim", description="The simulated pack node: plays a profile through the "
        "simulated cell onto a CAN bus, one PACK_Measurement and one SIM_Truth frame per "
        "0.1 s sample.")
    p.add_argument("--interface", default="socketcan", help="python-can interface")
    p.add_argument("--channel", default="vcan0", help="bus channel")
    p.add_argument("--profile", default="udds",
                   help="profile name (udds, validation, us06, hwfet, ...) or a CSV file")
    p.add_argument("--soc0", type=float, help="true start SOC (default: the profile's own)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    p.add_argument("--no-noise", action="store_true", help="send exact current and voltage")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="play N times faster than real time (the samples' time base is "
                   "unchanged: 0.1 s per counter step)")
    p.add_argument("--duration", type=float,
                   help="stop after this much profile time (s); default the whole profile")
    p.add_argument("--park-s", type=float, metavar="S",
                   help=f"after the profile, S at 0 A: parked, the BMS awake (default "
                   f"{PARK_S:g} for a profile name or a current CSV; 0 stops at its end)")
    p.add_argument("--dbc", type=Path, help="DBC file (default: the shipped dbc/bms.dbc)")
    p.add_argument("--cells", type=int,
                   help="a pack of N series cells (sim.pack: seeded spread of capacity +-3 %%, "
                   "resistance +-10 %%, start SOC +-3 points): cell voltage frames too")
    p.add_argument("--weak-cell", type=int, metavar="N",
                   help="with --cells: cell N (1-based) has 85 %% capacity, 130 %% resistance")
    p.add_argument("--ambient-c", type=float, metavar="T",
                   help="with --cells: ambient air temperature (degC, "
                   f"{AMBIENT_RANGE_C[0]:g}..{AMBIENT_RANGE_C[1]:g}); the cells self-heat "
                   "(sim.thermal: Arrhenius resistances, seeded +-2 K local air per cell) "
                   "and temperature frames are sent (default: isothermal 25 degC, none sent)")
    p.add_argument("--sensor-fault", metavar="N:KIND:S",
                   help="with --ambient-c: from S s of profile time cell N's temperature "
                   "sensor reads -40 degC (KIND open) or its PACK_CellTemperature frame stops "
                   "(KIND stop)")
    p.add_argument("--key-file", type=Path,
                   help="send PACK_Measurement and PACK_CellVoltage SecOC-secured (CAN FD, "
                   "AES-CMAC with the file's first key; docs/guide/security.md)")
    p.add_argument("--freshness-file", type=Path,
                   help="with --key-file: the sender's freshness counters (kept across runs)")
    p.add_argument("--version", action="version", version=f"bms-sim {__version__}")
    return p


def load_pack(args: argparse.Namespace) -> tuple[PackRecording, np.ndarray]:
    """The pack ``--cells`` asks for, and its cells' true capacities (A·h).

    :raises ValueError: a bad cell count, weak cell or profile (a CSV is one cell's).
    """
    from sim import pack as sim_pack
    from sim import profiles
    from sim.cell import load_params

    if not 1 <= args.cells <= MAX_CELLS:
        raise ValueError(f"--cells must be in 1..{MAX_CELLS}, got {args.cells}")
    if is_csv(Path(args.profile)):
        raise ValueError("--cells plays a profile name (udds, validation, ...), not a CSV")
    weak = None if args.weak_cell is None else args.weak_cell - 1
    if weak is not None and not 0 <= weak < args.cells:
        raise ValueError(f"--weak-cell must be in 1..{args.cells}, got {args.weak_cell}")
    soc0 = args.soc0 if args.soc0 is not None else profiles.DEFAULT_SOC0.get(args.profile, 0.1)
    cells = sim_pack.draw_cells(args.cells, soc0, args.seed,
                                sim_pack.PackSpread(weak_cell=weak))
    samples = None if args.duration is None else max(1, round(args.duration / SAMPLE_PERIOD_S))
    profile = profiles.build(args.profile,
                             park_s=PARK_S if args.park_s is None else args.park_s)
    ambient_c = args.ambient_c
    if ambient_c is not None and not AMBIENT_RANGE_C[0] <= ambient_c <= AMBIENT_RANGE_C[1]:
        raise ValueError(f"--ambient-c must be in {AMBIENT_RANGE_C[0]:g}.."
                         f"{AMBIENT_RANGE_C[1]:g} degC, got {ambient_c}")
    pack = sim_pack.simulate_pack(profile, cells, args.seed, not args.no_noise,
                                  samples=samples, ambient_c=ambient_c)
    return pack, load_params().capacity_ah * cells.capacity_factor


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``bms-sim``."""
    args = build_parser().parse_args(argv)
    setup_logging("info")
    if not args.time_scale > 0:
        log.error("--time-scale must be > 0, got %s", args.time_scale)
        return 2
    if args.weak_cell is not None and args.cells is None:
        log.error("--weak-cell needs --cells")
        return 2
    if args.ambient_c is not None and args.cells is None:
        log.error("--ambient-c needs --cells (a single cell: --cells 1)")
        return 2
    if args.sensor_fault is not None and args.ambient_c is None:
        log.error("--sensor-fault needs --ambient-c")
        return 2
    if args.park_s is not None and not (math.isfinite(args.park_s) and args.park_s >= 0):
        log.error("--park-s must be finite and >= 0, got %s", args.park_s)
        return 2
    fault = None
    try:
        if args.sensor_fault is not None:
            fault = parse_sensor_fault(args.sensor_fault, args.cells)
        if args.cells is not None:
            pack, capacity_ah = load_pack(args)
        else:
            rec = load_samples(args.profile, args.soc0, args.seed, not args.no_noise,
                               args.park_s)
        codec = BmsCodec(args.dbc) if args.cells is None else PackCodec(args.cells, args.dbc)
        temperature_codec = (TemperatureCodec(args.cells, args.dbc)
                             if args.ambient_c is not None else None)
    except (RecordingError, ValueError) as exc:  # DbcError is a ValueError
        log.error("%s", exc)
        return 2
    if (args.key_file is None) != (args.freshness_file is None):
        log.error("--key-file and --freshness-file go together")
        return 2
    secured = None
    if args.key_file is not None:
        from sim.secoc import SecuredSender

        try:
            secured = SecuredSender(codec, args.key_file, args.freshness_file)
        except ValueError as exc:  # a key, freshness or DBC file problem, naming the file
            log.error("%s", exc)
            return 78
    samples = None if args.duration is None else round(args.duration / SAMPLE_PERIOD_S)
    try:
        bus = open_bus(args.interface, args.channel, receive_ids=[],
                       **({"fd": True} if secured is not None else {}))
    except (can.CanError, OSError) as exc:
        log.error("bus %s %s: %s", args.interface, args.channel, exc)
        return 1
    collector = IdleCollector()
    if args.cells is not None:
        assert isinstance(codec, PackCodec)
        series = SeriesPackNode(bus, codec, pack, capacity_ah, args.time_scale,
                                on_idle=collector.collect)
        series.temperature_codec, series.sensor_fault = temperature_codec, fault
        node: PackNode = series
        rec = node.rec
    else:
        node = PackNode(bus, codec, rec, args.time_scale, on_idle=collector.collect)
    if secured is not None:
        node.secure = secured.secure
    signal.signal(signal.SIGINT, node.stop)
    signal.signal(signal.SIGTERM, node.stop)
    log.info("playing %s: %d samples (%.1f s) at %gx on %s %s", args.profile,
             len(rec) if samples is None else min(samples, len(rec)),
             len(rec) * SAMPLE_PERIOD_S, args.time_scale, args.interface, args.channel)
    collector.start()
    try:
        sent = node.play(samples)
    except can.CanError as exc:
        log.error("send failed after %d samples: %s", node.sent, exc)
        return 1
    finally:
        collector.close()
        bus.shutdown()
        if secured is not None:
            secured.close()
    log.info("%s after %d samples; latest send %.1f ms behind schedule",
             "stopped" if node.stopped.is_set() else "done", sent, 1e3 * node.max_late_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
