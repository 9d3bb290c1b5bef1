"""A 16-cell pack with one weak cell on vcan0: ``bms-sim --cells 16 --weak-cell 5`` and
``bms-node run`` with a pack configuration as real subprocesses, the bus recorded by
``candump -L`` and decoded live by ``candump | cantools decode``.

Checks: every cell's SOC frame and the pack frames decode with cantools, at one cycle per
sample; the weak cell is the reported minimum; the pack SOC tracks the simulator's true
usable pack SOC (SIM_Truth) within 2σ, and ends within 2σ and 5 points of it. (The pack
starts from knowing nothing on the plateau, 40 %, and ends 800 s later at 8 %: +4.0 % with
σ 10.0 %, measured. Before the cell file had its slow branch it ended +0.9 %: the one-RC
model's unmodelled slow polarization pulled a high start down, by the luck of its sign;
offline over seeds 1-5 the cells end +7.7 to +8.8 % with the branch, +3.8 to +4.7 %
without, σ 11-13 %.)
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bms_node.can.codec import counter_signal
from bms_node.can.pack_codec import CELL_SOC, PACK_LIMITS, PACK_SOC

from processes import ProcessGroup, wait_for

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
CELLS, WEAK, SOC0, DURATION_S, TIME_SCALE, SEED = 16, 5, 0.4, 800.0, 5.0, 3
# 5x, not 10x: in the sandbox (one UML CPU for the pack node, the daemon, two candumps and
# cantools decode, ~1500 frames/s at 10x) a loaded host once cost the daemon 612 of the 8000
# samples (fresh-clone CI on ab47772: stalls of 2-5 s, none rejected, so most likely dropped
# from its receive buffer; the same test alone passed)
SAMPLES = round(DURATION_S / 0.1)


def test_sixteen_cell_pack_with_a_weak_cell(tmp_path):
    db = cantools.database.load_file(str(ROOT / "dbc" / "bms.dbc"))
    config = tmp_path / "pack.yaml"
    config.write_text((ROOT / "config" / "node.yaml").read_text()
                      + f"pack:\n  cells: {CELLS}\n")
    log, decoded_path = tmp_path / "bus.log", tmp_path / "decoded.txt"
    procs = ProcessGroup()
    ids = ",".join(f"{db.get_message_by_name(n).frame_id:03X}:7FF"
                   for n in (PACK_SOC, PACK_LIMITS, CELL_SOC))
    watch = can.Bus(interface="socketcan", channel="vcan0", can_filters=[
        {"can_id": db.get_message_by_name(PACK_SOC).frame_id, "can_mask": 0x7FF}])
    try:
        with log.open("w") as fh:
            procs.spawn(["candump", "-L", "-r", str(1 << 24), "vcan0"], stdout=fh)
        with decoded_path.open("w") as fh:
            procs.spawn(["sh", "-c", f"candump -L -n 2000 vcan0,{ids} | "
                         f"{BIN}/cantools decode {ROOT}/dbc/bms.dbc"], stdout=fh)
        time.sleep(0.3)
        daemon = procs.spawn([str(BIN / "bms-node"), "run", "--config", str(config),
                              "--seed", str(SEED)], stderr=subprocess.PIPE)
        wait_for(lambda: watch.recv(0.05) is not None, 60, "the daemon's first BMS_PackSOC",
                 [daemon])
        sim = procs.spawn([str(BIN / "bms-sim"), "--cells", str(CELLS), "--weak-cell",
                           str(WEAK), "--profile", "udds", "--soc0", str(SOC0), "--seed",
                           str(SEED), "--time-scale", str(TIME_SCALE), "--duration",
                           str(DURATION_S)], stderr=subprocess.PIPE)
        _, sim_err = sim.communicate(timeout=DURATION_S / TIME_SCALE + 120)
        assert sim.returncode == 0 and f"done after {SAMPLES} samples" in sim_err, sim_err
        time.sleep(1.0)
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=30)
        assert daemon.returncode == 0, err
    finally:
        watch.shutdown()
        procs.close()
    assert f"{CELLS} cells, 0 samples with cells missing; accepted {SAMPLES}," in err, err

    # the live decode pipeline shows every cell's SOC and the pack frames
    text = decoded_path.read_text()
    assert "BMS_PackSOC(" in text and "BMS_PackLimits(" in text
    shown = {int(n) for n in re.findall(r"Cell(\d+)_SOC: ", text)}
    assert shown == set(range(1, CELLS + 1)), sorted(shown)

    # the recorded bus: per published cycle one pack frame, one limits frame, 8 cell frames
    frames = list(can.CanutilsLogReader(log))
    by_name: dict[str, list] = {}
    for f in frames:
        try:
            name = db.get_message_by_frame_id(f.arbitration_id).name
        except KeyError:
            continue
        by_name.setdefault(name, []).append(f)
    cycles = len(by_name[PACK_SOC])
    assert cycles >= SAMPLES
    assert len(by_name[CELL_SOC]) == CELLS // 2 * cycles == len(by_name[PACK_LIMITS]) * 8

    # pack SOC against the simulator's true pack SOC, cycle by cycle (the last truth sent
    # before each pack frame)
    truth_t, truth = [], []
    for f in by_name["SIM_Truth"]:
        truth_t.append(f.timestamp)
        truth.append(db.decode_message(f.arbitration_id, f.data)["SOC_True"])
    pack = [(f.timestamp, db.decode_message(f.arbitration_id, f.data, decode_choices=False))
            for f in by_name[PACK_SOC]]
    first = truth_t[0]
    rows = [(p["PackSOC"], p["PackSOC_Std"], truth[np.searchsorted(truth_t, t) - 1])
            for t, p in pack if t > first + 1.0 and np.searchsorted(truth_t, t) > 0]
    est, std, true = (np.array(c) for c in zip(*rows, strict=True))
    error = est - true
    within = np.mean(np.abs(error) <= 2.0 * std + 0.05)
    print(f"\npack SOC vs truth over {len(rows)} cycles: |e| <= 2σ on {100 * within:.1f} %, "
          f"end {est[-1]:.2f} % ± {std[-1]:.2f} (true {true[-1]:.2f} %)")
    assert within >= 0.95
    assert abs(error[-1]) <= min(2.0 * std[-1], 5.0)
    last = db.decode_message(by_name[PACK_LIMITS][-1].arbitration_id,
                             by_name[PACK_LIMITS][-1].data)
    assert last["MinCell"] == WEAK, last
    counters = [int(db.decode_message(f.arbitration_id, f.data)[counter_signal(CELL_SOC)])
                for f in by_name[CELL_SOC][:16]]
    assert counters[:8] == [counters[0]] * 8 and counters[8] == (counters[0] + 1) % 15
