"""Run estimator configurations over one recording and score them (Table 7 style)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from bms_node.estimation import EstimatorConfig, load_config, make_estimator
from bms_node.estimation.rest import OUTCOMES
from bms_node.evaluation import metrics, power
from bms_node.evaluation.run import Runner, Trace
from bms_node.model.params import CellParams
from bms_node.recording import Recording, RecordingError

DEFAULT_CONFIGS = ("ekf-thevenin", "ekf-dpr", "ekpf-dpr")
REST_OUTCOMES = OUTCOMES[1:]  # "restart", "narrow", "agree"


@dataclass(frozen=True)
class Summary:
    """What a run leaves besides its trace: samples, the last estimate and its σ
    (fractions), the share of samples flagged as model mismatch (0..1), how many rest
    checks had each outcome ("restart", "narrow", "agree"), and the cell's capacity at the
    end with its 1σ (A·h; σ None unless ``capacity_learning`` learned it)."""

    samples: int
    final_soc: float
    final_soc_std: float
    mismatch_share: float
    rest_checks: dict[str, int]
    final_capacity_ah: float | None = None
    final_capacity_std_ah: float | None = None

    def rest_count(self, outcome: str) -> int:
        """How many rest checks had ``outcome``."""
        return self.rest_checks[outcome]


@dataclass(frozen=True)
class Result:
    """One configuration's run: its summary, metrics (None without a true SOC), wall time
    of the estimator's steps (s), and the whole trace if it was kept (else None)."""

    config: EstimatorConfig
    summary: Summary
    metrics: metrics.Metrics | None
    elapsed_s: float
    trace: Trace | None = None
    power: list[dict] | None = None  # state of power on the plant (simulated inputs only)


#: called with each configuration's trace of each piece and the piece itself
PieceSink = Callable[[EstimatorConfig, Trace, Recording], None]


def evaluate(configs: Sequence[str | EstimatorConfig], cell: CellParams, recording: Recording,
             soc0_est: float, seed: int | None = None, band_pct: float = metrics.BAND_PCT,
             hold_s: float = metrics.HOLD_S, plant: power.Plant | None = None
             ) -> list[Result]:
    """Run each configuration from ``soc0_est`` over ``recording``; score against
    ``recording.soc_true`` where present, and the state of power against ``plant`` (the
    simulated cell the recording came from) if given. Each result keeps its trace."""
    return evaluate_pieces(configs, cell, lambda: iter((recording,)), soc0_est, seed,
                           band_pct, hold_s, keep=True, plant=plant)


def evaluate_pieces(configs: Sequence[str | EstimatorConfig], cell: CellParams,
                    pieces: Callable[[], Iterator[Recording]], soc0_est: float,
                    seed: int | None = None, band_pct: float = metrics.BAND_PCT,
                    hold_s: float = metrics.HOLD_S, on_piece: PieceSink | None = None,
                    keep: bool = False, plant: power.Plant | None = None) -> list[Result]:
    """:func:`evaluate` over a recording given as consecutive pieces (``pieces()`` reads
    them anew for each configuration), with figures equal to the bit: memory of a piece
    and of the metrics' errors (:class:`~bms_node.evaluation.metrics.Scorer`), not of the
    run. ``on_piece`` sees every piece's trace; ``keep`` keeps the whole trace; ``plant``
    (the simulated cell) scores the state of power."""
    results = []
    for config in configs:
        cfg = config if isinstance(config, EstimatorConfig) else load_config(config)
        estimator = make_estimator(cfg, cell, soc0=soc0_est, seed=seed)
        runner = Runner(estimator)
        probe = power.PowerProbe(estimator) if plant is not None else None
        scorer = metrics.Scorer(band_pct, hold_s)
        kept: list[Trace] = []
        elapsed, scored, flagged = 0.0, True, 0
        rests = np.zeros(len(OUTCOMES), dtype=np.int64)
        last: Trace | None = None
        for piece in pieces():
            start = time.perf_counter()
            trace = runner.step(piece, None if probe is None else probe.observe)
            elapsed += time.perf_counter() - start
            if piece.soc_true is None:
                scored = False
            elif scored:
                scorer.add(trace.time_s, trace.soc, piece.soc_true, trace.soc_std)
            flagged += int(np.count_nonzero(trace.model_mismatch_v > 0.0))
            rests += np.bincount(trace.rest_outcome, minlength=len(OUTCOMES))
            if on_piece is not None:
                on_piece(cfg, trace, piece)
            if keep:
                kept.append(trace)
            last = trace
        if last is None:
            raise RecordingError("no samples to evaluate")
        summary = Summary(runner.samples, float(last.soc[-1]), float(last.soc_std[-1]),
                          flagged / runner.samples,
                          {o: int(rests[OUTCOMES.index(o)]) for o in REST_OUTCOMES},
                          None if estimator.last is None else estimator.last.capacity_ah,
                          None if estimator.last is None else estimator.last.capacity_std_ah)
        sop = None if probe is None or plant is None else power.score(cell, plant, probe.taken)
        results.append(Result(cfg, summary, scorer.result() if scored else None, elapsed,
                              Trace.join(kept) if keep else None, sop))
    return results


