"""Single-cell SOC estimator: EKF (one Gaussian) or EKPF (M particles, each an EKF).

:class:`Estimator` is fed one measurement at a time (current in A, charge > 0; voltage in V;
``dt_s`` from the measurement's own time base) and returns an :class:`Estimate`. It keeps
the previous sample's current for the improved-Euler step (Eqs. 8–10) and the wp tracker
(Eq. 6) for the DPR model. No clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bms_node.estimation import gaussian, resampling
from bms_node.estimation.config import EstimatorConfig
from bms_node.estimation.gaussian import P00, P01, P11, SOC, UP, ModelTables
from bms_node.model.params import CellParams
from bms_node.model.wp import WpTracker

SNAPSHOT_VERSION = 1
MAX_SUBSTEP_S = 1.0
MAX_DT_S = 3600.0
LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class Estimate:
    """Filter output after one sample.

    :param soc: state of charge, fraction in [0, 1] (weighted mean over particles).
    :param soc_std: 1σ SOC uncertainty (mixture: particle covariances plus spread).
    :param up_v: polarization voltage Up in V.
    :param wp: DPR polarization weight in [0, 1] (0 for Thevenin).
    :param rp_ohm: polarization resistance used in the step, Ω.
    :param voltage_pred_v: predicted terminal voltage before the correction, V.
    :param innovation_v: measured minus predicted voltage, V (NaN after ``predict_only``).
    """

    soc: float
    soc_std: float
    up_v: float
    wp: float
    rp_ohm: float
    voltage_pred_v: float
    innovation_v: float


class Estimator:
    """EKF/EKPF over the DPR or Thevenin model of one cell (see module docstring)."""

    def __init__(self, config: EstimatorConfig, cell: CellParams, soc0: float | None = None,
                 seed: int | None = None) -> None:
        self.config = config
        self.cell = cell
        self._tables = ModelTables(cell, config.model)
        self._particles = config.particles
        self._count = config.particles.count if config.particles else 1
        self._rng = np.random.default_rng(config.seed if seed is None else seed)
        self._state = np.zeros((5, self._count))
        self._log_w = np.full(self._count, -math.log(self._count))
        self._tracker = (WpTracker(cell.wp_law, cell.capacity_ah)
                         if config.model == "dpr" else None)
        self._previous_current_a: float | None = None
        self._transient_a = 0.0
        self._resamples = 0
        start = config.soc0 if soc0 is None else soc0
        if not 0.0 <= start <= 1.0:
            raise ValueError(f"initial SOC {start!r} outside [0, 1]")
        self._draw(start, config.soc0_std, config.up0_v, config.up0_std_v)
        self.last: Estimate | None = None

    # -- public API ---------------------------------------------------------------------

    @property
    def particle_count(self) -> int:
        """Number of particles (1 for the EKF)."""
        return self._count

    @property
    def resample_count(self) -> int:
        """How many times the particle cloud was resampled."""
        return self._resamples

    def step(self, current_a: float, voltage_v: float, dt_s: float) -> Estimate:
        """Time update over ``dt_s`` to this sample, then correct with its voltage."""
        current_a, dt_s = self._check_inputs(current_a, dt_s)
        voltage_v = float(voltage_v)
        if not math.isfinite(voltage_v):
            raise ValueError(f"voltage_v must be finite, got {voltage_v!r}")
        return self._advance(current_a, dt_s, voltage_v)

    def predict_only(self, current_a: float, dt_s: float) -> Estimate:
        """Time update without a measurement (stale or invalid voltage): σ grows."""
        current_a, dt_s = self._check_inputs(current_a, dt_s)
        return self._advance(current_a, dt_s, None)

    def init_from_voltage(self, voltage_v: float) -> Estimate:
        """Restart from the OCV table after rest: SOC = Uocv⁻¹(voltage), Up = 0.

        The SOC σ is ``rest_voltage_std_v`` divided by the OCV slope there (large on the
        flat plateau), capped at the configured initial σ.
        """
        voltage_v = float(voltage_v)
        if not math.isfinite(voltage_v):
            raise ValueError(f"voltage_v must be finite, got {voltage_v!r}")
        t = self._tables
        soc = float(np.interp(voltage_v, t.ocv, t.soc_axis))
        _, slope = t.output(np.array([soc]), 0.0)
        std = self.config.rest_voltage_std_v / max(float(slope[0]), 1e-9)
        std = min(max(std, 1e-3), self.config.soc0_std)
        self._draw(soc, std, 0.0, self.config.up0_std_v)
        self._log_w[:] = -math.log(self._count)
        rp_ohm = float(np.interp(soc, t.soc_axis, t.rpt))
        self.last = self._estimate(rp_ohm, voltage_v, np.nan)
        return self.last

    def snapshot(self) -> dict[str, Any]:
        """JSON-serializable state that :meth:`restore` resumes exactly."""
        return {
            "version": SNAPSHOT_VERSION,
            "config": self.config.name,
            "model": self.config.model,
            "particles": self._count,
            "state": self._state.tolist(),
            "log_weights": self._log_w.tolist(),
            "previous_current_a": self._previous_current_a,
            "transient_a": self._transient_a,
            "resamples": self._resamples,
            "wp_tracker": None if self._tracker is None else self._tracker.state(),
            "rng": self._rng.bit_generator.state,
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Resume from :meth:`snapshot` output; raises ValueError (state unchanged) if the
        snapshot does not fit this estimator or is malformed."""
        def bad(message: str) -> ValueError:
            return ValueError(f"estimator snapshot: {message}")

        try:
            if snapshot["version"] != SNAPSHOT_VERSION:
                raise bad(f"version {snapshot['version']!r}, expected {SNAPSHOT_VERSION}")
            if snapshot["model"] != self.config.model or snapshot["particles"] != self._count:
                raise bad(f"made for model {snapshot['model']!r} with {snapshot['particles']!r} "
                          f"particles, this estimator is {self.config.model!r} with "
                          f"{self._count}")
            state = np.array(snapshot["state"], dtype=float)
            log_w = np.array(snapshot["log_weights"], dtype=float)
            prev = snapshot["previous_current_a"]
            prev = None if prev is None else float(prev)
            transient = float(snapshot["transient_a"])
            resamples = int(snapshot["resamples"])
            rng = np.random.default_rng()
            rng.bit_generator.state = snapshot["rng"]
            tracker_state = snapshot["wp_tracker"]
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith("estimator snapshot"):
                raise
            raise bad(f"malformed ({exc!r})") from None
        if state.shape != (5, self._count) or log_w.shape != (self._count,):
            raise bad(f"state shape {state.shape} / weights {log_w.shape}, expected "
                      f"(5, {self._count}) / ({self._count},)")
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(log_w))):
            raise bad("non-finite values")
        if np.any((state[SOC] < 0) | (state[SOC] > 1)):
            raise bad("SOC outside [0, 1]")
        if np.any(state[P00] <= 0) or np.any(state[P11] <= 0) or np.any(
                state[P01] ** 2 >= state[P00] * state[P11]):
            raise bad("covariance not positive definite")
        tracker = None
        if self._tracker is not None:
            if tracker_state is None:
                raise bad("missing wp_tracker state for the DPR model")
            tracker = WpTracker(self.cell.wp_law, self.cell.capacity_ah)
            tracker.set_state(tracker_state)
        self._state, self._log_w, self._rng = state, log_w, rng
        self._previous_current_a, self._transient_a = prev, transient
        self._resamples, self._tracker = resamples, tracker

    # -- internals ------------------------------------------------------------------------

    def _check_inputs(self, current_a: float, dt_s: float) -> tuple[float, float]:
        current_a, dt_s = float(current_a), float(dt_s)
        if not math.isfinite(current_a):
            raise ValueError(f"current_a must be finite, got {current_a!r}")
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= MAX_DT_S):
            raise ValueError(f"dt_s must be in (0, {MAX_DT_S}] s, got {dt_s!r}")
        return current_a, dt_s

    def _draw(self, soc: float, soc_std: float, up_v: float, up_std_v: float) -> None:
        """Place the particles: spread share of the variance in the cloud, rest in each P."""
        s = self._state
        if self._particles is None or self._count == 1:
            s[SOC], s[UP], s[P00], s[P01], s[P11] = soc, up_v, soc_std**2, 0.0, up_std_v**2
            return
        spread = self._particles.initial_spread
        z = self._rng.standard_normal((2, self._count))
        s[SOC] = np.clip(soc + math.sqrt(spread) * soc_std * z[0], 0.0, 1.0)
        s[UP] = up_v + math.sqrt(spread) * up_std_v * z[1]
        s[P00] = (1.0 - spread) * soc_std**2
        s[P01] = 0.0
        s[P11] = (1.0 - spread) * up_std_v**2

    def _advance(self, current_a: float, dt_s: float, voltage_v: float | None) -> Estimate:
        cfg = self.config
        previous = current_a if self._previous_current_a is None else self._previous_current_a
        wp = 0.0 if self._tracker is None else self._tracker.wp
        state = self._state.copy()  # commit only at the end: a failure leaves state intact
        prior_w = self._weights()
        substeps = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
        h = dt_s / substeps
        q_soc = (cfg.soc_var_per_s + cfg.soc_var_per_as * abs(current_a)) * h
        q_up = cfg.up_var_v2_per_s * h
        for n in range(substeps):
            i0 = previous + (current_a - previous) * n / substeps
            i1 = previous + (current_a - previous) * (n + 1) / substeps
            rp = gaussian.time_update(state, self._tables, i0, i1, h, wp, q_soc, q_up)
        transient = (self._transient_a * math.exp(-dt_s / cfg.transient_tau_s)
                     + abs(current_a - previous))
        log_w = self._log_w
        if voltage_v is None:
            predicted, _ = self._tables.output(state[SOC], current_a)
            predicted = predicted + state[UP]
            innovation = np.full(self._count, np.nan)
        else:
            r_v2 = (cfg.voltage_std_v**2 + (cfg.current_ohm * current_a) ** 2
                    + (cfg.transient_ohm * transient) ** 2)
            prior = state.copy() if self._particles is not None else None
            predicted, s_var, r_used = gaussian.measurement_update(
                state, self._tables, current_a, voltage_v, r_v2, cfg.gate_sigma)
            innovation = voltage_v - predicted
            if self._particles is not None:
                state, log_w = self._reweight(prior, state, log_w, current_a, voltage_v,
                                              innovation, s_var, r_used)
        if not np.all(np.isfinite(state)):
            raise FloatingPointError("estimator produced non-finite state; step discarded")
        self._state, self._log_w = state, log_w
        self._previous_current_a = current_a
        self._transient_a = transient
        if self._tracker is not None:
            self._tracker.update(current_a, dt_s)
        rp_mean = float(np.dot(prior_w, rp))
        self.last = self._estimate(rp_mean, float(np.dot(prior_w, predicted)),
                                   float(np.dot(prior_w, innovation)))
        return self.last

    def _weights(self) -> np.ndarray:
        return resampling.normalize_log_weights(self._log_w)

    def _reweight(self, prior: np.ndarray, post: np.ndarray, log_w: np.ndarray,
                  current_a: float, voltage_v: float, innovation: np.ndarray,
                  s_var: np.ndarray, r_used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """EKPF: sample from each particle's EKF posterior, weight, resample if needed."""
        part = self._particles
        assert part is not None
        scale = part.proposal_scale
        q_p = r_used + part.likelihood_std_v**2
        if scale > 0.0:
            mean_soc, mean_up = post[SOC].copy(), post[UP].copy()
            l00 = np.sqrt(post[P00])
            l10 = post[P01] / l00
            l11 = np.sqrt(np.maximum(post[P11] - l10 * l10, 0.0))
            z = self._rng.standard_normal((2, self._count))
            post[SOC] = np.clip(mean_soc + scale * l00 * z[0], 0.0, 1.0)
            post[UP] = mean_up + scale * (l10 * z[0] + l11 * z[1])
            value, _ = self._tables.output(post[SOC], current_a)
            residual = voltage_v - value - post[UP]
            log_lik = -0.5 * residual * residual / q_p - 0.5 * np.log(q_p)
            if part.weighting == "full":
                log_prior = _log_normal2(post[SOC] - prior[SOC], post[UP] - prior[UP],
                                         prior[P00], prior[P01], prior[P11])
                log_proposal = _log_normal2(
                    post[SOC] - mean_soc, post[UP] - mean_up, scale**2 * post[P00],
                    scale**2 * post[P01], scale**2 * post[P11])
                log_w = log_w + log_lik + log_prior - log_proposal
            else:
                log_w = log_lik
        elif part.weighting == "full":
            # Proposal = the EKF mean itself: prior × likelihood / proposal integrates to the
            # predictive likelihood N(y; ŷ⁻, S) (the Gaussian-sum weight).
            q_s = s_var + part.likelihood_std_v**2
            log_w = log_w - 0.5 * innovation * innovation / q_s - 0.5 * np.log(q_s)
        else:
            value, _ = self._tables.output(post[SOC], current_a)
            residual = voltage_v - value - post[UP]
            log_w = -0.5 * residual * residual / q_p - 0.5 * np.log(q_p)
        log_w = log_w - np.max(log_w)
        weights = resampling.normalize_log_weights(log_w)
        if resampling.effective_sample_size(weights) < part.resample_threshold * self._count:
            index = resampling.systematic_resample(weights, float(self._rng.random()))
            post = post[:, index]
            log_w = np.full(self._count, -math.log(self._count))
            self._resamples += 1
        return post, log_w

    def _estimate(self, rp_ohm: float, voltage_pred_v: float,
                  innovation_v: float) -> Estimate:
        w = self._weights()
        s = self._state
        soc = float(np.dot(w, s[SOC]))
        spread = s[SOC] - soc
        var = float(np.dot(w, s[P00] + spread * spread))
        return Estimate(
            soc=min(max(soc, 0.0), 1.0), soc_std=math.sqrt(max(var, 0.0)),
            up_v=float(np.dot(w, s[UP])),
            wp=0.0 if self._tracker is None else self._tracker.wp,
            rp_ohm=rp_ohm,
            voltage_pred_v=voltage_pred_v, innovation_v=innovation_v,
        )


def _log_normal2(d0: np.ndarray, d1: np.ndarray, p00: np.ndarray, p01: np.ndarray,
                 p11: np.ndarray) -> np.ndarray:
    """log N(d; 0, P) for 2-vectors d = (d0, d1) and P = [[p00, p01], [p01, p11]]."""
    det = np.maximum(p00 * p11 - p01 * p01, 1e-300)
    quad = (p11 * d0 * d0 - 2.0 * p01 * d0 * d1 + p00 * d1 * d1) / det
    return -0.5 * quad - 0.5 * np.log(det) - LOG_2PI
