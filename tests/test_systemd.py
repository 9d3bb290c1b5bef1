"""sd_notify over a real Unix datagram socket; the unit file through real systemd-analyze."""

from __future__ import annotations

import base64
import logging
import os
import re
import shutil
import signal
import socket
import stat
import struct
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from bms_node import persistence, systemd

UNIT = Path(__file__).resolve().parents[1] / "deploy" / "bms-node.service"
UNIT_BINARY = "/opt/bms-node/venv/bin/bms-node"


@pytest.fixture(autouse=True)
def fresh_module_state(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(systemd, "_warned", False)
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)


@pytest.fixture(params=["path", "abstract"])
def listener(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[
    socket.socket
]:
    """A bound AF_UNIX datagram socket, announced in $NOTIFY_SOCKET as systemd would."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.settimeout(2.0)
    with tempfile.TemporaryDirectory(prefix="sdn") as directory:
        if request.param == "path":
            address = os.path.join(directory, "notify")
            sock.bind(address)
            monkeypatch.setenv("NOTIFY_SOCKET", address)
        else:
            name = f"bms-node-test-{uuid.uuid4().hex}"
            sock.bind("\0" + name)
            monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        with sock:
            yield sock


def assert_nothing_received(sock: socket.socket) -> None:
    sock.setblocking(False)
    with pytest.raises(BlockingIOError):
        sock.recv(4096)


@pytest.mark.parametrize(
    ("call", "expected"),
    [
        (lambda: systemd.ready(), b"READY=1"),
        (lambda: systemd.ready("tracking"), b"READY=1\nSTATUS=tracking"),
        (lambda: systemd.watchdog(), b"WATCHDOG=1"),
        (lambda: systemd.status("SOC 51.20 % ± 0.4 %"), "STATUS=SOC 51.20 % ± 0.4 %".encode()),
        (lambda: systemd.status("input stale\nsince 0.3 s"), b"STATUS=input stale since 0.3 s"),
        (lambda: systemd.stopping(), b"STOPPING=1"),
        (lambda: systemd.notify(STATUS="x", ERRNO=5, MAINPID=42), b"STATUS=x\nERRNO=5\nMAINPID=42"),
    ],
)
def test_exact_datagram(listener: socket.socket, call, expected: bytes) -> None:
    assert call() is True
    assert listener.recv(4096) == expected
    assert_nothing_received(listener)


def test_sender_credentials_are_this_process(listener: socket.socket) -> None:
    """systemd (NotifyAccess=main) accepts a datagram only if the kernel says it is ours."""
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    systemd.watchdog()
    data, ancillary, _flags, _addr = listener.recvmsg(4096, socket.CMSG_SPACE(12))
    assert data == b"WATCHDOG=1"
    creds = [d for level, kind, d in ancillary
             if (level, kind) == (socket.SOL_SOCKET, socket.SCM_CREDENTIALS)]
    assert len(creds) == 1
    pid, uid, _gid = struct.unpack("iII", creds[0])
    assert (pid, uid) == (os.getpid(), os.getuid())


def test_unset_notify_socket_is_a_no_op(listener: socket.socket, monkeypatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert systemd.ready() is False
    assert systemd.watchdog() is False
    assert_nothing_received(listener)


def test_programming_errors_raise() -> None:
    with pytest.raises(ValueError, match="not an upper-case protocol name"):
        systemd.notify(ready=1)
    with pytest.raises(ValueError, match="at least one"):
        systemd.notify()


def test_send_failure_returns_false_and_warns_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "/nonexistent/bms-node-notify")
    with caplog.at_level(logging.DEBUG, logger="bms_node.systemd"):
        assert systemd.watchdog() is False
        assert systemd.watchdog() is False
        assert systemd.status("x") is False
    levels = [r.levelno for r in caplog.records]
    assert levels == [logging.WARNING, logging.DEBUG, logging.DEBUG]
    assert "/nonexistent/bms-node-notify" in caplog.records[0].getMessage()


def test_relative_address_is_refused(monkeypatch, caplog) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "relative/notify")
    with caplog.at_level(logging.WARNING, logger="bms_node.systemd"):
        assert systemd.ready() is False
    assert "neither an absolute path nor @abstract" in caplog.text


def test_full_receive_queue_never_blocks_the_caller(listener: socket.socket) -> None:
    """Nobody reads the socket: sends fail (queue full) instead of blocking the loop."""
    results: list[bool] = []
    sender = threading.Thread(
        target=lambda: results.extend(systemd.watchdog() for _ in range(500)), daemon=True
    )
    sender.start()
    sender.join(timeout=10.0)
    assert not sender.is_alive(), "watchdog() blocked on a full receive queue"
    assert results[0] is True and results[-1] is False


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "5000000"}, 2.5),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "4242"}, 2.5),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "4243"}, None),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "x"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-1"}, None),
        ({"WATCHDOG_USEC": "5s"}, None),
        ({"WATCHDOG_USEC": "1"}, 5e-7),
    ],
)
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    assert systemd.watchdog_interval_s(env, pid=4242) == expected


def test_watchdog_interval_reads_process_environment(monkeypatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "3000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert systemd.watchdog_interval_s() == 1.5


def test_malformed_watchdog_usec_is_logged(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="bms_node.systemd"):
        systemd.watchdog_interval_s({"WATCHDOG_USEC": "5s"})
    assert "WATCHDOG_USEC='5s'" in caplog.text


def test_feeder_feeds_at_interval_and_stops_with_the_loop() -> None:
    fed: list[float] = []
    now = [0.0]
    feeder = systemd.WatchdogFeeder(2.5, send=lambda: fed.append(now[0]) or True)
    for step in range(101):  # a 10 Hz loop for 10 s ...
        now[0] = step / 10
        feeder.tick(now[0])
    assert fed == [0.0, 2.5, 5.0, 7.5, 10.0]
    # ... that stalls: no tick, no feeding; the next tick after the stall feeds at once.
    now[0] = 30.0
    assert feeder.tick(30.0) and fed[-1] == 30.0
    now[0] = 1.0
    assert feeder.tick(1.0) and fed[-1] == 1.0  # a clock that went back: feed


def test_feeder_disabled() -> None:
    feeder = systemd.WatchdogFeeder(None, send=lambda: pytest.fail("fed while disabled"))
    assert feeder.tick(0.0) is False
    with pytest.raises(ValueError, match="interval_s must be > 0"):
        systemd.WatchdogFeeder(0.0)


def test_feeder_sends_real_datagrams(listener: socket.socket) -> None:
    feeder = systemd.WatchdogFeeder(systemd.watchdog_interval_s({"WATCHDOG_USEC": "200000"}))
    assert [feeder.tick(t) for t in (0.0, 0.05, 0.1)] == [True, False, True]
    assert [listener.recv(64), listener.recv(64)] == [b"WATCHDOG=1", b"WATCHDOG=1"]


# -- the unit file ------------------------------------------------------------------------

def systemd_analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        if os.environ.get("CI") == "true":
            pytest.fail("systemd-analyze missing in CI: .ci/run must install the systemd package")
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    return tool


def unit_settings() -> dict[str, list[str]]:
    """Every ``Key=value`` of the unit, section-qualified, in order (keys may repeat)."""
    settings: dict[str, list[str]] = {}
    section = ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        settings.setdefault(f"{section}.{key}", []).append(value)
    return settings


def installed_copy(directory: Path) -> Path:
    """The unit with ExecStart's binary replaced by this environment's real bms-node script.

    ``systemd-analyze verify`` checks that ExecStart's binary exists; the unit names the
    documented install location (/opt/bms-node/venv), which this machine need not have.
    """
    script = Path(sysconfig.get_path("scripts")) / "bms-node"
    assert os.access(script, os.X_OK), f"{script} missing: is the project installed?"
    text = UNIT.read_text()
    assert text.count(UNIT_BINARY) == 1
    copy = directory / UNIT.name
    copy.write_text(text.replace(UNIT_BINARY, str(script)))
    return copy


def test_unit_declares_what_issue_6_requires() -> None:
    s = unit_settings()
    assert s["Service.Type"] == ["notify"]
    assert s["Service.NotifyAccess"] == ["main"]
    assert s["Service.WatchdogSec"] == ["5s"]
    assert s["Service.Restart"] == ["on-failure"]
    assert s["Service.DynamicUser"] == ["yes"]
    assert s["Service.StateDirectory"] == ["bms-node"]
    assert set(s["Service.RestrictAddressFamilies"][0].split()) == {"AF_CAN", "AF_UNIX",
                                                                    "AF_NETLINK"}
    # issue 23: a runaway is bounded (memory), and so is a crash loop (starts)
    assert s["Service.MemoryMax"] == ["512M"] and s["Service.MemorySwapMax"] == ["0"]
    assert s["Unit.StartLimitIntervalSec"] == ["10min"]
    assert s["Unit.StartLimitBurst"] == ["100"]
    assert s["Service.CapabilityBoundingSet"] == [""]
    assert s["Service.AmbientCapabilities"] == [""]
    assert "Service.PrivateNetwork" not in s
    (exec_start,) = s["Service.ExecStart"]
    assert exec_start.split() == [
        UNIT_BINARY, "run", "--config", "/etc/bms-node/node.yaml",
        "--state-file", "%S/bms-node/state.json",
    ]


def test_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    tool = systemd_analyze()
    proc = subprocess.run(
        [tool, "verify", "--man=no", str(installed_copy(tmp_path))],
        capture_output=True, text=True, timeout=60,
    )
    assert (proc.returncode, proc.stdout + proc.stderr) == (0, "")


def test_verify_of_the_unit_as_shipped_only_lacks_the_install(tmp_path: Path) -> None:
    """The shipped unit differs from the verified copy only by the binary's location."""
    tool = systemd_analyze()
    proc = subprocess.run(
        [tool, "verify", "--man=no", str(UNIT)], capture_output=True, text=True, timeout=60
    )
    if os.access(UNIT_BINARY, os.X_OK):
        assert (proc.returncode, proc.stdout + proc.stderr) == (0, "")
    else:
        assert proc.returncode != 0
        assert (proc.stdout + proc.stderr).strip().splitlines() == [
            f"bms-node.service: Command {UNIT_BINARY} is not executable: "
            "No such file or directory"
        ]


def test_unit_hardening_exposure_is_low(tmp_path: Path) -> None:
    tool = systemd_analyze()
    proc = subprocess.run(
        [tool, "security", "--offline=true", "--threshold=11", "--no-pager",
         str(installed_copy(tmp_path))],
        capture_output=True, text=True, timeout=60,
    )
    level = re.search(r"Overall exposure level for bms-node\.service: ([\d.]+)", proc.stdout)
    assert level, proc.stdout + proc.stderr
    assert proc.returncode == 0, f"exposure {level.group(1)} > 1.1 (systemd 252: 1.1)"


# What the daemon does, minus the CAN bus this kernel lacks: imports, numpy (OpenBLAS),
# python-can's Notifier threads, cantools, the state file, sd_notify, signal handling.
WORKLOAD = """
import os, signal, socket, sys, tempfile
import numpy as np, can, cantools, yaml
from bms_node import persistence, systemd
a = np.random.default_rng(0).standard_normal((200, 2, 2))
np.linalg.cholesky(a @ a.transpose(0, 2, 1) + np.eye(2))
cantools.database.load_file(sys.argv[1])
bus = can.Bus(interface="virtual", channel="syscalls")
notifier = can.Notifier(bus, [can.BufferedReader()], timeout=0.01)
bus.send(can.Message(arbitration_id=0x100, data=b"12345678"))
notifier.stop()
bus.shutdown()
for family in (socket.AF_CAN, socket.AF_NETLINK):
    try:
        socket.socket(family, socket.SOCK_RAW).close()
    except OSError:
        pass
with tempfile.TemporaryDirectory() as d:
    store = persistence.StateStore(os.path.join(d, "state.json"))
    store.save({"x": a.tolist()})
    store.load()
os.environ["NOTIFY_SOCKET"] = "@bms-node-syscall-test"
systemd.ready()
systemd.watchdog()
signal.signal(signal.SIGTERM, lambda *_: None)
"""


def syscall_group(name: str, tool: str) -> set[str]:
    """The system calls of a systemd filter group, nested groups expanded."""
    out = subprocess.run([tool, "syscall-filter", name], capture_output=True, text=True,
                         check=True).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        entry = line.strip()
        if entry.startswith("@"):
            calls |= syscall_group(entry, tool)
        elif entry and not entry.startswith("#"):
            calls.add(entry)
    return calls


def unit_syscall_allow_list(tool: str) -> set[str]:
    """The allow list the unit's SystemCallFilter= lines build (first line is an allow list)."""
    allowed: set[str] = set()
    for i, value in enumerate(unit_settings()["Service.SystemCallFilter"]):
        deny = value.startswith("~")
        assert deny == (i == 1), "expected: allow list, one ~deny line, then re-allows"
        names: set[str] = set()
        for entry in value.lstrip("~").split():
            names |= syscall_group(entry, tool) if entry.startswith("@") else {entry}
        allowed = allowed - names if deny else allowed | names
    return allowed


def test_daemon_like_workload_passes_the_units_filters(tmp_path: Path) -> None:
    """Trace the workload with strace: its system calls and socket families are allowed."""
    tool = systemd_analyze()
    strace = shutil.which("strace")
    if strace is None:
        if os.environ.get("CI") == "true":
            pytest.fail("strace missing in CI: .ci/run must install the strace package")
        pytest.skip("strace not installed")
    dbc = Path(__file__).resolve().parents[1] / "dbc" / "bms.dbc"
    trace = tmp_path / "trace"
    subprocess.run(
        [strace, "-f", "-qq", "-o", str(trace), sys.executable, "-c", WORKLOAD, str(dbc)],
        check=True, timeout=120, capture_output=True,
    )
    text = trace.read_text()
    used = set(re.findall(r"^\d+\s+([a-z0-9_]+)\(", text, re.MULTILINE))
    assert {"socket", "sendto", "fsync", "rename", "clone3"} <= used  # it really ran
    assert sorted(used - unit_syscall_allow_list(tool)) == []
    families = set(re.findall(r"^\d+\s+socket\((AF_[A-Z0-9]+)", text, re.MULTILINE))
    assert families == {"AF_CAN", "AF_NETLINK", "AF_UNIX"}
    assert families <= set(unit_settings()["Service.RestrictAddressFamilies"][0].split())


# -- the unit under a real systemd service manager -----------------------------------------

# Runs as the service, with the system Python (stdlib only: /root's interpreters are hidden
# by ProtectHome=): a raw CAN frame on vcan0, the state file, READY/STATUS, watchdog feeding.
# Its first run stalls after 2 s so that systemd's watchdog must kill and restart it.
SERVICE_WORKLOAD = """
import os, signal, socket, sys, time
sys.path.insert(0, ROOT)
from bms_node import persistence, systemd
can = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
can.bind(("vcan0",))
store = persistence.StateStore(os.path.join(os.environ["STATE_DIRECTORY"], "state.json"))
try:
    run = store.load()["run"] + 1
except persistence.StateFileMissing:
    run = 1
store.save({"run": run, "uid": os.getuid()})
can.send(bytes([0x23, 0x01, 0, 0, 1, 0, 0, 0, run, 0, 0, 0, 0, 0, 0, 0]))
stopping = []
signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
feeder = systemd.WatchdogFeeder(systemd.watchdog_interval_s())
systemd.ready(f"run {run}")
start = time.monotonic()
while not stopping:
    if run == 1 and time.monotonic() - start > 2.0:
        time.sleep(3600)
    feeder.tick(time.monotonic())
    time.sleep(0.05)
systemd.stopping()
"""


def wait_for(condition: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s"
        time.sleep(0.05)


@pytest.fixture
def uml_as_if_booted_with_systemd() -> Iterator[None]:
    """Inside the UML sandbox only: what systemd PID 1 would have set up for a service
    manager (cgroup2, /run/systemd/system, the inaccessible nodes), undone afterwards."""
    if os.environ.get("BMS_VCAN_SANDBOX") != "uml":
        message = ("needs the UML sandbox (tools/vcan-sandbox, BMS_VCAN_MODE=uml): it starts "
                   "a systemd manager, which must not touch this host's /run and cgroups")
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    mounted = "cgroup2" not in Path("/proc/mounts").read_text()
    if mounted:
        subprocess.run(["mount", "-t", "cgroup2", "cgroup2", "/sys/fs/cgroup"], check=True)
    created: list[Path] = []
    booted = Path("/run/systemd/system")  # sd_booted()'s test
    if not booted.is_dir():
        booted.mkdir(parents=True)
        created.append(booted)
    nodes = Path("/run/systemd/inaccessible")
    if not nodes.is_dir():
        nodes.mkdir(parents=True)
        created.append(nodes)
        (nodes / "dir").mkdir()
        (nodes / "reg").touch()
        os.mknod(nodes / "chr", stat.S_IFCHR, os.makedev(0, 0))
        os.mknod(nodes / "blk", stat.S_IFBLK, os.makedev(0, 0))
        os.mkfifo(nodes / "fifo")
        with socket.socket(socket.AF_UNIX) as sock:
            sock.bind(str(nodes / "sock"))
        for node in nodes.iterdir():
            os.chmod(node, 0)
    try:
        yield
    finally:
        for path in created:
            shutil.rmtree(path)
        if mounted:
            subprocess.run(["umount", "/sys/fs/cgroup"], check=False)


@pytest.mark.vcan
@pytest.mark.usefixtures("uml_as_if_booted_with_systemd")
def test_unit_runs_under_systemd_watchdog_restarts_and_state_survives(
    vcan_channel: str, tmp_path: Path
) -> None:
    """The shipped unit under a real systemd 252 manager, inside the UML sandbox.

    A user manager (``systemd --user``; this machine has no systemd PID 1) runs the unit with
    a drop-in that changes only: ExecStart (the workload above), WatchdogSec 2 s and
    RestartSec 1 s (speed), BindReadOnlyPaths= for the checkout (CI clones under /tmp,
    which PrivateTmp= hides), ConfigurationDirectory= emptied (a user manager maps it and
    StateDirectory= to the same $XDG_CONFIG_HOME directory) and stderr to a file. Every
    hardening setting stays as shipped. The numpy/python-can syscalls are covered by the
    strace test above; this workload is stdlib-only because the venv's interpreter lives
    under /root on this machine.
    """
    root = Path(__file__).resolve().parents[1]
    # The manager's directories live on the VM's own /run tmpfs: not under /tmp (PrivateTmp=
    # hides it from the service, and $NOTIFY_SOCKET is in $XDG_RUNTIME_DIR), not on hostfs
    # (which records every file as created by root, so the dynamic user could not read back
    # its own state file).
    top = Path("/run") / f"bms-node-test-{uuid.uuid4().hex[:8]}"
    runtime, config = top / "runtime", top / "config"
    for directory in (top, runtime, config):
        directory.mkdir(mode=0o755)  # like /run/systemd: the dynamic user reaches notify
    env = dict(os.environ)
    env.update(XDG_RUNTIME_DIR=str(runtime), XDG_CONFIG_HOME=str(config))
    units = config / "systemd" / "user"
    (units / "bms-node.service.d").mkdir(parents=True)
    shutil.copy(UNIT, units / UNIT.name)
    code = f"ROOT = {str(root)!r}\n{SERVICE_WORKLOAD}"
    workload = base64.b64encode(code.encode()).decode()
    stderr_log = tmp_path / "service-stderr.log"
    (units / "bms-node.service.d" / "test.conf").write_text(
        "[Service]\nExecStart=\n"
        "ExecStart=/usr/bin/python3 -X faulthandler -c "
        f"\"import base64; exec(base64.b64decode('{workload}'))\"\n"
        "WatchdogSec=2s\nRestartSec=1s\nConfigurationDirectory=\n"
        f"StandardError=append:{stderr_log}\n"
        # The checkout plays /opt/bms-node: CI clones under /tmp, which PrivateTmp= hides.
        f"BindReadOnlyPaths={root}\n"
    )

    def systemctl(*args: str, check: bool = True) -> str:
        proc = subprocess.run(["systemctl", "--user", *args], env=env, capture_output=True,
                              text=True, timeout=30)
        if check:
            assert proc.returncode == 0, f"systemctl {' '.join(args)}: {proc.stderr}"
        return proc.stdout.strip()

    def show(*props: str) -> dict[str, str]:
        out = systemctl("show", "bms-node.service", *(f"--property={p}" for p in props))
        return dict(line.split("=", 1) for line in out.splitlines())

    manager_log = tmp_path / "manager.log"
    with (socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as can_rx,
          manager_log.open("w") as log_file):
        can_rx.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                          struct.pack("=II", 0x123, 0x7FF))
        can_rx.bind((vcan_channel,))
        can_rx.settimeout(5.0)
        manager = subprocess.Popen(
            ["/lib/systemd/systemd", "--user", "--log-target=console", "--log-level=info"],
            env=env, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
        )
        try:
            deadline = time.monotonic() + 20
            while systemctl("is-system-running", check=False) not in ("running", "degraded"):
                assert manager.poll() is None and time.monotonic() < deadline, (
                    manager_log.read_text())
                time.sleep(0.1)
            # A user manager's notify socket is for its own uid; the system manager's
            # (/run/systemd/notify) is writable by all, as the DynamicUser service needs.
            os.chmod(runtime / "systemd" / "notify", 0o777)
            # Type=notify: start returns once the service has sent READY=1.
            systemctl("start", "bms-node.service")
            assert show("ActiveState", "StatusText", "NRestarts") == {
                "ActiveState": "active", "StatusText": "run 1", "NRestarts": "0"}
            frame = can_rx.recv(16)
            assert frame[0] == 0x23 and frame[8] == 1  # sent from inside the sandboxed unit
            # Run 1 stalls after 2 s: WatchdogSec=2s ends it with SIGABRT (faulthandler
            # prints where it hung), Restart=on-failure starts run 2, which resumes from
            # the state file.
            wait_for(lambda: show("Result", "SubState") == {"Result": "watchdog",
                                                           "SubState": "auto-restart"}, 10)
            wait_for(lambda: show("StatusText")["StatusText"] == "run 2", 10)
            assert can_rx.recv(16)[8] == 2
            assert show("NRestarts", "ActiveState") == {"NRestarts": "1",
                                                        "ActiveState": "active"}
            aborted = stderr_log.read_text()
            stall_line = code.splitlines().index("        time.sleep(3600)") + 1
            assert "Fatal Python error: Aborted" in aborted
            assert f'File "<string>", line {stall_line} in <module>' in aborted
            state = persistence.StateStore(config / "private" / "bms-node" / "state.json")
            assert state.load()["run"] == 2 and state.load()["uid"] != 0  # DynamicUser
            time.sleep(3.0)  # run 2 keeps feeding: no further restart
            assert show("ActiveState", "NRestarts") == {"ActiveState": "active",
                                                        "NRestarts": "1"}
            systemctl("stop", "bms-node.service")
            assert show("ActiveState", "Result") == {"ActiveState": "inactive",
                                                     "Result": "success"}
        finally:
            systemctl("exit", check=False)
            try:
                manager.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(manager.pid, signal.SIGKILL)
                manager.wait()
            shutil.rmtree(top, ignore_errors=True)
    assert "Traceback" not in stderr_log.read_text()
