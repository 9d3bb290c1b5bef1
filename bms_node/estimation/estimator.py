"""Single-cell SOC estimator: EKF (one Gaussian) or EKPF (M particles, each an EKF).

:class:`Estimator` is fed one measurement at a time (current in A, charge > 0; voltage in V;
``dt_s`` from the measurement's own time base) and returns an :class:`Estimate`. It keeps
the previous sample's current for the improved-Euler step (Eqs. 8–10) and the wp tracker
(Eq. 6) for the DPR model. With ``rest_check`` configured it also checks the estimate at
every rest against the rested voltage (:mod:`.rest`): a contradicted SOC restarts on the
voltage's range, one the voltage says more about is conditioned on it; the step's
:class:`Estimate` carries the verdict. No clocks, no I/O. State layout: :mod:`.gaussian`.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from bms_node.estimation import gaussian, noise, resampling
from bms_node.estimation.config import SPLIT_PASSES, EstimatorConfig, ParticleConfig
from bms_node.estimation.gaussian import (
    BIAS,
    P00,
    P01,
    P02,
    P11,
    P12,
    P22,
    ROWS,
    SOC,
    UP,
    ModelTables,
)
from bms_node.estimation.ohmic import OhmicTracker
from bms_node.estimation.rest import NARROW, RESTART, RestCheck, RestVerdict, RestVerdicts
from bms_node.model import slow
from bms_node.model.params import CellParams
from bms_node.model.wp import WpTracker

SNAPSHOT_VERSION = 1
MAX_SUBSTEP_S = 1.0
MAX_DT_S = 3600.0
LOG_2PI = math.log(2.0 * math.pi)
TINY_STD = 1e-150  # stands in for a zero Cholesky pivot (a state with no variance)
UNIFORM_SOC_VAR = 1.0 / 12.0  # SOC uniform on [0, 1]: knowing nothing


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
    :param model_mismatch_v: how far the voltage bias estimate lies beyond what the model
        allows for (``mismatch_bias_sigma`` × ``bias_std_v``), V; 0 while the voltage is
        consistent with the model; with online ohmic tracking at least
        |``rb_scale`` − 1|·Rp·|I| (the polarization error a cell with a moved resistance
        may have). When > 0, ``soc_std`` includes the farthest SOC shift whose OCV change
        stays within it (capped at the σ of a uniform SOC, 1/√12).
    :param rb_scale: factor on the cell file's Rb from online ohmic tracking (1 without).
    :param rest: the rest check made before this sample's update (None: none was due);
        its outcome ``restart`` has restarted the SOC on its ``soc_band``, ``narrow`` has
        conditioned it on that band (:func:`act_on_rest`).
    """

    soc: float
    soc_std: float
    up_v: float
    wp: float
    rp_ohm: float
    voltage_pred_v: float
    innovation_v: float
    model_mismatch_v: float = 0.0
    rb_scale: float = 1.0
    rest: RestVerdict | None = None


