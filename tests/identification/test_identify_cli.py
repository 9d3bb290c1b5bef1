"""`bms-node identify` on CSVs with foreign column names, made by no part of this project's
test generators (a compact protocol: 3 SOC points, ±1C/±2C pulses, one ±1C CC pair, no
low-rate run: OCV from the rests, capacity given)."""

import numpy as np
import pytest

from bms_node.model import load_cell, lookup
from bms_node.subparsers.identify import main
from sim import profiles

from protocols import cc_steps, pulse_steps


def write(path, recording, names=("Time", "I_A", "U_V")):
    table = np.column_stack([recording.time_s, recording.current_a, recording.voltage_v])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="",
               fmt=["%.1f", "%.4f", "%.6f"])


@pytest.fixture(scope="module")
def csvs(tmp_path_factory, true_cell, make_model_recording):
    c = true_cell.capacity_ah
    pulse, cc = pulse_steps(c), cc_steps(c)
    folder = tmp_path_factory.mktemp("identify")
    for name, parts in (("pulse", pulse), ("cc", cc)):
        write(folder / f"{name}.csv",
              make_model_recording(true_cell, profiles.concatenate(parts), soc0=0.9))
    return folder


def test_identify_foreign_columns(csvs, capsys, true_cell):
    out = csvs / "cell.yaml"
    code = main(["--pulse", str(csvs / "pulse.csv"), "--cc", str(csvs / "cc.csv"),
                 "--capacity-ah", "8", "--soc0", "0.9", "--column", "time_s=Time",
                 "--column", "current_a=I_A", "--column", "voltage_v=U_V", "-o", str(out),
                 "--name", "foreign", "--no-report", "--plot", str(csvs / "fits.png")])
    printed = capsys.readouterr().out
    assert code == 0, printed
    cell = load_cell(out)
    assert cell.name == "foreign" and "--column time_s=Time" in cell.source
    assert "rested points" in printed and "pulse fits" in printed
    for soc in (0.3, 0.5, 0.7):
        assert float(lookup.rb(cell, soc)) == pytest.approx(float(lookup.rb(true_cell, soc)),
                                                            rel=0.02)
        assert float(lookup.rpt(cell, soc)) == pytest.approx(
            float(lookup.rpt(true_cell, soc)), rel=0.02)
    assert (csvs / "fits.png").stat().st_size > 50_000


def test_missing_column_names_file_and_column(csvs, capsys):
    code = main(["--pulse", str(csvs / "pulse.csv"), "--cc", str(csvs / "cc.csv"),
                 "--capacity-ah", "8", "--soc0", "0.9", "-o", str(csvs / "x.yaml")])
    assert code == 2  # a malformed input file is a data error
    err = capsys.readouterr().err
    assert "pulse.csv: missing column 'time_s'" in err


def test_bad_column_option(csvs, capsys):
    code = main(["--pulse", "a.csv", "--cc", "b.csv", "--column", "volts=U", "-o", "x.yaml"])
    assert code == 2
    assert "--column 'volts=U'" in capsys.readouterr().err


def test_cc_runs_in_one_direction_only_is_an_error(csvs, tmp_path, capsys):
    lines = (csvs / "cc.csv").read_text().splitlines()
    keep = [lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[1]) <= 0]
    (tmp_path / "half.csv").write_text("\n".join(keep) + "\n")
    code = main(["--pulse", str(csvs / "pulse.csv"), "--cc", str(tmp_path / "half.csv"),
                 "--capacity-ah", "8", "--soc0", "0.9", "--column", "time_s=Time",
                 "--column", "current_a=I_A", "--column", "voltage_v=U_V",
                 "-o", str(tmp_path / "x.yaml")])
    assert code == 1
    assert "both directions" in capsys.readouterr().err


def test_offset_without_a_low_rate_run_comes_from_the_rests(csvs, tmp_path, capsys,
                                                            true_cell):
    """+0.15 A on every reading and no low-rate run: the rests' level is the offset; without
    taking it off, no rest would be found (threshold 0.01C = 80 mA)."""
    for name in ("pulse", "cc"):
        table = np.loadtxt(csvs / f"{name}.csv", delimiter=",", skiprows=1)
        table[:, 1] += 0.15
        np.savetxt(tmp_path / f"{name}.csv", table, delimiter=",", header="Time,I_A,U_V",
                   comments="", fmt=["%.1f", "%.4f", "%.6f"])
    args = ["--pulse", str(tmp_path / "pulse.csv"), "--cc", str(tmp_path / "cc.csv"),
            "--capacity-ah", "8", "--soc0", "0.9", "--column", "time_s=Time",
            "--column", "current_a=I_A", "--column", "voltage_v=U_V", "--no-report"]
    assert main([*args, "-o", str(tmp_path / "cell.yaml")]) == 0
    printed = capsys.readouterr().out
    assert "current offset +150.00 mA (the level of the tests' rests" in printed
    cell = load_cell(tmp_path / "cell.yaml")
    for soc in (0.3, 0.5, 0.7):
        assert float(lookup.rb(cell, soc)) == pytest.approx(float(lookup.rb(true_cell, soc)),
                                                            rel=0.02)
    assert main([*args, "--no-offset-correction", "-o", str(tmp_path / "x.yaml")]) == 1
    assert "current-sensor offset hides the rests" in capsys.readouterr().err


