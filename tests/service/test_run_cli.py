"""``bms-node run`` exits with a clear message before touching the bus on bad input."""

import logging

import pytest

from bms_node.cli import main


@pytest.fixture(autouse=True)
def restore_logging():
    """``bms-node run`` configures the bms_node logger; undo it for the other tests."""
    logger = logging.getLogger("bms_node")
    saved = logger.handlers[:], logger.level, logger.propagate
    yield
    logger.handlers[:], logger.level, logger.propagate = saved


@pytest.mark.parametrize(("argv", "status", "words"), [
    (["--config", "/nonexistent/node.yaml"], 78, "/nonexistent/node.yaml: no such file"),
    (["--initial-soc", "2"], 78, "key 'initial_soc': must be in [0, 1]"),
    (["--estimator", "nope", "--interface", "virtual"], 78, "known names: "),
    (["--interface", "nosuch"], 1, 'bus nosuch vcan0: Unknown interface type "nosuch"'),
])
def test_errors(argv, status, words, capsys):
    assert main(["run", *argv]) == status
    assert words in capsys.readouterr().err
