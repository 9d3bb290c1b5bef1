"""Authenticated inputs on vcan0 (``security: on``): ``bms-node run`` for a 3-cell pack,
``bms-sim --key-file``, an attacker process with only the public DBC, ``candump`` and
``canplayer``, all real subprocesses.

(a) CRC-valid forged frames (plain and secured with guessed MACs) at 100 Hz for 30 s while
the pack node is silent: no sample stepped, the pack SOC unchanged, every frame counted in
BMS_DiagAuth, status AUTH_FAILURE within one cycle. The daemon is then restarted (its
freshness file kept). (b) A ``canplayer`` replay of the pack's secured frames recorded by
``candump`` in the first run: all rejected as stale. (c) The pack node restarts from its own
freshness file: accepted again within one cycle. (d) A pack node with the wrong key: every
frame rejected, one log line saying so.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import cantools
import pytest

from bms_node.can.codec import Status

from processes import ProcessGroup, stderr_of, wait_for

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
CELLS = 3
DB = cantools.database.load_file(str(ROOT / "dbc" / "bms.dbc"))
ID = {m.name: m.frame_id for m in DB.messages}
WATCHED = ("BMS_Diag", "BMS_PackSOC", "BMS_DiagAuth", "PACK_Measurement",
           "PACK_MeasurementSec", "PACK_CellVoltageSec")
ONE_CYCLE_S = 0.1  # timing.watchdog_period_s


class Watch(threading.Thread):
    """Records (kernel timestamp, name, signals) of the watched frames."""

    def __init__(self, channel: str) -> None:
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="socketcan", channel=channel, fd=True, can_filters=[
            {"can_id": ID[n], "can_mask": 0x7FF, "extended": False} for n in WATCHED])
        self.frames: list[tuple[float, str, dict]] = []
        self.running = True

    def run(self) -> None:
        names = {ID[n]: n for n in WATCHED}
        while self.running:
            f = self.bus.recv(0.1)
            if f is not None:
                name = names[f.arbitration_id]
                signals = ({} if name.startswith("PACK_") else
                           DB.decode_message(f.arbitration_id, f.data, decode_choices=False))
                self.frames.append((f.timestamp, name, signals))

    def stop(self) -> None:
        self.running = False
        self.join(5)
        self.bus.shutdown()

    def of(self, name: str, since: float = 0.0, until: float = float("inf")) -> list:
        return [(t, s) for t, n, s in list(self.frames) if n == name and since <= t < until]


def _can_fd(channel: str) -> None:
    """canplayer sends CAN FD frames only on an interface with the CAN FD MTU (72)."""
    mtu = int(Path(f"/sys/class/net/{channel}/mtu").read_text())
    if mtu != 72:
        ip = shutil.which("ip") or "/usr/sbin/ip"
        for args in (["down"], ["mtu", "72"], ["up"]):
            subprocess.run([ip, "link", "set", channel, *args], check=True, timeout=10)


def _daemon(procs: ProcessGroup, config: Path, log: Path, watch: Watch,
            ) -> subprocess.Popen:
    since = time.time()
    fh = log.open("w")
    proc = procs.spawn([str(BIN / "bms-node"), "run", "--config", str(config)], stderr=fh)
    proc.log = fh  # type: ignore[attr-defined]
    wait_for(lambda: watch.of("BMS_PackSOC", since), 60, "the daemon's first BMS_PackSOC",
             [proc])
    return proc


def _stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=30)
    assert proc.returncode == 0, stderr_of(proc)
    return stderr_of(proc)


def _sim(procs: ProcessGroup, key: Path, freshness: Path, duration_s: float,
         time_scale: float = 1.0) -> str:
    sim = procs.spawn([str(BIN / "bms-sim"), "--cells", str(CELLS), "--profile", "udds",
                       "--soc0", "0.6", "--time-scale", str(time_scale), "--duration",
                       str(duration_s), "--key-file", str(key), "--freshness-file",
                       str(freshness)], stderr=subprocess.PIPE)
    _, err = sim.communicate(timeout=duration_s / time_scale + 60)
    samples = round(duration_s / 0.1)
    assert sim.returncode == 0 and f"done after {samples} samples" in err, err
    return err


def _key(path: Path) -> Path:
    path.write_text(os.urandom(16).hex() + "\n")
    path.chmod(0o600)
    return path


def test_forged_replayed_and_wrongly_signed_frames_never_step(tmp_path, vcan_channel):
    _can_fd(vcan_channel)
    key, wrong = _key(tmp_path / "pack.key"), _key(tmp_path / "other.key")
    sim_fresh, daemon_fresh = tmp_path / "sim.freshness", tmp_path / "daemon.freshness"
    config = tmp_path / "node.yaml"
    shipped = (ROOT / "config" / "node.yaml").read_text().split("\nsecurity:")[0]
    config.write_text(shipped + f"\npack:\n  cells: {CELLS}\n"
                      f"security:\n  mode: on\n  key_file: {key}\n  freshness_file: "
                      f"{daemon_fresh}\n")
    earlier = tmp_path / "earlier.log"
    procs = ProcessGroup()
    watch = Watch(vcan_channel)
    watch.start()
    try:
        daemon = _daemon(procs, config, tmp_path / "daemon1.log", watch)
        with earlier.open("w") as fh:  # the pack's secured frames of the first run
            dump = procs.spawn(["candump", "-L", f"{vcan_channel},{ID['PACK_MeasurementSec']:X}"
                                f":7FF,{ID['PACK_CellVoltageSec']:X}:7FF"], stdout=fh)
            time.sleep(0.3)
            _sim(procs, key, sim_fresh, 20.0, time_scale=2.0)
            time.sleep(0.3)
            dump.send_signal(signal.SIGINT)
            dump.wait(10)
        wait_for(lambda: [s for _, s in watch.of("BMS_Diag") if s["RxAccepted"] == 200], 10,
                 "200 accepted samples", [daemon])
        soc_before = watch.of("BMS_PackSOC")[-1][1]["PackSOC"]

        # (a) forged frames while the pack node is silent
        began = time.time()
        attacker = procs.spawn([sys.executable, str(Path(__file__).with_name(
            "secoc_attacker.py")), vcan_channel, "30", "100", str(CELLS)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        out, err = attacker.communicate(timeout=90)
        assert attacker.returncode == 0, err
        plain, forged = (int(n) for n in re.findall(r"\d+", out))
        time.sleep(0.5)
        ended = time.time()
        first_forged = watch.of("PACK_Measurement", began)[0][0]
        pack = watch.of("BMS_PackSOC", began, ended)
        alarm = [t for t, s in pack if s["PackStatus"] == Status.AUTH_FAILURE]
        print(f"\n(a) {plain} plain + {forged} forged secured frames in 30 s; AUTH_FAILURE "
              f"{alarm[0] - first_forged:.3f} s after the first")
        assert alarm and alarm[0] - first_forged <= ONE_CYCLE_S + 0.1
        assert all(s["PackSOC"] == soc_before for _, s in pack)
        assert {s["RxAccepted"] for _, s in watch.of("BMS_Diag", began, ended)} == {200}
        auth = watch.of("BMS_DiagAuth", began, ended)[-1][1]
        assert (auth["RejUnauth"], auth["RejMac"]) == (plain % 4096, forged % 4096)
        # the attack's extent on the bus: 30 s of it (its rate sags when the sandbox's one
        # CPU is loaded; every frame it did send is counted above)
        forged_at = [t for t, _ in watch.of("PACK_Measurement", began, ended)]
        assert plain == forged and forged_at[-1] - forged_at[0] >= 29.5
        log1 = _stop(daemon)
        assert (f"authenticated 400 frames, rejected: unauthenticated {plain}, mac {forged}, "
                "stale 0, window 0") in log1, log1
        assert "security: on" in log1

        # (b) a replay of the first run's secured frames, to a restarted daemon
        daemon = _daemon(procs, config, tmp_path / "daemon2.log", watch)
        recorded = len(earlier.read_text().splitlines())
        assert recorded == 400
        began = time.time()
        subprocess.run(["canplayer", "-I", str(earlier)], check=True, timeout=60)
        time.sleep(0.5)
        assert {s["RxAccepted"] for _, s in watch.of("BMS_Diag", began)} == {0}
        wait_for(lambda: watch.of("BMS_DiagAuth", time.time() - 0.3)[-1][1]["RejStale"]
                 == recorded, 5, "every replayed frame counted stale", [daemon])

        # (c) the pack node restarts from its own freshness file: its very first sample is
        # accepted (and stepped: the first BMS_Diag after it counts 1), no frame rejected
        rejected = {k: v for k, v in watch.of("BMS_DiagAuth")[-1][1].items()
                    if k.startswith("Rej")}
        began = time.time()
        _sim(procs, key, sim_fresh, 5.0)
        time.sleep(0.3)
        first = watch.of("PACK_MeasurementSec", began)[0][0]
        t, diag = next((t, s) for t, s in watch.of("BMS_Diag", began) if s["RxAccepted"] >= 1)
        print(f"(c) the restarted pack node's first sample published {t - first:.3f} s after "
              f"its first frame (the daemon's first estimator step: {diag['StepTime']} µs)")
        assert diag["RxAccepted"] == 1
        assert watch.of("BMS_Diag")[-1][1]["RxAccepted"] == 50
        assert {k: v for k, v in watch.of("BMS_DiagAuth")[-1][1].items()
                if k.startswith("Rej")} == rejected

        # (d) a pack node signing with another key
        _sim(procs, wrong, sim_fresh, 3.0)  # the pack node, its counter, another key
        time.sleep(0.5)
        assert watch.of("BMS_Diag")[-1][1]["RxAccepted"] == 50
        log2 = _stop(daemon)
    finally:
        watch.stop()
        procs.close()
    assert (f"authenticated 100 frames, rejected: unauthenticated 0, mac 60, stale "
            f"{recorded}, window 0") in log2, log2
    mac_lines = [line for line in log2.splitlines() if "(mac)" in line]
    assert len(mac_lines) == 1 and "signs with a key not in" in mac_lines[0], log2
