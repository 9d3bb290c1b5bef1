"""Temperature on vcan0 (real subprocesses: ``bms-node run`` on a 16-cell pack whose cell
file has a temperature axis, ``bms-sim --cells 16 --ambient-c 0 --sensor-fault ...``): the
daemon uses the pack's temperature frames (BMS_Temperature shows the readings, its log the
first one), and a sensor that stops sending or reads −40 °C gets its status within one
second of the fault, a substitute (the −40 °C reading never used) and the pack SOC does
not jump."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bms_node.can.pack_codec import CELL_SOC, PACK_SOC
from bms_node.can.temperature import BMS_TEMPERATURE, THERMAL_TRUTH, TemperatureCodec
from bms_node.estimation.temperature_input import MISSING, OK, RANGE, STALE
from bms_node.model import dump_cell
from bms_node.model.cell import load_cell
from bms_node.model.temperature import TemperatureAxis
from sim.thermal import ThermalParams, arrhenius

from processes import ProcessGroup, wait_for

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
CELLS = 16
FAULT_S = 30.0  # profile time of the sensor fault
DURATION_S = 45.0
DB = cantools.database.load_file(str(ROOT / "dbc" / "bms.dbc"))
IDS = {name: DB.get_message_by_name(name).frame_id
       for name in (PACK_SOC, CELL_SOC, BMS_TEMPERATURE, THERMAL_TRUTH, "PACK_Measurement")}
TCODEC = TemperatureCodec(CELLS)
SOC_LSB = {"pack": 0.01, "cell 5": 0.025}  # PackSOC, CellN_SOC resolution (%)


def axis_cell_file(tmp: Path) -> Path:
    """The shipped cell file with the simulated cell's own Arrhenius laws as its axis."""
    cell = load_cell(ROOT / "config" / "cells" / "lfp-8ah.yaml")
    t, points = ThermalParams(), np.array([-20.0, 0.0, 25.0, 45.0])
    rb = arrhenius(points, t.ohmic_activation_j_per_mol, 25.0)
    rp = arrhenius(points, t.branch_activation_j_per_mol, 25.0)
    rows = np.asarray(cell.rpc_ohm).shape[0]
    axis = TemperatureAxis(points, 25.0, rb, rp, np.ones(4), np.repeat(rp[:, None], rows, 1))
    path = tmp / "lfp-8ah-thermal.yaml"
    dump_cell(dataclasses.replace(cell, temperature=axis), path)
    return path


