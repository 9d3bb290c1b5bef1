"""Journald-friendly log lines and rate-limited warnings."""

import logging

from bms_node.service.logs import JournalFormatter, RateLimitedLog


def record(level, msg):
    return logging.LogRecord("bms_node.x", level, __file__, 1, msg, None, None)


def test_journal_prefixes_are_syslog_priorities():
    fmt = JournalFormatter("%(message)s")
    assert fmt.format(record(logging.INFO, "hello")) == "<6>bms_node.x: hello"
    assert fmt.format(record(logging.WARNING, "w")) == "<4>bms_node.x: w"
    assert fmt.format(record(logging.ERROR, "e")).startswith("<3>")


def test_rate_limited_log_summarises_suppressed_events(caplog):
    now = [0.0]
    limited = RateLimitedLog(logging.getLogger("tests.rate_limited"), 10.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="tests.rate_limited"):
        for t in (0.0, 1.0, 2.0, 3.0, 12.0):
            now[0] = t
            limited.warning("crc", f"bad crc at {t}")
        limited.warning("dlc", "bad length")
    assert [r.getMessage() for r in caplog.records] == [
        "bad crc at 0.0", "bad crc at 12.0 (3 more crc events in the last 12 s)", "bad length"]
