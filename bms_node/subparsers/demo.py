"""``bms-node demo``: the whole system live on vcan0.

Starts the daemon (``bms-node run``) and the pack node (``bms-sim``), logs every frame on
the bus in candump ``-L`` format (python-can's writer, in this process: no can-utils
needed), and shows the decoded BMS_SOC and SIM_Truth frames in the terminal until the
profile ends, ``--duration`` passes, or Ctrl-C. Where this machine has no usable vcan0, the
demo runs itself inside ``tools/vcan-sandbox`` (a User-Mode Linux kernel with vcan0); Ctrl-C
then asks the inner demo to stop through a file, so it still stops cleanly.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from bms_node import resources
from bms_node.can.bus import open_bus, socketcan_problem
from bms_node.can.codec import BmsCodec
from bms_node.can.cycles import Cycle, CycleAssembler


class Display:
    """One refreshing line on a terminal, else one line per second."""

    def __init__(self, stream=sys.stdout) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.interval_s = 0.2 if self.tty else 1.0
        self._last = 0.0
        self.lines = 0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.interval_s:
            return
        self._last = now
        self.lines += 1
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self.lines:
            self.stream.write("\n")
            self.stream.flush()


def format_cycle(c: Cycle, truth: tuple[float, float] | None) -> str:
    """``t  12.3 s  SOC 50.12 % ±3.10  true 90.05 %  err -39.93  w_p 0.012  CONVERGING``
    (t is profile time: accepted samples × 0.1 s)."""
    true = f"true {100 * truth[0]:6.2f} %  err {100 * (c.soc - truth[0]):+6.2f}" if truth else ""
    return (f"t {c.rx_accepted * 0.1:7.1f} s  SOC {100 * c.soc:6.2f} % ±{100 * c.soc_std:5.2f}"
            f"  {true}  w_p {c.wp:5.3f}  {c.status.name}")


def _spawn_all(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    bin_dir = Path(sys.executable).parent
    # the shipped node.yaml, not $BMS_NODE_CONFIG or /etc/bms-node/node.yaml: a demo
    daemon = [str(bin_dir / "bms-node"), "run", "--config", str(resources.node_yaml_path()),
              "--channel", args.channel,
              "--estimator", args.estimator, "--seed", str(args.seed)]
    if args.initial_soc is not None:
        daemon += ["--initial-soc", str(args.initial_soc)]
    sim = [str(bin_dir / "bms-sim"), "--channel", args.channel, "--profile", args.profile,
           "--seed", str(args.seed), "--time-scale", str(args.time_scale)]
    if args.soc0 is not None:
        sim += ["--soc0", str(args.soc0)]
    return daemon, sim


def run_inner(args: argparse.Namespace) -> int:
    """The demo proper, on a host where ``args.channel`` works."""
    log_path = Path(args.log)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    daemon_log = log_path.with_suffix(".daemon.log")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    daemon_cmd, sim_cmd = _spawn_all(args)
    asm = CycleAssembler(BmsCodec())
    display = Display()
    procs: list[subprocess.Popen] = []
    last: Cycle | None = None
    reason = "profile finished"
    bus = open_bus("socketcan", args.channel)  # every frame: the log has them all
    with log_path.open("w") as log_fh, daemon_log.open("w") as err_fh:
        log = can.CanutilsLogWriter(log_fh, channel=args.channel)

        def spawn(cmd: list[str]) -> subprocess.Popen:
            procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stderr=err_fh))
            return procs[-1]

        try:
            daemon = spawn(daemon_cmd)
            print(f"bms-node demo on {args.channel}: {args.profile} at {args.time_scale:g}x; "
                  f"candump -L log {log_path}; daemon and pack log {daemon_log}", flush=True)
            sim: subprocess.Popen | None = None
            sim_done_s: float | None = None
            started = time.monotonic()
            while True:
                now = time.monotonic()
                if stop.is_set() or (args.stop_file is not None and args.stop_file.exists()):
                    reason = "stopped"
                    break
                if args.duration is not None and now - started > args.duration:
                    reason = f"--duration {args.duration:g} s reached"
                    break
                if daemon.poll() is not None:
                    reason = f"daemon exited {daemon.returncode} (see {daemon_log})"
                    break
                if sim is not None and sim.poll() is not None:
                    sim_done_s = sim_done_s or now
                    if now - sim_done_s > 0.5:  # let the last cycles arrive
                        if sim.returncode:
                            reason = f"pack node exited {sim.returncode} (see {daemon_log})"
                        break
                frame = bus.recv(0.1)
                if frame is None:
                    continue
                log.on_message_received(frame)
                cycle = asm.add(frame)
                if cycle is None:
                    continue
                if sim is None:  # the daemon publishes, so it listens: start the pack node
                    sim = spawn(sim_cmd)
                last = cycle
                display.show(format_cycle(cycle, asm.truth))
        finally:
            display.close()
            for proc in reversed(procs):  # pack node, then daemon, one after the other
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            while (frame := bus.recv(0)) is not None:  # what they sent before they stopped
                log.on_message_received(frame)
            bus.shutdown()
    if last is not None:
        print(format_cycle(last, asm.truth))
    print(f"{reason}: {last.rx_accepted if last else 0} samples estimated. "
          f"Decode the log: cantools decode {resources.dbc_path()} < {log_path}", flush=True)
    return 0


def run_in_sandbox(args: argparse.Namespace) -> int:
    """Re-run this demo inside tools/vcan-sandbox; Ctrl-C becomes a stop file."""
    sandbox = resources.sandbox_path()
    if not sandbox.is_file():
        print(f"bms-node demo: {args.channel} is not usable here and {sandbox} is missing",
              file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix="bms-demo-") as tmp:
        stop_file = Path(tmp) / "stop"
        cmd = [str(sandbox), sys.executable, "-m", "bms_node", "demo", "--inner",
               "--stop-file", str(stop_file), "--channel", args.channel,
               "--profile", args.profile, "--time-scale", str(args.time_scale),
               "--seed", str(args.seed), "--estimator", args.estimator,
               "--log", str(Path(args.log).resolve())]
        for flag, value in (("--duration", args.duration), ("--initial-soc", args.initial_soc),
                            ("--soc0", args.soc0)):
            if value is not None:
                cmd += [flag, str(value)]
        # this venv's bin/ first on PATH: the sandbox may need its patchelf (PyPI) for the
        # kernel. Own session: a terminal's Ctrl-C reaches this process only, which asks the
        # demo inside the VM to stop (the sandbox would kill the VM on SIGINT)
        path = os.pathsep.join((str(Path(sys.executable).parent), os.environ.get("PATH", "")))
        proc = subprocess.Popen(cmd, start_new_session=True, env={**os.environ, "PATH": path})
        asked: list[float] = []

        def ask(*_: object) -> None:
            stop_file.touch()
            asked.append(time.monotonic())

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, ask)
        while True:
            with contextlib.suppress(subprocess.TimeoutExpired):
                return proc.wait(timeout=0.2)
            if asked and time.monotonic() - asked[0] > 30:
                proc.terminate()


def _profile_problem(profile: str) -> str | None:
    """Why the pack node could not play ``profile``, or None (checked before anything
    starts: the pack node failing inside the demo used to end it with status 0)."""
    from bms_node.recording import is_csv
    from sim.profiles import BUILDERS

    if is_csv(profile):
        return None if Path(profile).is_file() else f"{profile}: no such file"
    if profile not in BUILDERS:
        return f"{profile!r}: unknown profile (known: {', '.join(sorted(BUILDERS))}, or a CSV)"
    return None


def _demo(args: argparse.Namespace) -> int:
    if not 0 < args.time_scale <= 1000:
        print("bms-node demo: --time-scale must be in (0, 1000]", file=sys.stderr)
        return 2
    if (problem := _profile_problem(args.profile)) is not None:
        print(f"bms-node demo: --profile {problem}", file=sys.stderr)
        return 2
    if args.inner or socketcan_problem(args.channel) is None:
        return run_inner(args)
    return run_in_sandbox(args)


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``demo``."""
    p = subparsers.add_parser(
        "demo", help="live demo on vcan0: pack node + daemon, SOC in the terminal",
        description="Run the pack node and the daemon on vcan0 (inside tools/vcan-sandbox "
        "where this machine has no vcan), log the bus in candump -L format, and show the decoded "
        "SOC, true SOC, w_p and status live. Stops at the profile's end, after --duration, "
        "or on Ctrl-C.")
    p.add_argument("--profile", default="validation",
                   help="pack node profile: validation (default; the paper's Table 6, 7 h, "
                   "from a true 10 %%), udds, us06, hwfet, or a CSV")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="run the profile N times faster than real time (default 1)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (wall clock)")
    p.add_argument("--initial-soc", type=float, default=0.5,
                   help="the daemon's initial SOC estimate (default 0.5, the paper's)")
    p.add_argument("--soc0", type=float, help="true start SOC of the simulated cell")
    p.add_argument("--estimator", default="ekpf-dpr", help="estimator configuration")
    p.add_argument("--seed", type=int, default=0, help="noise and estimator seed")
    p.add_argument("--channel", default="vcan0", help="SocketCAN interface (default vcan0)")
    p.add_argument("--log", default="out/demo.log",
                   help="candump -L log file (default out/demo.log)")
    p.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--stop-file", type=Path, help=argparse.SUPPRESS)
    p.set_defaults(func=_demo)
