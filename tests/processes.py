"""Background subprocesses of one test or fixture, stopped together at the end, and
waiting on them."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import pytest

T = TypeVar("T")


class ProcessGroup:
    """``spawn`` starts commands (text mode, stdin /dev/null unless given); ``close`` sends
    SIGTERM to each one still running, then SIGKILL to any that has not exited after
    ``kill_after_s``, and closes their pipes."""

    def __init__(self, kill_after_s: float = 10.0) -> None:
        self.kill_after_s = kill_after_s
        self.procs: list[subprocess.Popen[str]] = []

    def spawn(self, cmd: Sequence[str], **kwargs) -> subprocess.Popen[str]:
        kwargs.setdefault("stdin", subprocess.DEVNULL)
        proc = subprocess.Popen(list(cmd), text=True, **kwargs)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.communicate(timeout=self.kill_after_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
            except ValueError:  # its pipes were already read and closed by the test
                proc.wait()
            for stream in (proc.stdout, proc.stderr):
                if stream is not None:
                    stream.close()


def stderr_of(proc: subprocess.Popen) -> str:
    """What ``proc`` wrote to stderr so far: its log file (a ``log`` attribute set by the
    test), else its stderr pipe once it has exited (read to the end)."""
    log = getattr(proc, "log", None)
    if log is not None:
        log.flush()
        return Path(log.name).read_text()
    return proc.stderr.read() if proc.stderr and proc.poll() is not None else ""


def wait_for(predicate: Callable[[], T], timeout_s: float, what: str,
             procs: Sequence[subprocess.Popen] = ()) -> T:
    """Poll ``predicate`` until it returns something true and return that; fail the test
    if ``timeout_s`` passes or one of ``procs`` exits first (showing its stderr)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        for p in procs:
            if p.poll() is not None:
                pytest.fail(f"{p.args[0]} exited {p.returncode} while waiting for {what}: "
                            f"{stderr_of(p)}", pytrace=False)
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}", pytrace=False)
        time.sleep(0.02)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