def format_table(results: Sequence[Result], band_pct: float = metrics.BAND_PCT,
                 hold_s: float = metrics.HOLD_S) -> str:
    """Table 7 style text table with the metric definitions underneath."""
    def num(value: float | None, fmt: str) -> str:
        return "—" if value is None else format(value, fmt)

    header = (f"{'config':<14} {'filter':<6} {'model':<9} {'converge s':>10} {'mean %':>7} "
              f"{'max %':>6} {'RMS z':>6} {'|z|<=2':>7} {'mean 1σ %':>9} {'run s':>6}")
    lines = [header, "-" * len(header)]
    for r in results:
        m = r.metrics
        conv, mean, worst, rms_z, within, soc_std = (
            (None,) * 6 if m is None else
            (m.convergence_s, m.mean_error_pct, m.max_error_pct, m.rms_z,
             m.within_2sigma and 100 * m.within_2sigma, m.mean_soc_std_pct))
        lines.append(
            f"{r.config.name:<14} {r.config.filter:<6} {r.config.model:<9} "
            f"{num(conv, '.0f'):>10} {num(mean, '.2f'):>7} "
            f"{num(worst, '.2f'):>6} {num(rms_z, '.2f'):>6} "
            f"{num(within, '.0f'):>6}% "
            f"{num(soc_std, '.2f'):>9} {r.elapsed_s:>6.1f}")
    lines += [
        "",
        f"SOC error e = estimate − true SOC (percentage points). converge s: first time |e| < "
        f"{band_pct:g} % and stays",
        f"below it for {hold_s:g} s (or to the end). mean %, max %: mean and max of |e| from "
        "then on. z = e/σ",
        "(σ: the filter's 1σ) from then on: RMS z ≈ 1 and ~95 % of |z| <= 2 when σ is honest.",
    ]
    flagged = [f"{r.config.name} {100 * r.summary.mismatch_share:.1f} %" for r in results
               if r.summary.mismatch_share > 0.0]
    if flagged:
        lines.append("Model mismatch (the voltage disagrees with the cell model by more than it "
                     f"allows for) flagged on: {', '.join(flagged)} of the samples.")
    rested = [f"{r.config.name} {r.summary.rest_count('restart')} / "
              f"{r.summary.rest_count('narrow')}" for r in results
              if r.summary.rest_count("restart") or r.summary.rest_count("narrow")]
    if rested:
        lines.append("Rest checks (the rested voltage against the SOC) restarted / narrowed the "
                     f"SOC: {', '.join(rested)} times.")
    return "\n".join(lines)


def to_json(results: Sequence[Result]) -> list[dict]:
    """Machine-readable form of the results (metrics and settings, no traces)."""
    return [{
        "config": r.config.name, "filter": r.config.filter, "model": r.config.model,
        "particles": r.config.particles.count if r.config.particles else 1,
        "elapsed_s": r.elapsed_s,
        "final_soc": r.summary.final_soc, "final_soc_std": r.summary.final_soc_std,
        "model_mismatch_share": r.summary.mismatch_share,
        "rest_checks": dict(r.summary.rest_checks),
        "capacity_ah": r.summary.final_capacity_ah,
        "capacity_std_ah": r.summary.final_capacity_std_ah,
        "metrics": None if r.metrics is None else r.metrics.to_dict(),
        "sop": r.power,
    } for r in results]
