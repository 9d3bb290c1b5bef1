"""Run estimator configurations over one recording and score them (Table 7 style)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

from bms_node.estimation import EstimatorConfig, load_config, make_estimator
from bms_node.evaluation import metrics, power
from bms_node.evaluation.run import Trace, run
from bms_node.model.params import CellParams
from bms_node.recording import Recording

DEFAULT_CONFIGS = ("ekf-thevenin", "ekf-dpr", "ekpf-dpr")


@dataclass(frozen=True)
class Result:
    """One configuration's run: its trace, metrics (None without a true SOC), wall time."""

    config: EstimatorConfig
    trace: Trace
    metrics: metrics.Metrics | None
    elapsed_s: float
    power: list[dict] | None = None  # state of power on the plant (simulated inputs only)


def evaluate(configs: Sequence[str | EstimatorConfig], cell: CellParams, recording: Recording,
             soc0_est: float, seed: int | None = None, band_pct: float = metrics.BAND_PCT,
             hold_s: float = metrics.HOLD_S, plant: power.Plant | None = None
             ) -> list[Result]:
    """Run each configuration from ``soc0_est`` over ``recording``; score against
    ``recording.soc_true`` where present, and the state of power against ``plant`` (the
    simulated cell the recording came from) if given."""
    results = []
    for config in configs:
        cfg = config if isinstance(config, EstimatorConfig) else load_config(config)
        estimator = make_estimator(cfg, cell, soc0=soc0_est, seed=seed)
        probe = power.PowerProbe(estimator) if plant is not None else None
        start = time.perf_counter()
        trace = run(estimator, recording, None if probe is None else probe.observe)
        elapsed = time.perf_counter() - start
        score = None
        if recording.soc_true is not None:
            score = metrics.compute(trace.time_s, trace.soc, recording.soc_true,
                                    trace.soc_std, band_pct, hold_s)
        sop = None if probe is None or plant is None else power.score(cell, plant, probe.taken)
        results.append(Result(cfg, trace, score, elapsed, sop))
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
    flagged = [f"{r.config.name} {100 * r.trace.mismatch_share:.1f} %" for r in results
               if r.trace.mismatch_share > 0.0]
    if flagged:
        lines.append("Model mismatch (the voltage disagrees with the cell model by more than it "
                     f"allows for) flagged on: {', '.join(flagged)} of the samples.")
    rested = [f"{r.config.name} {r.trace.rest_count('restart')} / "
              f"{r.trace.rest_count('narrow')}" for r in results
              if r.trace.rest_count("restart") or r.trace.rest_count("narrow")]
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
        "final_soc": float(r.trace.soc[-1]), "final_soc_std": float(r.trace.soc_std[-1]),
        "model_mismatch_share": r.trace.mismatch_share,
        "rest_checks": {o: r.trace.rest_count(o) for o in ("restart", "narrow", "agree")},
        "metrics": None if r.metrics is None else r.metrics.to_dict(),
        "sop": r.power,
    } for r in results]
