"""Project-wide test policy and fixtures.

Tests that need SocketCAN are marked ``@pytest.mark.vcan`` (tests using the ``vcan_channel``
fixture are marked automatically). Where no usable vcan0 exists they fail — they never skip —
with a message saying to run them through ``tools/vcan-sandbox`` (``tools/run-tests`` does).
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest

from bms_node.can.bus import socketcan_problem
from bms_node.service import config

from processes import ProcessGroup

VCAN_CHANNEL = "vcan0"


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "vcan_channel" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.vcan)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan") is None:
        return
    problem = socketcan_problem(VCAN_CHANNEL)
    if problem is not None:
        pytest.fail(
            f"{item.nodeid} is a vcan test and needs a real, up {VCAN_CHANNEL} ({problem}). "
            "Run it through the sandbox: tools/vcan-sandbox .venv/bin/pytest -m vcan "
            "(or tools/run-tests, which does that for all vcan tests).",
            pytrace=False,
        )


@pytest.fixture(autouse=True)
def no_machine_config(monkeypatch: pytest.MonkeyPatch) -> None:
    """``bms-node run`` without --config reads $BMS_NODE_CONFIG or /etc/bms-node/node.yaml:
    the tests see neither, whatever this machine has (the shipped default instead)."""
    monkeypatch.delenv(config.ENV_CONFIG, raising=False)
    monkeypatch.setattr(config, "SYSTEM_CONFIG", Path("/nonexistent/bms-node/node.yaml"))


@pytest.fixture
def vcan_channel() -> str:
    """Name of the SocketCAN interface to test on ("vcan0"), checked usable and up."""
    problem = socketcan_problem(VCAN_CHANNEL)
    if problem is not None:
        pytest.fail(f"{VCAN_CHANNEL} unusable: {problem}; run through tools/vcan-sandbox",
                    pytrace=False)
    return VCAN_CHANNEL


RunProcess = Callable[..., subprocess.CompletedProcess[str]]


@pytest.fixture
def run_process() -> RunProcess:
    """Run a command to completion with a timeout; fail the test with its output on timeout.

    ``run_process(cmd, timeout_s=30.0, check=True, **popen_kwargs)`` returns the
    CompletedProcess (text mode, stdout and stderr captured unless given). With ``check`` a
    non-zero exit fails the test, showing the command's output.
    """

    def run(cmd: Sequence[str], timeout_s: float = 30.0, check: bool = True,
            **kwargs) -> subprocess.CompletedProcess[str]:
        kwargs.setdefault("stdout", subprocess.PIPE)
        kwargs.setdefault("stderr", subprocess.PIPE)
        kwargs.setdefault("stdin", subprocess.DEVNULL)
        try:
            proc = subprocess.run(list(cmd), text=True, timeout=timeout_s, **kwargs)
        except subprocess.TimeoutExpired as exc:
            pytest.fail(f"{cmd!r} did not finish within {timeout_s} s\n"
                        f"stdout: {exc.stdout!r}\nstderr: {exc.stderr!r}", pytrace=False)
        if check and proc.returncode != 0:
            pytest.fail(f"{cmd!r} exited {proc.returncode}\n"
                        f"stdout: {proc.stdout}\nstderr: {proc.stderr}", pytrace=False)
        return proc

    return run


SpawnProcess = Callable[..., subprocess.Popen[str]]


@pytest.fixture
def spawn_process() -> Iterator[SpawnProcess]:
    """Start background commands that are stopped when the test ends.

    ``spawn_process(cmd, **popen_kwargs)`` returns the Popen (text mode, stdin /dev/null). At
    teardown each still-running process gets SIGTERM, then SIGKILL after 5 s.
    """
    group = ProcessGroup(kill_after_s=5.0)
    yield group.spawn
    group.close()
