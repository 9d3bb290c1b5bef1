"""The drive fit recovers the parameters of data made by the project's own DPR model, on
irregular sampling (1 s ± 1 %, a 300 s rest logged as two samples); identify from one OCV
branch and a drive recovers the OCV midline and the hysteresis half-gap."""

import dataclasses
import gzip

import numpy as np
import pytest

from bms_node.identification import drive as drive_mod
from bms_node.identification import hysteresis
from bms_node.identification import ocv as ocv_mod
from bms_node.identification.pipeline import Options, identify
from bms_node.model import (
    coulomb_count,
    load_cell,
    lookup,
    simulate_voltage_given_soc,
    wp_series,
)
from bms_node.recording import Recording, write_csv
from bms_node.subparsers.identify import main
from sim import profiles

HALF_GAP_V = 0.02


def drive_profile(capacity_ah: float, soc0: float = 0.9, soc1: float = 0.2, seed: int = 5,
                  cruise_s: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """DST-like steps (4-30 s, -2C … +1C, mostly discharge) sampled every 1 s ± 1 %,
    from ``soc0`` down to ``soc1``, with a 300 s rest in the middle logged as two samples
    (and after it ``cruise_s`` at -0.5C, if any)."""
    rng = np.random.default_rng(seed)
    levels = np.array([-2.0, -1.0, -0.5, 0.0, 0.25, 0.5, 1.0]) * capacity_ah
    chance = np.array([0.15, 0.3, 0.25, 0.1, 0.1, 0.05, 0.05])
    steps, moved = [], 0.0
    while moved < (soc0 - soc1) * capacity_ah * 3600:
        current, seconds = rng.choice(levels, p=chance), int(rng.integers(4, 31))
        steps.append(np.full(seconds, current))
        moved -= current * seconds
        if cruise_s and moved > 0.5 * (soc0 - soc1) * capacity_ah * 3600:
            steps.append(np.full(cruise_s, -0.5 * capacity_ah))
            moved += 0.5 * capacity_ah * cruise_s
            cruise_s = 0
    current = np.concatenate(steps)
    half = len(current) // 2
    time = np.cumsum(rng.uniform(0.99, 1.01, len(current)))
    time[half:] += 300.0  # the rest: the sample before and the one after it, 300 s apart
    current[half - 1:half + 1] = 0.0
    return time - time[0], current


def model_drive(cell, soc0: float = 0.9, seed: int = 5, half_gap_v: float = 0.0,
                cruise_s: int = 0) -> Recording:
    time, current = drive_profile(cell.capacity_ah, soc0, seed=seed, cruise_s=cruise_s)
    soc = coulomb_count(cell, time, current, soc0)
    v = simulate_voltage_given_soc(cell, time, current, soc, "dpr").voltage_v
    side = hysteresis.side(time, current, cell.capacity_ah)
    noise = np.random.default_rng(seed + 1).normal(0.0, 5e-4, len(time))
    return Recording(time, current, v + side * half_gap_v + noise, soc, source="drive.csv")


def test_drive_fit_recovers_the_dpr_models_tables(true_cell):
    """Start 30-50 % off; Rb, Rp,t, Cp come back within 3 % over SOC 0.25-0.85 (the wp law
    and Rp,c are the truth's: they are not fitted here)."""
    rec = model_drive(true_cell)
    data = [drive_mod.DriveData(rec.time_s, rec.current_a, rec.voltage_v, rec.soc_true,
                                np.zeros(len(rec)), wp_series(true_cell, rec.time_s,
                                                              rec.current_a), rec.source)]
    assert data[0].wp.max() > 0.2  # the law's wp moves: Rp,c is part of the model here
    start = dataclasses.replace(true_cell, rb_ohm=1.3 * true_cell.rb_ohm,
                                rpt_ohm=0.7 * true_cell.rpt_ohm, cp_f=1.5 * true_cell.cp_f)
    curve = ocv_mod.OcvCurve(lookup.ocv(true_cell, ocv_mod.FINE_SOC), "truth")
    fit = drive_mod.fit_drive(start, ocv_mod.OcvModel({}, curve), data, False)
    print(f"\ndrive fit: RMS {fit.rmse_v * 1e3:.3f} mV, {fit.iterations} iterations, "
          f"frozen {fit.frozen}")
    assert fit.rmse_v < 1e-3
    inner = (fit.knots >= 0.25) & (fit.knots <= 0.85)
    assert inner.sum() >= 5
    for name, got in (("rb", fit.rb_ohm), ("rpt", fit.rpt_ohm), ("cp", fit.cp_f)):
        want = getattr(lookup, name)(true_cell, fit.knots)
        np.testing.assert_allclose(got[inner], want[inner], rtol=0.03, err_msg=name)


@pytest.fixture(scope="module")
def one_branch_cell(true_cell):
    """The truth with Rp,c = Rp,t (no constant-current runs here, so identify's Rp,c
    falls back to Rp,t: the data then hold nothing the fit cannot see) and a 20 mV
    half-gap: a C/20 charge branch above the midline, a drive on the discharge side."""
    return dataclasses.replace(true_cell, rpc_ohm=np.tile(true_cell.rpt_ohm, (6, 1)))


def charge_branch(cell, half_gap_v: float) -> Recording:
    p = profiles.concatenate([profiles.rest(600),
                              profiles.constant(0.05 * cell.capacity_ah, 20 * 3600, "c"),
                              profiles.rest(600)])
    t, i = p.time_s[::50], p.current_a[::50]  # 5 s samples
    soc = coulomb_count(cell, t, i, 0.0)
    v = simulate_voltage_given_soc(cell, t, i, soc, "thevenin").voltage_v
    return Recording(t, i, v + half_gap_v, soc, source="ocv_charge.csv")


def test_one_branch_and_a_drive_give_midline_and_half_gap(one_branch_cell):
    cell = one_branch_cell
    result = identify([], [], [charge_branch(cell, HALF_GAP_V)], Options(),
                      drive_recs=[model_drive(cell, half_gap_v=HALF_GAP_V)])
    got = result.cell
    assert result.capacity_ah == pytest.approx(cell.capacity_ah, rel=2e-3)
    assert float(got.ocv_hysteresis_v) == pytest.approx(HALF_GAP_V, abs=1.5e-3)
    assert "fitted to the drive" in result.half_gap_how
    inner = (got.soc_axis >= 0.2) & (got.soc_axis <= 0.9)
    np.testing.assert_allclose(got.ocv_v[inner], lookup.ocv(cell, got.soc_axis[inner]),
                               atol=2e-3)
    for soc in (0.3, 0.5, 0.7):
        assert float(lookup.rb(got, soc)) == pytest.approx(float(lookup.rb(cell, soc)),
                                                           rel=0.03)
    assert any("= Rp,t" in note for note in result.notes)  # said, not hidden
    assert np.all(got.rpc_ohm > 0) and np.all(np.isfinite(got.rpc_ohm))


def test_cli_reads_gzip_and_writes_a_loadable_file(one_branch_cell, tmp_path, capsys):
    """The same through `bms-node identify --drive ... --ocv ...` from .csv.gz files."""
    for name, rec in (("drive", model_drive(one_branch_cell, half_gap_v=HALF_GAP_V)),
                      ("ocv", charge_branch(one_branch_cell, HALF_GAP_V))):
        write_csv(rec, tmp_path / f"{name}.csv")
        (tmp_path / f"{name}.csv.gz").write_bytes(
            gzip.compress((tmp_path / f"{name}.csv").read_bytes()))
    out = tmp_path / "cell.yaml"
    code = main(["--drive", str(tmp_path / "drive.csv.gz"), "--ocv",
                 str(tmp_path / "ocv.csv.gz"), "-o", str(out)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "drive fit" in printed and "hysteresis half-gap" in printed
    cell = load_cell(out)
    assert float(cell.ocv_hysteresis_v) == pytest.approx(HALF_GAP_V, abs=1.5e-3)


@pytest.mark.parametrize(("args", "code", "message"), [
    (["--drive", "{d}/nope.csv", "--ocv", "{d}/ocv.csv"], 2, "{d}/nope.csv: no such file"),
    (["--drive", "{d}/drive.csv", "--ocv", "{d}/rest.csv"], 1,
     "{d}/rest.csv: no low-rate OCV branch"),
    (["--drive", "{d}/drive.csv"], 1, "{d}/drive.csv: no capacity"),
    (["--drive", "{d}/drive.csv", "--capacity-ah", "8"], 1, "{d}/drive.csv: no OCV"),
    (["--ocv", "{d}/ocv.csv"], 2, "give pulse tests (--pulse) or drive recordings"),
    (["--drive", "{d}/bad.csv.gz", "--ocv", "{d}/ocv.csv"], 2, "{d}/bad.csv.gz: cannot read"),
])
def test_cli_errors_are_one_line_naming_the_file(one_branch_cell, tmp_path, capsys, args,
                                                 code, message):
    write_csv(model_drive(one_branch_cell), tmp_path / "drive.csv")
    write_csv(charge_branch(one_branch_cell, 0.0), tmp_path / "ocv.csv")
    t = np.arange(0.0, 5 * 3600.0, 5.0)
    write_csv(Recording(t, np.full(len(t), 2e-3), np.full(len(t), 3.3)), tmp_path / "rest.csv")
    (tmp_path / "bad.csv.gz").write_bytes(b"plain text, not gzip")
    got = main([*(a.format(d=tmp_path) for a in args), "-o", str(tmp_path / "x.yaml")])
    err = capsys.readouterr().err
    assert got == code
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("bms-node identify: error: ")
    assert message.format(d=tmp_path) in err, err
    assert not (tmp_path / "x.yaml").exists()


def test_cli_numerical_failure_is_one_line_too(one_branch_cell, tmp_path, capsys,
                                                monkeypatch):
    write_csv(model_drive(one_branch_cell), tmp_path / "drive.csv")
    write_csv(charge_branch(one_branch_cell, 0.0), tmp_path / "ocv.csv")

    def singular(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(drive_mod, "fit_drive", singular)
    assert main(["--drive", str(tmp_path / "drive.csv"), "--ocv", str(tmp_path / "ocv.csv"),
                 "-o", str(tmp_path / "x.yaml")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"{tmp_path / 'drive.csv'}" in err and "identification failed: Singular matrix" in err


def test_law_scales_recover_rpc_and_the_rise_rate_where_wp_moves(true_cell):
    """The truth's drive with a 20 min -0.5C cruise (wp rises there), a cell file with
    Rp,c 1/1.3 and the wp rise rate 1/2 of the truth's (all else right): the drive gives
    the factors back; with no current, neither is identifiable."""
    rec = model_drive(true_cell, cruise_s=1200)
    law = dataclasses.replace(true_cell.wp_law,
                              rise_poly=tuple(0.5 * c for c in true_cell.wp_law.rise_poly))
    start = dataclasses.replace(true_cell, rpc_ohm=true_cell.rpc_ohm / 1.3, wp_law=law)
    data = [drive_mod.DriveData(rec.time_s, rec.current_a, rec.voltage_v, rec.soc_true,
                                np.zeros(len(rec)), wp_series(start, rec.time_s,
                                                              rec.current_a), rec.source)]
    rpc, rise = drive_mod.fit_law_scales(start, data)
    assert rpc == pytest.approx(1.3, rel=0.05) and rise == pytest.approx(2.0, rel=0.1)
    flat = dataclasses.replace(data[0], current_a=np.zeros(len(rec)),
                               voltage_v=lookup.ocv(true_cell, rec.soc_true))
    assert drive_mod.fit_law_scales(start, [flat]) == (None, None)