@pytest.mark.parametrize(("case", "named"), [
    ("--soc0 nan", "--soc0"), ("--capacity-ah inf", "--capacity-ah"),
    ("--relax-s nan", "--relax-s"), ("-o missing/cell.yaml", "missing"),
    ("--plot missing/fits.png", "missing"), ("-o .", "is a directory"),
    ("header-only CSV", "header only"), ("BOM, then soc_true 1.5", "soc_true"),
])
def test_bad_flags_and_data_fail_before_the_run_with_one_line(csvs, tmp_path, capsys, case,
                                                               named, monkeypatch):
    """Checked before identification starts (so a long run is never lost at the end to a
    missing output directory): one line naming the flag or file, exit 2."""
    import bms_node.subparsers.identify as cli

    def no_run(*args, **kwargs):
        raise AssertionError("identification ran")
    monkeypatch.setattr(cli, "identify", no_run)
    monkeypatch.chdir(tmp_path)
    pulse = str(csvs / "pulse.csv")
    extra = case.split()
    if case == "header-only CSV":
        (tmp_path / "h.csv").write_text("Time,I_A,U_V\n")
        pulse, extra = str(tmp_path / "h.csv"), []
    elif case.startswith("BOM"):
        (tmp_path / "b.csv").write_bytes(b"\xef\xbb\xbfTime,I_A,U_V,soc_true\n0,1,3.3,1.5\n")
        pulse, extra = str(tmp_path / "b.csv"), []
    argv = ["--pulse", pulse, "--capacity-ah", "8", "--column", "time_s=Time",
            "--column", "current_a=I_A", "--column", "voltage_v=U_V", "-o", "cell.yaml"]
    assert main([*argv, *extra]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert named in err


IDENT_DBC = """VERSION ""

BU_: BATT

BO_ 1301 BATT_Pack: 8 BATT
 SG_ PackCurrent : 0|32@1- (1,0) [-2147483648|2147483647] "mA" Vector__XXX
 SG_ PackVoltage : 32|32@1+ (0.000001,0) [0|4294.967295] "V" Vector__XXX
"""
IDENT_MAP = """dbc: pack.dbc
message: BATT_Pack
current: PackCurrent
current_sign: discharge-positive
pack_voltage: PackVoltage
series: 2
sample_period_s: 0.1
"""


def test_identify_reads_a_vehicles_can_logs(csvs, tmp_path, capsys, true_cell,
                                            make_model_recording):
    """The pulse and CC tests as .blf/.asc logs of a 2-series pack on the vehicle's own DBC
    identify the cell the CSVs identify."""
    import can
    import cantools

    (tmp_path / "pack.dbc").write_text(IDENT_DBC)
    (tmp_path / "map.yaml").write_text(IDENT_MAP)
    msg = cantools.database.load_file(str(tmp_path / "pack.dbc")).get_message_by_name(
        "BATT_Pack")
    c = true_cell.capacity_ah
    for name, parts, suffix in (("pulse", pulse_steps(c), ".blf"), ("cc", cc_steps(c), ".asc")):
        rec = make_model_recording(true_cell, profiles.concatenate(parts), soc0=0.9)
        with can.Logger(str(tmp_path / f"{name}{suffix}")) as writer:
            for t, i, v in zip(rec.time_s.tolist(), rec.current_a.tolist(),
                               rec.voltage_v.tolist(), strict=True):
                writer.on_message_received(can.Message(
                    timestamp=1e9 + t, arbitration_id=msg.frame_id, is_extended_id=False,
                    data=msg.encode({"PackCurrent": round(-1000 * i), "PackVoltage": 2 * v})))
    common = ["--capacity-ah", "8", "--soc0", "0.9", "--no-report", "--name", "x"]
    assert main(["--pulse", str(tmp_path / "pulse.blf"), "--cc", str(tmp_path / "cc.asc"),
                 "--signal-map", str(tmp_path / "map.yaml"), "-o", str(tmp_path / "log.yaml"),
                 *common]) == 0
    assert main(["--pulse", str(csvs / "pulse.csv"), "--cc", str(csvs / "cc.csv"),
                 "--column", "time_s=Time", "--column", "current_a=I_A", "--column",
                 "voltage_v=U_V", "-o", str(tmp_path / "csv.yaml"), *common]) == 0
    capsys.readouterr()
    from_log, from_csv = load_cell(tmp_path / "log.yaml"), load_cell(tmp_path / "csv.yaml")
    for soc in (0.3, 0.5, 0.7):
        for param in (lookup.rb, lookup.rpt):
            assert float(param(from_log, soc)) == pytest.approx(float(param(from_csv, soc)),
                                                                rel=1e-3)
            assert float(param(from_log, soc)) == pytest.approx(float(param(true_cell, soc)),
                                                                rel=0.02)
    assert main(["--pulse", str(tmp_path / "pulse.blf"), "--capacity-ah", "8", "--signal-map",
                 str(tmp_path / "absent.yaml"), "-o", str(tmp_path / "y.yaml")]) == 78
    assert "absent.yaml: no such file" in capsys.readouterr().err
