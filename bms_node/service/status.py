"""Estimator status: the rules that choose the BMS_SOC.Status value each cycle."""

from __future__ import annotations

from dataclasses import dataclass

from bms_node.can.codec import Status

__all__ = ["Status", "StatusLogic"]


@dataclass
class StatusLogic:
    """Chooses the status from what the service knows, with hysteresis on convergence.

    Priority: fault > auth failure > input invalid / input stale > input conflict > input
    invalid (cells) > initializing > model mismatch > tracking / converging.

    - ``FAULT``: the last estimator step failed (exception or non-finite output).
    - ``AUTH_FAILURE``: ``auth_failure`` is set (:class:`bms_node.service.auth.AuthGate`
      sets it while a burst of unauthenticated, forged or replayed frames holds its alarm).
    - ``INPUT_INVALID``: no valid sample for ``stale_timeout_s`` but frames on the
      input ID arrived and were rejected in that time.
    - ``INPUT_STALE``: no valid sample for ``stale_timeout_s`` and nothing else arrived.
    - ``INPUT_INVALID`` too (``invalid``): samples come, but some of their cell voltages
      were recently rejected or a cell has none (a pack's checks, :mod:`.samples`); a
      conflict explains those, so it comes first.
    - ``INPUT_CONFLICT``: recently more frames on the input ID than one pack sends (a
      second sender, or faster than ``timing.max_pace``); samples are still used.
    - ``INITIALIZING``: no sample accepted yet.
    - ``MODEL_MISMATCH``: the estimator reports more model error than its model allows for
      (its ``model_mismatch_v`` > 0); tracking is earned anew afterwards.
    - ``TRACKING`` once SOC 1σ ≤ ``tracking_soc_std``; back to ``CONVERGING`` only above
      twice that.
    """

    tracking_soc_std: float
    _tracking: bool = False
    auth_failure: bool = False

    def update(self, *, fault: bool, stale: bool, rejected_while_stale: bool,
               initialized: bool, soc_std: float, mismatch: bool = False,
               conflict: bool = False, invalid: bool = False) -> Status:
        """Return this cycle's status."""
        if fault:
            return Status.FAULT
        if self.auth_failure:
            return Status.AUTH_FAILURE
        if stale:
            return Status.INPUT_INVALID if rejected_while_stale else Status.INPUT_STALE
        if conflict:
            return Status.INPUT_CONFLICT
        if invalid:
            return Status.INPUT_INVALID
        if not initialized:
            return Status.INITIALIZING
        if mismatch:
            self._tracking = False
            return Status.MODEL_MISMATCH
        if self._tracking and soc_std > 2.0 * self.tracking_soc_std:
            self._tracking = False
        elif not self._tracking and soc_std <= self.tracking_soc_std:
            self._tracking = True
        return Status.TRACKING if self._tracking else Status.CONVERGING
