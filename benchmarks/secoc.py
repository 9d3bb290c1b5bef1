#!/usr/bin/env python3
"""What input authentication costs: µs per verified frame, and the daemon's CPU share.

``frame``: the receive path's cost per secured frame, in this process: the
:class:`~bms_node.can.secoc.Verifier` alone (freshness rebuild + truncated AES-CMAC) and
the daemon's gate (:class:`~bms_node.service.auth.AuthGate.admit`: the frame in, the
authentic frame out), median of ``--repeats`` runs of ``--frames`` frames each; and a
rejected replay (no MAC computed) and a forged frame (a MAC computed per key).

``cpu``: ``bms-node run`` with ``bms-sim`` at 10 Hz real time on vcan0 (run it through
``tools/vcan-sandbox``), for one cell and for a pack of 96, with ``security: on`` and
``off``: the daemon's user + system CPU time (``/proc/PID/stat``) over ``--seconds`` of
samples after a warm-up, as a share of one core. Run from the repository root::

    python benchmarks/secoc.py frame
    tools/vcan-sandbox .venv/bin/python benchmarks/secoc.py cpu --seconds 60
    python benchmarks/secoc.py cpu --interface udp_multicast --channel 239.74.163.2

(UDP multicast on the loopback carries the same CAN FD frames natively, where the kernel
has no vcan: the User-Mode Linux sandbox's system calls cost 10-30x native ones.)
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import code_version  # noqa: E402

WARMUP_S = 10.0


def frame_costs(frames: int, repeats: int) -> dict[str, float]:
    """µs per frame: verify, gate admit, replay rejection, forged frame (median)."""
    import can

    from bms_node.can import secoc
    from bms_node.service.auth import AuthGate, SecuredPdu

    key = os.urandom(16)
    pdu = bytes(range(8))
    results: dict[str, list[float]] = {"verify": [], "admit": [], "replay": [], "forged": []}
    for r in range(repeats):
        signer = secoc.Signer(key, {289: 1 + r * frames})
        payloads = [signer.secure(289, pdu) for _ in range(frames)]
        verifier = secoc.Verifier([key], {289: r * frames})
        t = time.perf_counter()
        for p in payloads:
            verifier.verify(289, p)
        results["verify"].append(time.perf_counter() - t)
        gate = AuthGate([SecuredPdu("PACK_MeasurementSec", 289, 289, 288)], (key,), "bench",
                        {289: r * frames})
        messages = [can.Message(arbitration_id=289, is_extended_id=False, is_fd=True, data=p)
                    for p in payloads]
        t = time.perf_counter()
        for m in messages:
            gate.admit(m, 0.0)
        results["admit"].append(time.perf_counter() - t)
        t = time.perf_counter()
        for p in payloads:
            with contextlib.suppress(secoc.AuthError):
                verifier.verify(289, p)
        results["replay"].append(time.perf_counter() - t)
        forged = [p[:12] + os.urandom(8) for p in payloads]
        t = time.perf_counter()
        for p in forged:
            with contextlib.suppress(secoc.AuthError):
                verifier.verify(289, p[:8] + (r * frames + 2 * frames + 5).to_bytes(4, "little")
                                + p[12:])
        results["forged"].append(time.perf_counter() - t)
    return {k: 1e6 * statistics.median(v) / frames for k, v in results.items()}


def frame_bits(data_bytes: int, fd: bool) -> tuple[int, int]:
    """Worst-case bits of an 11-bit-ID data frame (ISO 11898-1): (at the nominal rate, in a
    CAN FD data phase). Classic: SOF, ID, RTR, IDE, r0, DLC, data, CRC-15 stuffed, then CRC
    delimiter, ACK, EOF, IFS. CAN FD: SOF, ID, RRS, IDE, FDF, res, BRS stuffed (nominal);
    ESI, DLC, data stuffed, stuff count and CRC-17/21 with fixed stuff bits (data phase);
    then delimiter, ACK, EOF, IFS (nominal)."""
    tail = 1 + 2 + 7 + 3
    if not fd:
        stuffed = 1 + 11 + 1 + 1 + 1 + 4 + 8 * data_bytes + 15
        return stuffed + (stuffed - 1) // 4 + tail, 0
    arbitration = 17 + 16 // 4
    data = 1 + 4 + 8 * data_bytes
    crc = 4 + (17 if data_bytes <= 16 else 21)
    return arbitration + tail, data + data // 4 + crc + -(-crc // 4)


def bus_times_ms(pdus: int, nominal_bps: float = 500e3, data_bps: float = 2e6
                 ) -> dict[str, float]:
    """Bus time (ms) of one sample of ``pdus`` 8-byte PDUs per scheme."""
    def ms(bits: tuple[int, int], rate: float) -> float:
        return 1e3 * (bits[0] / nominal_bps + bits[1] / rate)

    classic = ms(frame_bits(8, False), data_bps)
    secured = frame_bits(8 + 4 + 8, True)
    return {"plain classic": pdus * classic, "classic + companion per PDU": 2 * pdus * classic,
            "CAN FD 20 bytes, bit-rate switch": pdus * ms(secured, data_bps),
            "CAN FD 20 bytes, no bit-rate switch": pdus * ms(secured, nominal_bps)}


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def daemon_cpu(cells: int, security: bool, seconds: float, work: Path,
               interface: str = "socketcan", channel: str = "vcan0") -> float:
    """The daemon's CPU share (fraction of a core) at 10 Hz with ``cells`` cells."""
    key, config = work / "pack.key", work / f"node-{cells}-{security}.yaml"
    if not key.exists():
        key.write_text(os.urandom(16).hex() + "\n")
        key.chmod(0o600)
    text = (ROOT / "config" / "node.yaml").read_text().split("\nsecurity:")[0] + "\n"
    text = text.replace("interface: socketcan", f"interface: {interface}").replace(
        "channel: vcan0", f"channel: {channel}")
    if cells > 1:
        text += f"pack:\n  cells: {cells}\n"
    if security:
        text += (f"security:\n  mode: on\n  key_file: {key}\n  freshness_file: "
                 f"{work / f'daemon-{cells}.freshness'}\n")
    config.write_text(text)
    bindir = Path(sys.executable).parent
    daemon = subprocess.Popen([str(bindir / "bms-node"), "run", "--config", str(config),
                               "--log-level", "warning"], stderr=subprocess.DEVNULL)
    sim_args = [str(bindir / "bms-sim"), "--interface", interface, "--channel", channel,
                "--profile", "udds", "--duration",
                str(WARMUP_S + seconds + 5)]
    if cells > 1:
        sim_args += ["--cells", str(cells)]
    if security:
        sim_args += ["--key-file", str(key), "--freshness-file", str(work / f"sim-{cells}")]
    try:
        time.sleep(5.0)  # the daemon's start-up (imports, the DBC)
        sim = subprocess.Popen(sim_args, stderr=subprocess.DEVNULL)
        time.sleep(WARMUP_S)
        start_cpu, start = _cpu_s(daemon.pid), time.monotonic()
        time.sleep(seconds)
        share = (_cpu_s(daemon.pid) - start_cpu) / (time.monotonic() - start)
        sim.send_signal(signal.SIGTERM)
        sim.wait(30)
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(30)
    return share


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    f = sub.add_parser("frame", help="µs per secured frame")
    f.add_argument("--frames", type=int, default=20000)
    f.add_argument("--repeats", type=int, default=7)
    sub.add_parser("bus", help="bus time per 96-cell sample, per scheme (computed)")
    c = sub.add_parser("cpu", help="daemon CPU share at 10 Hz (needs vcan0)")
    c.add_argument("--seconds", type=float, default=60.0)
    c.add_argument("--cells", type=int, nargs="+", default=[1, 96])
    c.add_argument("--interface", default="socketcan",
                   help="python-can interface (udp_multicast: natively, without vcan)")
    c.add_argument("--channel", default="vcan0", help="e.g. 239.74.163.2 for udp_multicast")
    args = p.parse_args()
    print(f"# benchmarks/secoc.py {args.what} at {code_version(ROOT)}")
    if args.what == "frame":
        costs = frame_costs(args.frames, args.repeats)
        print(f"verified frame: {costs['verify']:.2f} µs (Verifier.verify), "
              f"{costs['admit']:.2f} µs (AuthGate.admit, frame in -> authentic frame out)")
        print(f"rejected replay: {costs['replay']:.2f} µs; forged frame (MAC computed, "
              f"rejected): {costs['forged']:.2f} µs")
        return 0
    if args.what == "bus":
        pdus = 1 + 32  # PACK_Measurement and 32 PACK_CellVoltage groups of 96 cells
        for scheme, ms in bus_times_ms(pdus).items():
            print(f"{scheme:36s} {ms:5.1f} ms per sample = {ms:4.1f} % of the bus "
                  "at 10 Hz (500 kbit/s, FD data 2 Mbit/s)")
        return 0
    with tempfile.TemporaryDirectory(prefix="secoc-bench-") as tmp:
        for cells in args.cells:
            for security in (False, True):
                share = daemon_cpu(cells, security, args.seconds, Path(tmp), args.interface,
                                   args.channel)
                print(f"cells {cells:3d}  security {'on ' if security else 'off'}  daemon CPU "
                      f"{100 * share:.2f} % of a core over {args.seconds:g} s at 10 Hz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
