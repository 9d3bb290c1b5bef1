"""``bms-node demo`` on vcan0: the live line, the candump log, a clean stop on Ctrl-C."""

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bms_node.io.canlog import read_log

pytestmark = pytest.mark.vcan
BIN = Path(sys.executable).parent
LINE = re.compile(r"t +([0-9.]+) s  SOC +([0-9.]+) % ±[ 0-9.]+  true +([0-9.]+) %  err +[-+0-9.]+"
                  r"  w_p [0-9.]+  (CONVERGING|TRACKING)$")


def test_demo_shows_soc_writes_candump_log_and_stops_on_ctrl_c(tmp_path):
    log = tmp_path / "demo.log"
    demo = subprocess.Popen(
        [str(BIN / "bms-node"), "demo", "--time-scale", "10", "--duration", "120",
         "--log", str(log)], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:  # one line per second when not a terminal
            line = demo.stdout.readline()
            if not line:
                break
            lines.append(line.rstrip("\n"))
            if sum(bool(LINE.search(x)) for x in lines) >= 4:
                break
        demo.send_signal(signal.SIGINT)  # what Ctrl-C sends
        out, err = demo.communicate(timeout=30)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.communicate()
    lines += out.splitlines()
    shown = [LINE.search(x) for x in lines if LINE.search(x)]
    assert len(shown) >= 4, "\n".join(lines) + err
    times = [float(m.group(1)) for m in shown]
    assert times == sorted(times) and times[-1] > times[0]
    assert all(0 <= float(m.group(2)) <= 100 and 0 <= float(m.group(3)) <= 100 for m in shown)
    assert demo.returncode == 0, err
    assert lines[-1].startswith("stopped: ") and "samples estimated" in lines[-1]
    daemon_log = log.with_suffix(".daemon.log").read_text()
    assert "bms_node.service.daemon: stopped: accepted" in daemon_log  # SIGTERM, clean exit
    assert "bms_node.sim: stopped after" in daemon_log
    rec = read_log(log)  # the demo wrote it in candump -L format; it decodes
    text = log.read_text()  # every frame on the bus, the daemon's too
    assert all(f" {frame_id}#" in text for frame_id in ("120", "320", "321", "322", "7A0"))
    assert len(rec) >= 40 and rec.soc_true is not None
