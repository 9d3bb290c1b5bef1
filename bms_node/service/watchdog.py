"""Input freshness and watchdog publishing, shared by the single-cell and the pack node.

Samples publish as they are stepped; once they lapse (1.5 watchdog periods), every tick
publishes (at most one publication per 0.75 period, so a tick right after a sample adds no
extra cycle). After ``stale_timeout_s`` without a valid sample the input is stale (invalid
if frames arrived but were rejected meanwhile); the first valid sample ends it. Times are
monotonic seconds, the node's ``now_s``.
"""

from __future__ import annotations

import logging

from bms_node.service.config import TimingConfig


class InputWatch:
    """The watchdog state of one node; the node logs through ``log``."""

    def __init__(self, timing: TimingConfig, start_s: float, log: logging.Logger) -> None:
        self.timing = timing
        self.log = log
        self.last_valid_s = start_s  # the last valid sample (the start before one)
        self.last_publish_s = start_s
        self.rejected_since_valid = False  # frames rejected since the last valid sample
        self.stale = False
        self.tick_publishing = True  # no samples: every tick publishes

    def valid(self, now_s: float) -> None:
        """A valid sample arrived at ``now_s``."""
        if self.stale:
            self.log.info("input back after %.1f s", now_s - self.last_valid_s)
            self.stale = False
        self.last_valid_s = now_s
        self.rejected_since_valid = False

    def tick(self, now_s: float) -> bool | None:
        """A watchdog tick: None if no publication is due; else whether the input is stale
        (the first stale tick is logged)."""
        lapse = (0.75 if self.tick_publishing else 1.5) * self.timing.watchdog_period_s
        if now_s - self.last_publish_s < lapse:
            return None
        stale = now_s - self.last_valid_s > self.timing.stale_timeout_s
        if stale and not self.stale:
            self.log.warning("no valid input sample for %.2f s: status input %s",
                             now_s - self.last_valid_s,
                             "invalid" if self.rejected_since_valid else "stale")
        self.stale = self.stale or stale
        return stale