class Estimator:
    """EKF/EKPF over the DPR or Thevenin model of one cell (see module docstring)."""

    def __init__(self, config: EstimatorConfig, cell: CellParams, soc0: float | None = None,
                 seed: int | None = None) -> None:
        config = noise.resolve(config, cell)
        self.config = config
        self.cell = cell
        self._noise = noise.SlowError(config, cell)
        self._tables = ModelTables(cell, config.model)
        self._cell_id = cell_fingerprint(cell)
        self._particles = config.particles
        self._count = config.particles.count if config.particles else 1
        self._rng = np.random.default_rng(config.seed if seed is None else seed)
        self._state = np.zeros((ROWS, self._count))
        self._log_w, self._w = equal_weights(self._count)
        self._tracker = (WpTracker(cell.wp_law, cell.capacity_ah)
                         if config.model == "dpr" else None)
        self._ohmic = (OhmicTracker(config.ohmic, cell.rb_step_ratio)
                       if config.ohmic is not None else None)
        self._previous_current_a: float | None = None
        self._transient_a = 0.0
        self._slow_v = 0.0  # the cell file's slow branch voltage (V), if it has one
        self._excess = [0.0, 0.0]  # smoothed innovation² and innovation variance S (V²)
        self._resamples = 0
        self._rest = RestCheck(config.rest, cell) if config.rest is not None else None
        start = config.soc0 if soc0 is None else soc0
        if not 0.0 <= start <= 1.0:
            raise ValueError(f"initial SOC {start!r} outside [0, 1]")
        self._draw(start, config.soc0_std, config.up0_v)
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
        """Time update over ``dt_s`` to this sample, then correct with its voltage (after
        the rest check, if one is due)."""
        current_a, dt_s = self._check_inputs(current_a, dt_s)
        voltage_v = float(voltage_v)
        if not math.isfinite(voltage_v):
            raise ValueError(f"voltage_v must be finite, got {voltage_v!r}")
        slow_v = slow_after(self.cell, self._slow_v, self._previous_current_a, current_a, dt_s)
        voltage_v -= slow_v  # the rest of the model sees the cell without its slow branch
        verdict = None
        if (self._rest is not None and self._rest.observe(current_a, voltage_v, dt_s)
                and self.last is not None):
            verdicts = self._rest.judge(self.last.soc, self.last.soc_std)
            if verdicts is not None:
                state, w, log_w = act_on_rest(
                    self._state.reshape(ROWS, 1, self._count), self._w.reshape(1, -1),
                    verdicts, uniform_count(self._particles) if self._particles else 0,
                    self.config.bias0_std_v)
                self._state, self._w, self._log_w = (state.reshape(ROWS, self._count), w[0],
                                                     log_w[0])
                verdict = verdicts.cell(0)
        out = self._advance(current_a, dt_s, voltage_v)
        self._slow_v = slow_v
        if verdict is not None or slow_v:
            self.last = out = replace(out, rest=verdict,
                                      voltage_pred_v=out.voltage_pred_v + slow_v)
        return out

    def predict_only(self, current_a: float, dt_s: float) -> Estimate:
        """Time update without a measurement (stale or invalid voltage): σ grows."""
        current_a, dt_s = self._check_inputs(current_a, dt_s)
        slow_v = slow_after(self.cell, self._slow_v, self._previous_current_a, current_a, dt_s)
        if self._rest is not None:
            self._rest.follow(current_a, dt_s)
        out = self._advance(current_a, dt_s, None)
        self._slow_v = slow_v
        return out

    def init_from_voltage(self, voltage_v: float) -> Estimate:
        """Restart knowing only that the next :meth:`step` brings this voltage (V).

        With the exact-moment update (``quadrature_soc_std`` set) the filter restarts from
        its configured wide prior (SOC ``initial.soc`` ± ``initial.soc_std``, Up and bias
        unknown as at the start) and leaves the SOC to the sample's own update, which
        takes the current and an unknown polarization into account (a start under load
        is not a rest). Otherwise (tangent update) SOC = Uocv⁻¹(voltage), Up = 0, as after
        rest, with σ ``rest_voltage_std_v`` divided by the OCV slope there (large on the
        flat plateau), capped at the configured initial σ.
        """
        voltage_v = float(voltage_v)
        if not math.isfinite(voltage_v):
            raise ValueError(f"voltage_v must be finite, got {voltage_v!r}")
        t, cfg = self._tables, self.config
        if cfg.quadrature_soc_std is not None:
            soc, std, up_v = cfg.soc0, cfg.soc0_std, cfg.up0_v
        else:
            soc = float(np.interp(voltage_v, t.ocv, t.soc_axis))
            _, slope = t.output(np.array([soc]), 0.0)
            std = cfg.rest_voltage_std_v / max(float(slope[0]), 1e-9)
            std, up_v = min(max(std, 1e-3), cfg.soc0_std), 0.0
        self._draw(soc, std, up_v)
        self._log_w, self._w = equal_weights(self._count)
        self._transient_a = 0.0
        self._excess = [0.0, 0.0]
        self._slow_v = 0.0  # its history is unknown: the bias state covers what is left
        if self._ohmic is not None:
            self._ohmic.gap()
        if self._rest is not None:
            self._rest.forget()
        rp_ohm = float(np.interp(soc, t.soc_axis, t.rpt))
        self.last = self._estimate(rp_ohm, voltage_v, np.nan)
        return self.last

    def widen_soc(self, extra_std: float) -> None:
        """Widen the SOC by ``extra_std`` (1σ, SOC fraction): it may have moved by that much
        unobserved (e.g. while the daemon was off). Split as :meth:`_draw` splits the start
        σ: ``initial_spread`` of the variance moves the particles (random shifts, clipped
        to [0, 1]), the rest is added to each particle's SOC variance; Up and bias are
        kept. Unclipped, the mixture's SOC variance grows by ``extra_std``². A rest in
        progress is broken (the time in between was not observed)."""
        extra_std = float(extra_std)
        if not (math.isfinite(extra_std) and extra_std >= 0.0):
            raise ValueError(f"extra_std must be finite and >= 0, got {extra_std!r}")
        s = self._state
        spread = self._particles.initial_spread if self._particles and self._count > 1 else 0.0
        if spread > 0.0:
            shift = math.sqrt(spread) * extra_std * self._rng.standard_normal(self._count)
            s[SOC] = np.clip(s[SOC] + shift, 0.0, 1.0)
        s[P00] += (1.0 - spread) * extra_std * extra_std
        if self._rest is not None:
            self._rest.forget()

    def restrict_soc(self, soc_low: float, soc_high: float) -> None:
        """Only SOC in [``soc_low``, ``soc_high``] (fractions) is possible now (e.g. a rested
        voltage said so): the SOC is restarted uniform on that band — particles evenly over
        it with equal weights, each with the variance of its share (one Gaussian: the band's
        mean and variance) and no SOC correlations; Up is kept, the bias restarts at 0 with
        σ ``initial.bias_std_v`` (what it held explained the old SOC)."""
        soc_low, soc_high = float(soc_low), float(soc_high)
        if not (0.0 <= soc_low <= soc_high <= 1.0):
            raise ValueError(f"SOC band [{soc_low!r}, {soc_high!r}] is not inside [0, 1]")
        self._state = uniform_on_band(
            self._state.reshape(ROWS, 1, self._count), np.array([0]), np.array([soc_low]),
            np.array([soc_high]), self.config.bias0_std_v).reshape(ROWS, self._count)
        self._log_w, self._w = equal_weights(self._count)

    def snapshot(self) -> dict[str, Any]:
        """JSON-serializable state that :meth:`restore` resumes exactly."""
        return {
            "version": SNAPSHOT_VERSION,
            "config": self.config.name,
            "cell": self._cell_id,
            "cell_name": self.cell.name,
            "model": self.config.model,
            "particles": self._count,
            "state": self._state.tolist(),
            "log_weights": self._log_w.tolist(),
            "previous_current_a": self._previous_current_a,
            "transient_a": self._transient_a,
            "excess_v2": list(self._excess),
            "slow_v": self._slow_v,
            "resamples": self._resamples,
            "wp_tracker": None if self._tracker is None else self._tracker.state(),
            "ohmic_tracker": None if self._ohmic is None else self._ohmic.state(),
            "rest_check": None if self._rest is None else self._rest.state(),
            "slow_error": self._noise.state(),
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
            excess = [float(v) for v in snapshot["excess_v2"]]
            if len(excess) != 2:
                raise bad("excess_v2 must hold 2 numbers")
            slow_v = float(snapshot.get("slow_v", 0.0))  # absent in older state files
            if not math.isfinite(slow_v):
                raise bad(f"slow_v not finite: {slow_v!r}")
            resamples = int(snapshot["resamples"])
            rng = np.random.default_rng()
            rng.bit_generator.state = snapshot["rng"]
            tracker_state = snapshot["wp_tracker"]
            ohmic_state = snapshot.get("ohmic_tracker")  # absent in older state files
            cell_id = snapshot.get("cell", self._cell_id)  # absent in older state files
            if cell_id != self._cell_id:
                raise bad(f"made for another cell ({snapshot.get('cell_name')!r}, parameters "
                          f"{cell_id}); this estimator runs {self.cell.name!r} ({self._cell_id})")
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith("estimator snapshot"):
                raise
            raise bad(f"malformed ({exc!r})") from None
        if state.shape != (ROWS, self._count) or log_w.shape != (self._count,):
            raise bad(f"state shape {state.shape} / weights {log_w.shape}, expected "
                      f"({ROWS}, {self._count}) / ({self._count},)")
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(log_w))):
            raise bad("non-finite values")
        if np.any((state[SOC] < 0) | (state[SOC] > 1)):
            raise bad("SOC outside [0, 1]")
        if not _positive_semidefinite(state):
            raise bad("covariance not positive definite")
        tracker = None
        if self._tracker is not None:
            if tracker_state is None:
                raise bad("missing wp_tracker state for the DPR model")
            tracker = WpTracker(self.cell.wp_law, self.cell.capacity_ah)
            tracker.set_state(tracker_state)
        ohmic = self._ohmic
        if ohmic is not None and ohmic_state is not None:
            ohmic = OhmicTracker(ohmic.settings, ohmic.reference)
            try:
                ohmic.set_state(ohmic_state)
            except ValueError as exc:
                raise bad(str(exc)) from None
        rest = self._rest
        if rest is not None:
            rest = RestCheck(rest.settings, self.cell)
            if snapshot.get("rest_check") is not None:  # absent in older state files
                try:
                    rest.set_state(snapshot["rest_check"])
                except ValueError as exc:
                    raise bad(str(exc)) from None
        slow_error = noise.SlowError(self.config, self.cell)
        if snapshot.get("slow_error") is not None:  # absent in older state files
            try:
                slow_error.set_state(snapshot["slow_error"])
            except ValueError as exc:
                raise bad(str(exc)) from None
        self._noise = slow_error
        self._state, self._log_w, self._rng = state, log_w, rng
        self._w = resampling.normalize_log_weights(log_w)
        self._previous_current_a, self._transient_a = prev, transient
        self._excess = excess
        self._slow_v = slow_v
        self._resamples, self._tracker = resamples, tracker
        self._ohmic = ohmic
        self._rest = rest
        self._tables.rb_scale = 1.0 if ohmic is None else ohmic.scale

    # -- internals ------------------------------------------------------------------------

    def _check_inputs(self, current_a: float, dt_s: float) -> tuple[float, float]:
        current_a, dt_s = float(current_a), float(dt_s)
        if not math.isfinite(current_a):
            raise ValueError(f"current_a must be finite, got {current_a!r}")
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= MAX_DT_S):
            raise ValueError(f"dt_s must be in (0, {MAX_DT_S}] s, got {dt_s!r}")
        return current_a, dt_s

    def _draw(self, soc: float, soc_std: float, up_v: float) -> None:
        """Place the particles: ``initial_spread`` of the SOC and Up variance in the cloud,
        the rest in each particle's covariance; a share ``initial_uniform`` of them evenly
        over [0, 1] instead (the start may be wrong by anything); the bias starts at 0 with
        σ ``initial.bias_std_v`` and grows toward its stationary σ by its process noise."""
        cfg, s = self.config, self._state
        spread = self._particles.initial_spread if self._particles and self._count > 1 else 0.0
        s[:] = 0.0
        s[SOC], s[UP] = soc, up_v
        if spread > 0.0:
            z = self._rng.standard_normal((2, self._count))
            s[SOC] = np.clip(soc + math.sqrt(spread) * soc_std * z[0], 0.0, 1.0)
            s[UP] = up_v + math.sqrt(spread) * cfg.up0_std_v * z[1]
            assert self._particles is not None  # spread > 0 only with particles
            even = uniform_count(self._particles)
            s[SOC, :even] = (np.arange(even) + 0.5) / max(even, 1)
        s[P00] = (1.0 - spread) * soc_std**2
        s[P11] = (1.0 - spread) * cfg.up0_std_v**2
        s[P22] = cfg.bias0_std_v**2  # with the cell file's model error: set at the first step
        self._noise.restart()

    def _advance(self, current_a: float, dt_s: float, voltage_v: float | None) -> Estimate:
        cfg = self.config
        previous = current_a if self._previous_current_a is None else self._previous_current_a
        wp = 0.0 if self._tracker is None else self._tracker.wp
        state = self._state.copy()  # commit only at the end: a failure leaves state intact
        prior_w = self._w
        if self._count > 1 and self._particles is not None and self._particles.shared_impedance:
            self._tables.impedance_soc = float(prior_w.dot(state[SOC]))
        bias_std: float | None = None
        rise = 0.0
        if self._noise.varies:
            if not self._noise.started:
                state[P22] = self._noise.start_std(state[SOC], current_a) ** 2
                state[P02] = state[P12] = 0.0
            std, rises = self._noise.step(current_a, dt_s, float(prior_w.dot(state[SOC])),
                                          float(prior_w.dot(state[BIAS])))
            bias_std, rise = float(std[0]), float(rises[0])
        rp = time_update_over(state, self._tables, cfg, previous, current_a, dt_s, wp,
                              self.cell.capacity_c,
                              max(0.0, self._excess[0] - self._excess[1]), bias_std, rise,
                              self._noise.cap_std_v)
        transient = (self._transient_a * math.exp(-dt_s / cfg.transient_tau_s)
                     + abs(current_a - previous))
        log_w, weights, excess = self._log_w, self._w, self._excess
        if voltage_v is None:
            value, _ = self._tables.output(state[SOC], current_a)
            predicted = value + state[UP] + state[BIAS]
            e_mean = math.nan
        else:
            r_v2 = measurement_variance(cfg, current_a, transient, dt_s)
            sampling = self._particles is not None and self._particles.proposal_scale > 0.0
            prior = state.copy() if sampling else state  # the prior is only read when sampling
            predicted, innovation, s_var, r_used = gaussian.measurement_update(
                state, self._tables, current_a, voltage_v, r_v2, cfg.gate_sigma,
                cfg.split_soc_step, SPLIT_PASSES, cfg.bias_floor_std_v**2,
                cfg.quadrature_soc_std)
            e_mean = float(prior_w.dot(innovation))
            if cfg.bias_adapt_tau_s > 0.0:
                lam = min(1.0, dt_s / cfg.bias_adapt_tau_s)
                s_mean = float(prior_w.dot(s_var - r_used)) + r_v2  # S before gating
                excess = [(1.0 - lam) * excess[0] + lam * e_mean * e_mean,
                          (1.0 - lam) * excess[1] + lam * s_mean]
            if self._particles is not None:
                state, log_w, weights = self._reweight(prior, state, log_w, current_a,
                                                       voltage_v, innovation, s_var, r_used,
                                                       dt_s)
        if not math.isfinite(np.add.reduce(state, axis=None)):  # NaN/inf propagates into it
            raise FloatingPointError("estimator produced non-finite state; step discarded")
        self._state, self._log_w, self._w = state, log_w, weights
        self._previous_current_a = current_a
        self._transient_a = transient
        self._excess = excess
        if self._tracker is not None:
            self._tracker.update(current_a, dt_s)
        if self._ohmic is not None:
            self._track_ohmic(current_a, voltage_v, dt_s)
        rp_ohm = rp if isinstance(rp, float) else float(prior_w.dot(rp))
        # a cell whose ohmic resistance moved (tracked) is not the cell file's cell: its
        # polarization may be off by as much, a voltage error the SOC must allow for
        moved = abs(self._tables.rb_scale - 1.0) * rp_ohm * abs(current_a)
        self.last = self._estimate(rp_ohm, float(prior_w.dot(predicted)), e_mean, moved)
        return self.last

    def _track_ohmic(self, current_a: float, voltage_v: float | None, dt_s: float) -> None:
        """Feed the ohmic tracker this sample; the next steps use its Rb scale."""
        assert self._ohmic is not None
        if voltage_v is None:
            self._ohmic.gap()
            return
        t = self._tables
        soc = float(self._w.dot(self._state[SOC]))
        self._ohmic.update(current_a, voltage_v, float(np.interp(soc, t.soc_axis, t.rb)), dt_s)
        t.rb_scale = self._ohmic.scale
        if self._ohmic.rescaled():
            # the model changed: what the old one concluded about SOC and the bias no
            # longer holds; keep the means, reopen SOC to the initial σ, restart the bias
            st, cfg = self._state, self.config
            np.maximum(st[P00], cfg.soc0_std**2, out=st[P00])
            st[BIAS] = 0.0
            st[P22] = cfg.bias0_std_v**2
            st[P01] = st[P02] = st[P12] = 0.0

    def _reweight(self, prior: np.ndarray, post: np.ndarray, log_w: np.ndarray,
                  current_a: float, voltage_v: float, innovation: np.ndarray,
                  s_var: np.ndarray, r_used: np.ndarray, dt_s: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """EKPF: draw each particle from its EKF posterior, weight it, resample if needed."""
        part = self._particles
        assert part is not None
        scale = part.proposal_scale
        temper = 1.0 if part.likelihood_tau_s <= 0.0 else min(1.0, dt_s / part.likelihood_tau_s)
        if scale > 0.0:
            z = self._rng.standard_normal((3, self._count))
            chol = _cholesky(post)
            post[:3] += scale * _lower_times(chol, z)
            np.maximum(post[SOC], 0.0, out=post[SOC])
            np.minimum(post[SOC], 1.0, out=post[SOC])
        if part.weighting == "full" and scale > 0.0:
            # prev × likelihood(y | x) × N(x; x̂⁻, P⁻) / N(x; x̂⁺, scale²·P⁺); the proposal
            # density of x = x̂⁺ + scale·L·z is N(z; 0, I)/(scale³·|L|) (SOC clipping at the
            # [0, 1] bounds is ignored there)
            log_proposal = -0.5 * (z * z).sum(axis=0) - np.log(chol[0] * chol[2] * chol[5])
            log_w = (log_w + temper * self._log_likelihood(post, current_a, voltage_v, r_used)
                     + _log_normal3(post[:3] - prior[:3], _cholesky(prior)) - log_proposal)
        elif part.weighting == "full":
            # proposal = the EKF mean: prior × likelihood / proposal integrates to the
            # predictive likelihood N(y; ŷ⁻, S) (the Gaussian-sum weight)
            q_s = s_var + part.likelihood_std_v**2 if part.likelihood_std_v > 0.0 else s_var
            log_lik = innovation * innovation
            log_lik /= q_s
            log_lik += np.log(q_s)
            log_lik *= -0.5 * temper
            log_w = log_w + log_lik
        else:  # paper Eq. 21: this step's likelihood alone
            log_w = temper * self._log_likelihood(post, current_a, voltage_v, r_used)
        log_w -= np.maximum.reduce(log_w)
        weights = np.exp(log_w)
        weights /= np.add.reduce(weights)
        if resampling.effective_sample_size(weights) < part.resample_threshold * self._count:
            index = resampling.systematic_resample(weights, float(self._rng.random()))
            post = post[:, index]
            log_w, weights = equal_weights(self._count)
            self._resamples += 1
        return post, log_w, weights

    def _log_likelihood(self, state: np.ndarray, current_a: float, voltage_v: float,
                        r_used: np.ndarray) -> np.ndarray:
        """log N(y; h(x_i), Qp) per particle, Qp = step's R + likelihood_std_v² (Eq. 21)."""
        assert self._particles is not None
        q_p = r_used + self._particles.likelihood_std_v**2
        value, _ = self._tables.output(state[SOC], current_a)
        residual = voltage_v - value - state[UP] - state[BIAS]
        return -0.5 * residual * residual / q_p - 0.5 * np.log(q_p)

    def _estimate(self, rp_ohm: float, voltage_pred_v: float, innovation_v: float,
                  model_error_v: float = 0.0) -> Estimate:
        w, s, cfg = self._w, self._state, self.config
        soc = min(max(float(w.dot(s[SOC])), 0.0), 1.0)
        spread = s[SOC] - soc
        var = max(float(w.dot(s[P00] + spread * spread)), 0.0)
        mismatch = model_error_v
        bias_std = float(self._noise.table_std_v[0])
        if cfg.mismatch_bias_sigma > 0.0 and bias_std > 0.0:
            mismatch = max(mismatch, abs(float(w.dot(s[BIAS])))
                           - cfg.mismatch_bias_sigma * bias_std)
        if mismatch > 0.0:
            var = float(widened_soc_var(self._tables, soc, var, mismatch))
        return Estimate(
            soc=soc, soc_std=math.sqrt(var), up_v=float(w.dot(s[UP])),
            wp=0.0 if self._tracker is None else self._tracker.wp,
            rp_ohm=rp_ohm, voltage_pred_v=voltage_pred_v, innovation_v=innovation_v,
            model_mismatch_v=mismatch, rb_scale=self._tables.rb_scale,
        )


def slow_after(cell: CellParams, slow_v: float, previous_a: float | None, current_a: float,
               dt_s: float) -> float:
    """The cell file's slow branch voltage (V) after a step of ``dt_s`` (s) from ``slow_v``
    with the current from ``previous_a`` (None: the first sample, ``current_a`` throughout)
    to ``current_a`` (A); 0 without a slow branch."""
    if cell.slow_branch is None:
        return 0.0
    previous = current_a if previous_a is None else previous_a
    return slow.step(slow_v, previous, current_a, dt_s, cell.slow_branch)


def cell_fingerprint(cell: CellParams) -> str:
    """16 hex digits of SHA-256 over the cell's model parameters (not its name or source):
    a state saved for one cell file is refused by an estimator on another."""
    digest = hashlib.sha256()
    for value in (cell.capacity_ah, cell.coulombic_efficiency, cell.soc_axis, cell.ocv_v,
                  cell.rb_ohm, cell.rpt_ohm, cell.cp_f, cell.rpc_current_axis_a, cell.rpc_ohm):
        digest.update(np.asarray(value, dtype=float).tobytes())
    digest.update(repr(cell.wp_law).encode())
    if cell.slow_branch is not None:
        digest.update(repr(cell.slow_branch).encode())
    return digest.hexdigest()[:16]


def equal_weights(count: int) -> tuple[np.ndarray, np.ndarray]:
    """(log weights, weights) of ``count`` particles weighted equally."""
    return np.full(count, -math.log(count)), np.full(count, 1.0 / count)


def uniform_on_band(state: np.ndarray, cells: np.ndarray, soc_low: np.ndarray,
                    soc_high: np.ndarray, bias0_std_v: float) -> np.ndarray:
    """Restart the SOC of ``cells`` uniform on their bands, in place: ``state`` is
    (ROWS, C, M), each listed cell's M particles evenly over [``soc_low``, ``soc_high``]
    (fractions, one per listed cell), each with the variance of its share and no SOC
    correlations; Up kept, the bias at 0 with σ ``bias0_std_v`` (V). (The caller sets
    those cells' weights equal.) Returns ``state``."""
    m = state.shape[2]
    width = np.maximum(soc_high - soc_low, 1e-6)[:, None]
    state[SOC, cells] = soc_low[:, None] + width * (np.arange(m) + 0.5) / m
    state[P00, cells] = (width / m) ** 2 / 12.0
    state[BIAS, cells] = 0.0
    state[P22, cells] = bias0_std_v**2
    state[P01, cells] = state[P02, cells] = state[P12, cells] = 0.0
    return state


def condition_on_band(state: np.ndarray, weights: np.ndarray, cells: np.ndarray,
                      soc_low: np.ndarray, soc_high: np.ndarray, uniform: int,
                      bias0_std_v: float) -> np.ndarray:
    """Condition the SOC of ``cells`` on their bands [``soc_low``, ``soc_high``] (one per
    listed cell), ``state`` (ROWS, C, M) in place; returns the new normalized weights
    (C, M; other cells unchanged). Each particle's Gaussian is truncated to its cell's band
    (:func:`gaussian.truncate_soc`) and its weight multiplied by its mass inside; as at a
    start, the ``uniform`` lightest particles of each cell are then made even over the band
    (:func:`uniform_on_band`) with ``uniform``/M of the weight, so the cloud stays open to
    anything the band allows. A cell whose particles hold no mass in the band restarts
    uniform on it with equal weights."""
    weights = weights.copy()
    if not cells.size:
        return weights
    m = state.shape[2]
    sub = state[:, cells, :].reshape(ROWS, -1)
    mass = gaussian.truncate_soc(sub, np.repeat(soc_low, m), np.repeat(soc_high, m))
    state[:, cells, :] = sub.reshape(ROWS, cells.size, m)
    w = weights[cells] * mass.reshape(cells.size, m)
    total = w.sum(axis=1)
    dead = ~(total > 0.0)
    w[dead] = 1.0 / m
    w /= w.sum(axis=1, keepdims=True)
    if dead.any():
        uniform_on_band(state, cells[dead], soc_low[dead], soc_high[dead], bias0_std_v)
    k = uniform if 0 < uniform < m else 0
    open_cells = np.flatnonzero(~dead) if k else np.array([], dtype=int)
    if open_cells.size:
        light = np.argsort(w[open_cells], axis=1)[:, :k]  # (L, k) particle indices
        even = state[:, cells[open_cells][:, None], light]  # (ROWS, L, k)
        uniform_on_band(even, np.arange(open_cells.size), soc_low[open_cells],
                        soc_high[open_cells], bias0_std_v)
        state[:, cells[open_cells][:, None], light] = even
        kept = 1.0 - np.take_along_axis(w[open_cells], light, axis=1).sum(axis=1)
        w[open_cells] *= ((1.0 - k / m) / kept)[:, None]
        rows = np.arange(open_cells.size)[:, None]
        w[open_cells[rows], light] = 1.0 / m
    weights[cells] = w
    return weights


def act_on_rest(state: np.ndarray, weights: np.ndarray, verdicts: RestVerdicts,
                uniform: int, bias0_std_v: float) -> tuple[np.ndarray, ...]:
    """What a rest check of C cells does to their SOC: ``state`` (ROWS, C, M) and
    ``weights`` (C, M) are left as they are; returns the new state, weights and log
    weights. Cells it contradicts restart uniform on their band with equal weights
    (:func:`uniform_on_band`, as :meth:`Estimator.restrict_soc`), cells it narrows are
    conditioned on theirs (:func:`condition_on_band`, ``uniform`` particles each made even
    over it). :raises FloatingPointError: the result is not finite."""
    state, weights = state.copy(), weights.copy()
    restart = np.flatnonzero(verdicts.outcome == RESTART)
    if restart.size:
        uniform_on_band(state, restart, verdicts.band_low[restart],
                        verdicts.band_high[restart], bias0_std_v)
        weights[restart] = 1.0 / state.shape[2]
    narrow = np.flatnonzero(verdicts.outcome == NARROW)
    if narrow.size:
        weights = condition_on_band(state, weights, narrow, verdicts.band_low[narrow],
                                    verdicts.band_high[narrow], uniform, bias0_std_v)
    if not math.isfinite(np.add.reduce(state, axis=None)):
        raise FloatingPointError("acting on a rest check gave a non-finite state")
    return state, weights, np.log(np.maximum(weights, 1e-300))  # finite: snapshots refuse inf


def uniform_count(particles: ParticleConfig) -> int:
    """How many particles :meth:`Estimator._draw` places evenly over SOC [0, 1]."""
    return round(particles.initial_uniform * particles.count)


def time_update_over(state: np.ndarray, tables: ModelTables, cfg: EstimatorConfig,
                     previous_a: float, current_a: float, dt_s: float, wp: float,
                     capacity_c: float | np.ndarray, bias_excess_v2: float = 0.0,
                     bias_std_v: float | None = None,
                     bias_rise_v2: float = 0.0,
                     bias_cap_std_v: float | None = None) -> float | np.ndarray:
    """:func:`gaussian.time_update` over ``dt_s`` (s) in sub-steps of at most
    ``MAX_SUBSTEP_S``, the current (A) ramping from ``previous_a`` to ``current_a``, with
    this configuration's process noise: the bias, of stationary σ ``bias_std_v`` (V; None:
    the configuration's), decorrelates with time and with charge
    throughput over ``capacity_c`` (C; one per row for a pack), gains ``bias_rise_v2`` (V²,
    the rise of its stationary variance since the last step, :mod:`.noise`; its variance
    capped at (2·``bias_cap_std_v``)², None: twice the stationary σ), grows by
    ``bias_step_ohm`` × the current step and, with ``bias_adapt_tau_s``, by the persistent
    innovation excess ``bias_excess_v2`` (V²) per ``bias_adapt_tau_s``. Returns the last
    sub-step's Rp (Ω)."""
    substeps = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
    h = dt_s / substeps
    q_soc = (cfg.soc_var_per_s + cfg.soc_var_per_as * abs(current_a)) * h
    q_up = cfg.up_var_v2_per_s * h
    throughput = (tables.cell.coulombic_efficiency * 0.5 * abs(previous_a + current_a) * h
                  / capacity_c)
    decay = -h / cfg.bias_tau_s - throughput / cfg.bias_soc_length
    beta = math.exp(decay) if isinstance(decay, float) else np.exp(decay)
    sigma_b = cfg.bias_std_v if bias_std_v is None else bias_std_v
    cap_v2 = 4.0 * (sigma_b if bias_cap_std_v is None else bias_cap_std_v) ** 2
    q_bias = sigma_b**2 * (1.0 - beta * beta)
    if cfg.bias_adapt_tau_s > 0.0:  # covariance matching: persistent excess → bias
        q_bias += bias_excess_v2 * h / cfg.bias_adapt_tau_s
    step_var = (cfg.bias_step_ohm * (current_a - previous_a)) ** 2 / substeps
    rp: float | np.ndarray = 0.0
    for n in range(substeps):
        i0 = previous_a + (current_a - previous_a) * n / substeps
        i1 = previous_a + (current_a - previous_a) * (n + 1) / substeps
        rise = bias_rise_v2 if n == 0 else 0.0  # the new error enters once
        rp = gaussian.time_update(state, tables, i0, i1, h, wp, q_soc, q_up, beta,
                                  q_bias + rise + step_var, cap_v2)
    return rp


def widened_soc_var(tables: ModelTables, soc: float | np.ndarray, var: float | np.ndarray,
                    mismatch_v: float | np.ndarray) -> np.ndarray:
    """SOC variance (fraction²) widened where the bias exceeds what the model allows by
    ``mismatch_v`` (V, > 0): plus the square of the farthest SOC shift whose OCV change
    stays within it, capped at knowing nothing (uniform SOC) unless already wider."""
    ocv = np.interp(soc, tables.soc_axis, tables.ocv)
    low = np.interp(ocv - mismatch_v, tables.ocv, tables.soc_axis)
    high = np.interp(ocv + mismatch_v, tables.ocv, tables.soc_axis)
    shift = np.maximum(soc - low, high - soc)
    return np.minimum(var + shift * shift, np.maximum(var, UNIFORM_SOC_VAR))


def measurement_variance(cfg: EstimatorConfig, current_a: float, transient_a: float,
                         dt_s: float) -> float:
    """Voltage measurement variance (V²) of one sample ``dt_s`` after the previous one.

    σ² = voltage_std_v² + (current_ohm·I)² + (transient_ohm·transient)², per
    ``correlation_time_s`` of data: model error is correlated over that time, so samples
    closer together are not independent evidence and each counts as dt/τ of one (the
    variance is multiplied by τ/dt when dt < τ). The voltage then tells the filter as much
    per second at 10 Hz as at 1 Hz.
    """
    r_v2 = (cfg.voltage_std_v**2 + (cfg.current_ohm * current_a) ** 2
            + (cfg.transient_ohm * transient_a) ** 2)
    return r_v2 * max(1.0, cfg.correlation_time_s / dt_s)


def _cholesky(state: np.ndarray) -> tuple[np.ndarray, ...]:
    """Lower Cholesky factor (l00, l10, l11, l20, l21, l22) of each row's 3×3 covariance."""
    l00 = np.sqrt(state[P00])
    l10 = state[P01] / l00
    l20 = state[P02] / l00
    l11 = np.sqrt(np.maximum(state[P11] - l10 * l10, 0.0))
    np.maximum(l11, TINY_STD, out=l11)
    l21 = (state[P12] - l20 * l10) / l11
    l22 = np.sqrt(np.maximum(state[P22] - l20 * l20 - l21 * l21, 0.0))
    np.maximum(l22, TINY_STD, out=l22)
    return l00, l10, l11, l20, l21, l22


def _lower_times(chol: tuple[np.ndarray, ...], z: np.ndarray) -> np.ndarray:
    """L·z per row for the Cholesky factor of :func:`_cholesky` (a draw from N(0, P))."""
    l00, l10, l11, l20, l21, l22 = chol
    l22 = np.where(l22 > TINY_STD, l22, 0.0)
    return np.stack((l00 * z[0], l10 * z[0] + l11 * z[1],
                     l20 * z[0] + l21 * z[1] + l22 * z[2]))


def _log_normal3(d: np.ndarray, chol: tuple[np.ndarray, ...]) -> np.ndarray:
    """log N(d; 0, L·Lᵀ) per row (up to the constant shared by prior and proposal)."""
    l00, l10, l11, l20, l21, l22 = chol
    y0 = d[0] / l00
    y1 = (d[1] - l10 * y0) / l11
    y2 = (d[2] - l20 * y0 - l21 * y1) / l22
    return -0.5 * (y0 * y0 + y1 * y1 + y2 * y2) - np.log(l00 * l11 * l22)


def _positive_semidefinite(state: np.ndarray) -> bool:
    """True where every row's covariance is PSD with positive SOC and Up variances."""
    p00, p01, p02, p11, p12, p22 = (state[i] for i in (P00, P01, P02, P11, P12, P22))
    minor2 = p00 * p11 - p01 * p01
    det = (p00 * (p11 * p22 - p12 * p12) - p01 * (p01 * p22 - p12 * p02)
           + p02 * (p01 * p12 - p11 * p02))
    tol = 1e-12 * (p00 * p11 * np.maximum(p22, 1e-30))
    return bool(np.all(p00 > 0) and np.all(p11 > 0) and np.all(p22 >= 0)
                and np.all(minor2 > 0) and np.all(det >= -tol))
