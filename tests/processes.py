"""Background subprocesses of one test or fixture, stopped together at the end."""

from __future__ import annotations

import signal
import subprocess
from collections.abc import Sequence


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
