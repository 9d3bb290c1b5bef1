"""Run an estimator over a recording, sample by sample, as the daemon would."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bms_node.estimation import Estimator
from bms_node.estimation.kernel import MAX_DT_S
from bms_node.estimation.rest import OUTCOMES
from bms_node.recording import Recording, RecordingError


@dataclass(frozen=True)
class Trace:
    """Per-sample estimator outputs of a run or of a piece of one: time and the step Δt the
    estimator used (s), SOC fractions, σ, Up in V, wp, innovation in V, model mismatch in V
    (0 where the voltage is consistent with the model), the Rb scale of online ohmic
    tracking (1 without), the outcome code of a rest check made at the sample
    (:data:`bms_node.estimation.rest.OUTCOMES`, 0 where none said anything)."""

    time_s: np.ndarray
    soc: np.ndarray
    soc_std: np.ndarray
    up_v: np.ndarray
    wp: np.ndarray
    innovation_v: np.ndarray
    model_mismatch_v: np.ndarray
    rb_scale: np.ndarray
    rest_outcome: np.ndarray
    dt_s: np.ndarray

    @property
    def mismatch_share(self) -> float:
        """Share of samples the estimator flagged as model mismatch (0..1)."""
        return float(np.mean(self.model_mismatch_v > 0.0)) if len(self.time_s) else 0.0

    def rest_count(self, outcome: str) -> int:
        """How many rest checks had ``outcome`` ("restart", "narrow", "agree")."""
        return int(np.count_nonzero(self.rest_outcome == OUTCOMES.index(outcome)))

    @classmethod
    def join(cls, pieces: list[Trace]) -> Trace:
        """The traces of consecutive pieces as one."""
        if len(pieces) == 1:
            return pieces[0]
        return cls(*(np.concatenate([getattr(p, f) for p in pieces])
                     for f in cls.__dataclass_fields__))


def step_lengths(t: np.ndarray) -> np.ndarray:
    """Δt of each sample (s): t_k − t_{k−1}; the first sample uses the first interval
    (0.1 s for a single sample)."""
    return np.diff(t, prepend=t[0] - (t[1] - t[0] if len(t) > 1 else 0.1))


class Runner:
    """Feeds consecutive pieces of one recording to ``estimator.step``, each sample with
    its Δt from :func:`step_lengths` over the whole recording (a piece's first sample:
    the time since the previous piece's last)."""

    def __init__(self, estimator: Estimator) -> None:
        self.estimator = estimator
        self.samples = 0
        self.last_time_s: float | None = None

    def step(self, piece: Recording, observe: Callable[[int, float], None] | None = None
             ) -> Trace:
        """Run the piece's samples (with its ``temperature_c`` where it has one); returns
        their trace. ``observe``, if given, is called after each sample with its index in the
        whole recording and its time (s)."""
        t = piece.time_s
        dt = step_lengths(t)
        if self.last_time_s is not None and len(t):
            dt[0] = t[0] - self.last_time_s
        long = np.flatnonzero(dt > MAX_DT_S)
        if long.size:  # the estimator refuses them (with a traceback, before this check)
            k = int(long[0])
            n = self.samples + k
            raise RecordingError(f"{piece.source}: sample {n + 1} (row {n + 2} of a CSV) at "
                                 f"{t[k]:g} s: time step {dt[k]:g} s, more than the "
                                 f"estimator's {MAX_DT_S:g} s; evaluate the parts before and "
                                 "after the gap")
        n = len(t)
        out = np.empty((7, n))
        rest = np.zeros(n, dtype=np.int8)
        step = self.estimator.step
        temperature = (piece.temperature_c.tolist() if piece.temperature_c is not None
                       else [None] * n)
        for k, (i, v, d, c) in enumerate(zip(piece.current_a.tolist(),
                                             piece.voltage_v.tolist(), dt.tolist(),
                                             temperature, strict=True)):
            e = step(i, v, d, c)
            out[:, k] = (e.soc, e.soc_std, e.up_v, e.wp, e.innovation_v, e.model_mismatch_v,
                         e.rb_scale)
            if e.rest is not None:
                rest[k] = OUTCOMES.index(e.rest.outcome)
            if observe is not None:
                observe(self.samples + k, t[k])
        self.samples += n
        if n:
            self.last_time_s = float(t[-1])
        soc, soc_std, up_v, wp, innovation_v, mismatch_v, rb_scale = out
        return Trace(t, soc, soc_std, up_v, wp, innovation_v, mismatch_v, rb_scale, rest, dt)


def run(estimator: Estimator, recording: Recording,
        observe: Callable[[int, float], None] | None = None) -> Trace:
    """Feed every sample of ``recording`` to ``estimator.step`` with Δt from
    :func:`step_lengths` (``observe`` as in :meth:`Runner.step`)."""
    return Runner(estimator).step(recording, observe)
