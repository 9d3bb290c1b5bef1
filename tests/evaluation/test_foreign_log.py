"""A foreign pack's .blf and .asc logs (the vehicle's own DBC) evaluate with a signal map
exactly as the native recording of the same drive (issue 12, done-when).

The foreign bus: a 29-bit measurement ID, other names, big-endian pack voltage of 4 series
cells (1 mV), discharge-positive pack current of 2 parallel cells in integer mA (as shunt
sensors send it), no E2E, a second message on the bus, and bursty timestamps (a logger
writing 5 frames at a time, every 0.5 s, half the bursts at one identical instant). At
these resolutions the per-cell values are the native ones exactly (4 × and 2 × a 1 mV /
1 mA value), so the traces agree to float rounding: quantisation is not a small error
here, a ±1 mA change of every current sample moves ekf-dpr's SOC on this drive by up to
2.2 points (measured), so a coarser foreign current would be compared with itself.
"""

from __future__ import annotations

import csv
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bms_node.cli import main
from sim.scenario import make_recording

SERIES, PARALLEL = 4, 2
MEAS_ID = 0x18FF50E5  # 29-bit
FOREIGN_DBC = f"""VERSION ""

NS_ :
	BA_DEF_
	BA_
	BA_DEF_DEF_

BS_:

BU_: BATT VCU

BO_ {MEAS_ID | 0x80000000} BATT_PackStatus: 8 BATT
 SG_ PackCurrent : 0|32@1- (1,0) [-2147483648|2147483647] "mA" VCU
 SG_ PackVoltage : 39|16@0+ (0.001,0) [0|65.535] "V" VCU
 SG_ PackTemp : 48|8@1- (1,-40) [-40|87] "degC" VCU

BO_ 930 BATT_Cells: 8 BATT
 SG_ MaxCellVoltage : 0|16@1+ (0.001,0) [0|65.535] "V" VCU
 SG_ MinCellVoltage : 16|16@1+ (0.001,0) [0|65.535] "V" VCU

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ {MEAS_ID | 0x80000000} 100;
BA_ "GenMsgCycleTime" BO_ 930 1000;
"""
SIGNAL_MAP = """message: BATT_PackStatus
current: PackCurrent
current_sign: discharge-positive
pack_voltage: PackVoltage
series: 4
parallel: 2
e2e: false
"""
PROFILE, SOC0, SEED = "udds", 0.9, 3
START = 1_765_000_000.0  # absolute log time of the first sample (s)


def bursty_stamp(k: int) -> float:
    """Logged time of sample k (taken at START + 0.1 k): written 5 at a time at the end of
    each 0.5 s; odd bursts 1 µs apart, even ones all at one instant."""
    burst = k // 5
    return START + 0.5 * (burst + 1) + (1e-6 * (k % 5) if burst % 2 else 0.0)


def foreign_frames(db: cantools.database.Database) -> list[can.Message]:
    rec = make_recording(PROFILE, soc0=SOC0, seed=SEED)
    meas = db.get_message_by_name("BATT_PackStatus")
    cells = db.get_message_by_name("BATT_Cells")
    frames = []
    for k, (i, v) in enumerate(zip(rec.current_a.tolist(), rec.voltage_v.tolist(),
                                   strict=True)):
        stamp = bursty_stamp(k)
        data = meas.encode({"PackCurrent": round(-PARALLEL * i * 1000), "PackVoltage": SERIES * v,
                            "PackTemp": 25})
        frames.append(can.Message(timestamp=stamp, arbitration_id=MEAS_ID,
                                  is_extended_id=True, data=data, channel=1))
        if k % 10 == 0:
            frames.append(can.Message(
                timestamp=stamp, arbitration_id=cells.frame_id, is_extended_id=False,
                data=cells.encode({"MaxCellVoltage": v + 0.002, "MinCellVoltage": v - 0.002}),
                channel=1))
    return frames


def read_trace(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {key: np.array([float(r[key]) for r in rows])
            for key in ("time_s", "dt_s", "soc", "soc_std", "up_v", "wp")}


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("foreign")
    (tmp / "vehicle.dbc").write_text(FOREIGN_DBC)
    (tmp / "map.yaml").write_text(SIGNAL_MAP)
    frames = foreign_frames(cantools.database.load_file(str(tmp / "vehicle.dbc")))
    paths = {"dbc": tmp / "vehicle.dbc", "map": tmp / "map.yaml"}
    for suffix in (".blf", ".asc"):
        path = tmp / f"pack{suffix}"
        with can.Logger(str(path)) as writer:
            for frame in frames:
                writer.on_message_received(frame)
        paths[suffix] = path
    return paths


@pytest.fixture(scope="module")
def native_trace(tmp_path_factory) -> dict[str, np.ndarray]:
    out = tmp_path_factory.mktemp("native") / "trace.csv"
    assert main(["evaluate", "--profile", PROFILE, "--soc0-true", str(SOC0), "--seed",
                 str(SEED), "--config", "ekf-dpr", "--soc0-est", "0.5", "--json",
                 "--trace", str(out)]) == 0
    return read_trace(out)


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_foreign_log_gives_the_native_soc_trace(foreign, native_trace, suffix, tmp_path,
                                                capsys):
    out = tmp_path / "trace.csv"
    assert main(["evaluate", "--signal-map", str(foreign["map"]), "--dbc",
                 str(foreign["dbc"]), str(foreign[suffix]), "--config", "ekf-dpr",
                 "--soc0-est", "0.5", "--seed", str(SEED), "--json",
                 "--trace", str(out)]) == 0
    capsys.readouterr()
    got = read_trace(out)
    # same samples on the same time base: the bursts were sequenced one period per frame
    np.testing.assert_array_equal(got["time_s"], native_trace["time_s"])
    assert np.all(np.abs(got["dt_s"] - 0.1) < 1e-9)
    # the per-cell values are the native ones up to float rounding (division by 4 and 2)
    for key in ("soc", "soc_std", "up_v", "wp"):
        np.testing.assert_allclose(got[key], native_trace[key], rtol=0, atol=1e-9,
                                   err_msg=key)