@dataclass
class Outputs(can.Listener):
    """BMS_PackSOC and cell 5's BMS_CellSOC (time, SOC %), BMS_Temperature (time, decoded),
    the sim's true cell temperatures and its measurements' arrival times, as they arrive."""

    pack: list[tuple[float, float]] = field(default_factory=list)
    cell5: list[tuple[float, float]] = field(default_factory=list)
    used: list[tuple[float, object]] = field(default_factory=list)
    truth: list[tuple[float, int, tuple[float, ...]]] = field(default_factory=list)
    measurements: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            if msg.arbitration_id == IDS["PACK_Measurement"]:
                self.measurements.append(msg.timestamp)
            elif msg.arbitration_id == IDS[PACK_SOC]:
                s = DB.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
                self.pack.append((msg.timestamp, float(s["PackSOC"])))
            elif msg.arbitration_id == IDS[CELL_SOC]:
                s = DB.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
                if "Cell5_SOC" in s:
                    self.cell5.append((msg.timestamp, float(s["Cell5_SOC"])))
            elif msg.arbitration_id == IDS[BMS_TEMPERATURE]:
                self.used.append((msg.timestamp, TCODEC.decode_temperature_used(msg)))
            elif msg.arbitration_id == IDS[THERMAL_TRUTH]:
                g = TCODEC.decode_thermal_truth(msg)
                self.truth.append((msg.timestamp, g.first // 4, g.values))


@dataclass
class ThermalRun:
    outputs: Outputs
    stderr: str
    sim_stderr: str


def play(tmp: Path, fault: str) -> ThermalRun:
    cfg = tmp / "pack.yaml"
    text = (ROOT / "config" / "node.yaml").read_text().replace(
        "cell: lfp-8ah ", f"cell: {axis_cell_file(tmp)} ")
    cfg.write_text(text + f"pack:\n  cells: {CELLS}\n")
    procs = ProcessGroup()
    bus = can.Bus(interface="socketcan", channel="vcan0",
                  can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in IDS.values()])
    out = Outputs()
    notifier = can.Notifier(bus, [out])
    try:
        proc = procs.spawn([str(BIN / "bms-node"), "run", "--config", str(cfg),
                            "--initial-soc", "0.6"], stderr=subprocess.PIPE)
        wait_for(lambda: out.pack, 60, "the daemon's first BMS_PackSOC", [proc])
        sim = procs.spawn([str(BIN / "bms-sim"), "--cells", str(CELLS), "--ambient-c", "0",
                           "--profile", "udds", "--soc0", "0.6", "--seed", "3",
                           "--duration", str(DURATION_S), "--sensor-fault", fault],
                          stderr=subprocess.PIPE)
        _, sim_err = sim.communicate(timeout=DURATION_S + 120)
        assert sim.returncode == 0, sim_err
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        notifier.stop()
        bus.shutdown()
        procs.close()
    return ThermalRun(out, err, sim_err)


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> ThermalRun:
    return play(tmp_path_factory.mktemp("stop"), f"5:stop:{FAULT_S:g}")


@pytest.fixture(scope="module")
def open_sensor(tmp_path_factory) -> ThermalRun:
    return play(tmp_path_factory.mktemp("open"), f"5:open:{FAULT_S:g}")


def fault_at(run: ThermalRun) -> float:
    """Wall time (kernel timestamps) the faulty sample went out: its PACK_Measurement."""
    return run.outputs.measurements[round(FAULT_S / 0.1)]


def test_the_daemon_uses_the_pack_temperatures(stopped):
    r = stopped
    assert "Traceback" not in r.stderr and "unexpected error" not in r.stderr, r.stderr
    assert "temperature input: first PACK_CellTemperature" in r.stderr, r.stderr
    t0 = fault_at(r)
    # sample 0 steps on its cell voltages before its temperature frames come: missing until
    # the first one, from then on every cycle ok until the fault
    used = [(t, u) for t, u in r.outputs.used if r.outputs.measurements[0] <= t < t0]
    first_ok = next(i for i, (_, u) in enumerate(used) if u.status == OK)
    assert all(u.status == MISSING for _, u in used[:first_ok])
    bad = [(round(t - t0, 2), u) for t, u in used[first_ok:]
           if u.status != OK or u.substituted]
    lines = [ln for ln in r.stderr.splitlines() if "temperature" in ln]
    assert not bad, (bad[:5], lines)
    before = used[first_ok:]
    assert len(before) > 0.9 * (FAULT_S / 0.1 - first_ok)  # every cycle
    # the range used is the readings': each within its sensor's ±0.5 K and the bus's 0.05 K
    # of the cell's true temperature (SIM_ThermalTruth of the sample before)
    t_last, last = before[-1]
    latest = {g: values for t, g, values in r.outputs.truth if t < t_last}
    true = np.concatenate([latest[g] for g in range(CELLS // 4)])
    print(f"BMS_Temperature before the fault: {last.min_c:.1f}..{last.max_c:.1f} degC used, "
          f"true {true.min():.2f}..{true.max():.2f} degC")
    assert abs(last.min_c - true.min()) <= 0.55 + 0.05
    assert abs(last.max_c - true.max()) <= 0.55 + 0.05
    assert true.max() - true.min() > 1.0  # the pack's spread: the readings are per cell


@pytest.mark.parametrize(("which", "status", "substituted"),
                         [("stopped", STALE, 4), ("open_sensor", RANGE, 1)])
def test_a_broken_sensor_gets_its_status_within_a_second_and_the_soc_does_not_jump(
        request, which, status, substituted):
    r: ThermalRun = request.getfixturevalue(which)
    t0 = fault_at(r)
    flagged = [t for t, u in r.outputs.used if t >= t0 and u.status == status]
    assert flagged, r.stderr
    delay = flagged[0] - t0
    after = [u for t, u in r.outputs.used if t >= flagged[0]]
    assert all(u.status == status and u.substituted == substituted for u in after)
    assert all(u.min_c > -5.0 for u in after)  # −40 °C never used
    print(f"{which}: status {status} {delay:.2f} s after the fault")
    assert delay <= 1.0
    # no jump: no step in the 5 s after the fault more than twice the largest of the 10 s
    # before (the −40 °C reading used instead jumps cell 5 by 1 % in one step, 58x its
    # steps before: tests/service/test_node_temperature.py)
    for name, soc in (("pack", r.outputs.pack), ("cell 5", r.outputs.cell5)):
        before = np.abs(np.diff([s for t, s in soc if t0 - 10.0 <= t < t0]))
        after = np.abs(np.diff([s for t, s in soc if t0 - 0.1 <= t < t0 + 5.0]))
        print(f"  {name} SOC step at most {before.max():.3f} % in the 10 s before, "
              f"{after.max():.3f} % in the 5 s after")
        assert after.max() <= 2.0 * before.max() + SOC_LSB[name]
    cells = "5" if status == RANGE else "5, 6, 7, 8"
    line = f"temperature input: cells {cells} "
    assert line in r.stderr, r.stderr
