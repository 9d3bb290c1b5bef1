"""``bms-node identify``: cell parameters from test recordings (CSV or CAN logs) → a cell
YAML file."""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from bms_node.can.codec import DbcError
from bms_node.can.signal_map import SignalMap, SignalMapError, load_signal_map
from bms_node.cli import add_can_log_arguments, output_problem
from bms_node.evaluation.inputs import is_python_can_csv, load_recording
from bms_node.identification import thermal
from bms_node.identification.pipeline import Options, identify
from bms_node.identification.report import format_report
from bms_node.identification.segments import IdentificationError
from bms_node.model import CellFileError, dump_cell
from bms_node.model.temperature import AXIS_RANGE_C
from bms_node.recording import Recording, RecordingError, is_csv, read_csv

COLUMN_KEYS = ("time_s", "current_a", "voltage_v", "soc_true", "segment")


def _columns(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        ours, sep, theirs = pair.partition("=")
        if not sep or ours not in COLUMN_KEYS or not theirs:
            raise argparse.ArgumentTypeError(
                f"--column {pair!r}: expected OURS=THEIRS with OURS one of "
                f"{', '.join(COLUMN_KEYS)}")
        out[ours] = theirs
    return out


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``identify``."""
    p = subparsers.add_parser(
        "identify", help="identify DPR cell parameters from test CSVs",
        description="Fit Rb, Rp,t, Cp (pulses and/or drive recordings), Rp,c "
        "(constant-current runs, Eq. 3), OCV and hysteresis half-gap (low-rate branches) and "
        "the wp rise law (Eq. 6) from test recordings; write a cell YAML and print the fit "
        "quality. CSV (or .csv.gz) columns: time_s, current_a (charge > 0), "
        "voltage_v[, soc_true]; other names via --column. Or CAN logs in any format "
        "python-can reads (.blf, .asc, .trc, .log, ...), decoded with dbc/bms.dbc or "
        "--signal-map and the vehicle's DBC (as in bms-node evaluate). Exit status 2 on bad "
        "input or flags, 78 on a bad signal map or DBC, 1 if the identification fails.")
    p.add_argument("--pulse", nargs="+", default=[], metavar="CSV",
                   help="pulse-test recordings (30 s pulses between rests); optional with "
                        "--drive")
    p.add_argument("--drive", nargs="+", default=[], metavar="CSV",
                   help="dynamic recordings (e.g. DST, UDDS): Rb, Rp,t, Cp (and with one OCV "
                        "branch the hysteresis half-gap) fitted by least squares on the "
                        "open-loop voltage")
    p.add_argument("--cc", nargs="+", default=[], metavar="CSV",
                   help="constant-current runs, both directions (a CC-CV charge's taper is "
                        "left out); optional with --drive")
    p.add_argument("--ocv", nargs="+", default=[], metavar="CSV",
                   help="low-rate OCV branches, one file or several: a full discharge and/or "
                        "a full charge (one branch only: the other side from the drive or "
                        "the pulse rests; no branch: the OCV comes from long rests in the "
                        "pulse tests and --capacity-ah is needed)")
    p.add_argument("--check", nargs="*", default=[], metavar="CSV",
                   help="extra recordings (e.g. a drive profile) to report the open-loop "
                        "DPR and Thevenin voltage error on")
    p.add_argument("-o", "--output", required=True, help="cell YAML file to write")
    p.add_argument("--name", default="identified-cell", help="cell name in the file")
    p.add_argument("--capacity-ah", type=float, help="capacity (default: from --ocv)")
    p.add_argument("--soc0", type=float,
                   help="SOC at the start of every recording, for ampere-hour counting "
                        "(default: each file's soc_true column)")
    p.add_argument("--column", action="append", default=[], metavar="OURS=THEIRS",
                   help="column name mapping, e.g. --column current_a=I_A (repeatable)")
    add_can_log_arguments(p)
    p.add_argument("--temperature-c", type=float, metavar="T",
                   help="cell temperature (°C) of every recording without a temperature_c "
                        "column; tests at two or more temperatures (the column's median per "
                        "file) give one cell file with a temperature axis")
    p.add_argument("--soc-step", type=float, default=0.025,
                   help="spacing of the cell file's SOC axis (default 0.025)")
    p.add_argument("--relax-s", type=float, default=Options.relax_s,
                   help="seconds of rest after each pulse included in its fit, at most up to "
                        "the next current change (default 300)")
    p.add_argument("--settle-s", type=float, default=Options.settle_s,
                   help="seconds at the start of each constant-current run left out of "
                        "Eq. 3 (default 900)")
    p.add_argument("--no-offset-correction", action="store_true",
                   help="do not subtract the current offset found in the low-rate run")
    p.add_argument("--no-report", action="store_true",
                   help="skip the open-loop errors on the pulse and CC tests (slow)")
    p.add_argument("--note", default="",
                   help="comment lines for the top of the YAML file (not copied into "
                        "'source', which holds the rest of the command)")
    p.add_argument("--plot", metavar="PNG", help="also save a figure of the fits")
    p.set_defaults(func=run, argv=None)


def run(args: argparse.Namespace) -> int:
    """Read the CSVs, identify, write the YAML, print the report."""
    try:
        columns = _columns(args.column)
    except argparse.ArgumentTypeError as exc:
        return _fail(str(exc), 2)
    if not 0 < args.soc_step <= 0.5:
        return _fail(f"--soc-step {args.soc_step} must be in (0, 0.5]", 2)
    n = round(1.0 / args.soc_step)
    if abs(n * args.soc_step - 1.0) > 1e-9:
        return _fail(f"--soc-step {args.soc_step} must divide 1", 2)
    if not args.pulse and not args.drive:
        return _fail("give pulse tests (--pulse) or drive recordings (--drive), or both", 2)
    for flag, value, lo, hi in (("--soc0", args.soc0, 0.0, 1.0),
                                ("--capacity-ah", args.capacity_ah, 1e-6, 1e6),
                                ("--relax-s", args.relax_s, 0.0, 1e6),
                                ("--settle-s", args.settle_s, 0.0, 1e6),
                                ("--temperature-c", args.temperature_c, *AXIS_RANGE_C)):
        if value is not None and not lo <= value <= hi:  # also NaN and infinities
            return _fail(f"{flag} {value} must be in [{lo:g}, {hi:g}]", 2)
    for flag, out in (("-o", args.output), ("--plot", args.plot)):
        if out is not None and (problem := output_problem(out)) is not None:
            return _fail(f"{flag} {problem}", 2)
    argv = list(sys.argv[2:] if args.argv is None else args.argv)
    if "--note" in argv:  # the note is comment text, not part of how the file was made
        k = argv.index("--note")
        del argv[k:k + 2]
    command = "bms-node identify " + shlex.join(argv)
    options = Options(
        name=args.name, source=command, capacity_ah=args.capacity_ah, soc0=args.soc0,
        soc_axis=np.round(np.linspace(0.0, 1.0, n + 1), 9), relax_s=args.relax_s,
        settle_s=args.settle_s, correct_offset=not args.no_offset_correction)
    header = args.note + ("\n" if args.note else "") + (
        "Written by `bms-node identify` (bms_node/identification); the command is in "
        "'source'.")
    try:
        smap = load_signal_map(args.signal_map) if args.signal_map is not None else None
        load = [[_read(Path(f), columns, args.dbc, smap) for f in files]
                for files in (args.pulse, args.cc, args.ocv, args.check, args.drive)]
    except (SignalMapError, DbcError) as exc:
        return _fail(str(exc), 78)
    except RecordingError as exc:  # an input file is unreadable or malformed: data error
        return _fail(str(exc), 2)
    if args.temperature_c is not None:
        load = [[with_temperature(r, args.temperature_c) for r in recs] for recs in load]
    try:
        grouped = thermal.groups({"pulse": load[0], "cc": load[1], "drive": load[4]})
        if len(grouped) >= 2:
            over = thermal.identify_over_temperature(grouped, load[2], options)
            dump_cell(over.cell, args.output, header)
            print(thermal.format_thermal_report(over))
            if load[3]:
                print("note: --check recordings are not scored in an identification over "
                      "temperature (evaluate them with the written file)")
            print(f"wrote {args.output}")
            return 0
        result = identify(load[0], load[1], load[2], options, check_recs=load[3],
                          report=not args.no_report, drive_recs=load[4])
        dump_cell(result.cell, args.output, header)
    except RecordingError as exc:  # an input file is unreadable or malformed: data error
        return _fail(str(exc), 2)
    except (IdentificationError, CellFileError) as exc:
        return _fail(str(exc), 1)
    except OSError as exc:
        return _fail(f"{args.output}: cannot write: {exc.strerror}", 1)
    except Exception as exc:  # numerics that gave up, or a bug: still one line, no trace
        files = " ".join((*args.pulse, *args.drive, *args.cc, *args.ocv))
        what = "" if isinstance(exc, ValueError | ArithmeticError) else f"{type(exc).__name__}: "
        return _fail(f"{files}: identification failed: {what}{exc}", 1)
    print(format_report(result))
    print(f"wrote {args.output}")
    if args.plot:
        from bms_node.identification.plot import plot_identification

        plot_identification(result, args.plot)
        print(f"wrote {args.plot}")
    return 0


def with_temperature(rec: Recording, temperature_c: float) -> Recording:
    """``rec`` with a constant ``temperature_c`` column (°C) if it has none."""
    if rec.temperature_c is not None:
        return rec
    return replace(rec, temperature_c=np.full(len(rec), temperature_c))


def _read(path: Path, columns: dict[str, str], dbc: Path | None,
          smap: SignalMap | None) -> Recording:
    """A recording CSV (``--column`` names) or a CAN log (``--dbc``, ``--signal-map``)."""
    if is_csv(path) and not is_python_can_csv(path):
        return read_csv(path, columns)
    return load_recording(path, dbc=dbc, signal_map=smap)


def _fail(message: str, code: int) -> int:
    """Print one line ``error: <file>: <what>`` to stderr; return ``code``."""
    print(f"bms-node identify: error: {' '.join(message.split())}", file=sys.stderr)
    return code


def main(argv: list[str]) -> int:
    """Run ``identify`` with an explicit argument list (for tests and scripts)."""
    from bms_node.cli import build_parser

    args = build_parser().parse_args(["identify", *argv])
    args.argv = argv
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
