"""Speed benchmark: µs per step of the EKF and the EKPF, and the 7-hour Table 6 run.

Each figure stands next to a straightforward per-particle Python-loop EKPF (the reference
below: the same filter written the obvious way, one small numpy matrix per particle),
measured in the same run on the same input; the ratio is the point. Run as
``bms-node bench`` or ``python -m bms_node.bench`` (``--json`` for machines).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bms_node import resources
from bms_node.estimation import EstimatorConfig, gaussian, load_config, make_estimator
from bms_node.estimation.config import ParticleConfig
from bms_node.estimation.kernel import PackEstimator, measurement_variance, uniform_count
from bms_node.evaluation.run import run
from bms_node.model import load_cell, lookup, slow
from bms_node.model.params import CellParams
from bms_node.model.wp import WpTracker
from bms_node.recording import Recording


class LoopEKPF:
    """Reference EKPF: a Python loop over particles, 3×3 numpy matrices per particle.

    Same filter as :class:`bms_node.estimation.Estimator` with proposal sampling off
    (improved-Euler time update, bias state, Joseph update, ``full`` weights = predictive
    likelihood, systematic resampling), for timing and as an independent cross-check.
    """

    def __init__(self, config: EstimatorConfig, cell: CellParams, soc0: float,
                 seed: int) -> None:
        part = config.particles
        assert part is not None
        self.cfg, self.cell, self.part = config, cell, part
        self.rng = np.random.default_rng(seed)
        self.tracker = WpTracker(cell.wp_law, cell.capacity_ah)
        m = part.count
        spread = part.initial_spread if m > 1 else 0.0
        z = self.rng.standard_normal((2, m)) if spread > 0 else np.zeros((2, m))
        self.x = [np.array([min(max(soc0 + math.sqrt(spread) * config.soc0_std * z[0, i], 0.0),
                                1.0),
                            config.up0_v + math.sqrt(spread) * config.up0_std_v * z[1, i], 0.0])
                  for i in range(m)]
        even = uniform_count(part) if spread > 0 else 0
        for i in range(even):  # evenly over [0, 1], as the filter's start
            self.x[i][0] = (i + 0.5) / even
        p0 = np.diag([(1 - spread) * config.soc0_std**2, (1 - spread) * config.up0_std_v**2,
                      config.bias0_std_v**2])
        self.p = [p0.copy() for _ in range(m)]
        self.log_w = [-math.log(m)] * m
        self.previous: float | None = None
        self.slow_v = 0.0
        self.transient = 0.0
        self.excess = [0.0, 0.0]
        self.tables = gaussian.ModelTables(cell, config.model)
        self.impedance_soc: float | None = None

    def _correct(self, x: np.ndarray, p: np.ndarray, current_a: float, voltage_v: float,
                 r: float) -> tuple:
        """EKF correction of one particle; returns (x, P, innovation, S, C·P·Cᵀ)."""
        cell, gate, at = self.cell, self.cfg.gate_sigma, self.impedance_soc
        drb = 0.0 if at is not None else float(lookup.drb_dsoc(cell, x[0]))
        c_row = np.array([float(lookup.docv_dsoc(cell, x[0])) + current_a * drb, 1.0, 1.0])
        predicted = float(lookup.ocv(cell, x[0]) + current_a
                          * lookup.rb(cell, x[0] if at is None else at)) + x[1] + x[2]
        cpc = float(c_row @ p @ c_row)
        innovation = voltage_v - predicted
        s = cpc + r
        if gate > 0:
            s = max(s, innovation**2 / gate**2)
        k = p @ c_row / s
        x = x + k * innovation
        x[0] = min(max(x[0], 0.0), 1.0)
        m = np.eye(3) - np.outer(k, c_row)
        p = m @ p @ m.T + (s - cpc) * np.outer(k, k)
        return x, p, innovation, s, cpc

    def _quadrature(self, x: np.ndarray, p: np.ndarray, current_a: float, voltage_v: float,
                    r: float) -> tuple:
        """The filter's exact-moment update on this one particle (a one-column batch)."""
        state = np.array([[x[0]], [x[1]], [x[2]], [p[0, 0]], [p[0, 1]], [p[0, 2]],
                          [p[1, 1]], [p[1, 2]], [p[2, 2]]])
        self.tables.impedance_soc = self.impedance_soc
        _, innovation, s, r_used = gaussian.quadrature_update(
            state, self.tables, current_a, voltage_v, r, self.cfg.gate_sigma)
        st = state[:, 0]
        p = np.array([[st[3], st[4], st[5]], [st[4], st[6], st[7]], [st[5], st[7], st[8]]])
        return (st[:3].copy(), p, float(innovation[0]), float(s[0]),
                float(s[0] - r_used[0]))

    def step(self, current_a: float, voltage_v: float, dt_s: float) -> tuple[float, float]:
        """One sample; returns (SOC, SOC σ)."""
        cfg, cell = self.cfg, self.cell
        prev = current_a if self.previous is None else self.previous
        if cell.slow_branch is not None:  # the filter sees the voltage less the slow branch
            self.slow_v = slow.step(self.slow_v, prev, current_a, dt_s, cell.slow_branch)
            voltage_v -= self.slow_v
        wp = self.tracker.wp
        q = np.diag([(cfg.soc_var_per_s + cfg.soc_var_per_as * abs(current_a)) * dt_s,
                     cfg.up_var_v2_per_s * dt_s, 0.0])
        throughput = cell.coulombic_efficiency * 0.5 * abs(prev + current_a) * dt_s \
            / cell.capacity_c
        beta = math.exp(-dt_s / cfg.bias_tau_s - throughput / cfg.bias_soc_length)
        q[2, 2] = cfg.bias_std_v**2 * (1 - beta * beta)
        if cfg.bias_adapt_tau_s > 0:
            q[2, 2] += max(0.0, self.excess[0] - self.excess[1]) * dt_s / cfg.bias_adapt_tau_s
        q[2, 2] += (cfg.bias_step_ohm * (current_a - prev)) ** 2
        self.bias_cap = 4.0 * cfg.bias_std_v**2
        self.transient = self.transient * math.exp(-dt_s / cfg.transient_tau_s) \
            + abs(current_a - prev)
        r = measurement_variance(cfg, current_a, self.transient, dt_s)
        w_prior = np.exp(np.array(self.log_w) - max(self.log_w))
        w_prior /= w_prior.sum()
        e_mean = s_mean = 0.0
        predicted_x, predicted_p = [], []
        # shared impedance: Rb, Rp, Cp of every particle at the cloud's mean SOC
        self.impedance_soc = (float(sum(wi * xi[0] for wi, xi in zip(w_prior, self.x,
                                                                     strict=True)))
                              if self.part.shared_impedance and len(self.x) > 1 else None)
        for i in range(len(self.x)):  # time update of every particle
            soc, up, bias = self.x[i]
            at = soc if self.impedance_soc is None else self.impedance_soc
            rp = float(wp * lookup.rpc(cell, at, prev) + (1 - wp) * lookup.rpt(cell, at)
                       if cfg.model == "dpr" else lookup.rpt(cell, at))
            cp = float(lookup.cp(cell, at))
            a = dt_s / (cp * rp)
            soc += cell.coulombic_efficiency * dt_s * (prev + current_a) / (2 * cell.capacity_c)
            up = (1 - a + a * a / 2) * up + dt_s / cp * 0.5 * (prev + current_a) \
                - 0.5 * a * dt_s / cp * prev
            phi = np.diag([1.0, 1 - a + a * a / 2, beta])
            p = phi @ self.p[i] @ phi.T + q
            if q[2, 2] > 0 and p[2, 2] > self.bias_cap:  # cap the bias variance
                p[2, 2] = self.bias_cap
                for j in (0, 1):
                    bound = 0.999999 * math.sqrt(p[j, j] * p[2, 2])
                    p[j, 2] = p[2, j] = min(max(p[j, 2], -bound), bound)
            predicted_p.append(p)
            predicted_x.append(np.array([soc, up, bias * beta]))
        assert cfg.quadrature_soc_std is not None  # the reference has no relinearized passes
        wide = max(p[0, 0] for p in predicted_p) > cfg.quadrature_soc_std**2
        results = [] if wide else [self._correct(x, p, current_a, voltage_v, r)
                                   for x, p in zip(predicted_x, predicted_p, strict=True)]
        if wide or max(abs(out[0][0] - x[0])
                       for out, x in zip(results, predicted_x, strict=True)) > cfg.split_soc_step:
            results = [self._quadrature(x, p, current_a, voltage_v, r)
                       for x, p in zip(predicted_x, predicted_p, strict=True)]
        for i, (x, p, innovation, s, cpc) in enumerate(results):
            p[2, 2] = max(p[2, 2], cfg.bias_floor_std_v**2)
            self.p[i], self.x[i] = p, x
            e_mean += w_prior[i] * innovation
            s_mean += w_prior[i] * (cpc + r)
            self.log_w[i] -= 0.5 * innovation**2 / s + 0.5 * math.log(s)
        if cfg.bias_adapt_tau_s > 0:
            lam = min(1.0, dt_s / cfg.bias_adapt_tau_s)
            self.excess = [(1 - lam) * self.excess[0] + lam * e_mean * e_mean,
                           (1 - lam) * self.excess[1] + lam * s_mean]
        top = max(self.log_w)
        w = [math.exp(v - top) for v in self.log_w]
        total = sum(w)
        w = [v / total for v in w]
        m = len(w)
        if 1.0 / sum(v * v for v in w) < self.part.resample_threshold * m:
            u, cumulative, j, keep = float(self.rng.random()), 0.0, 0, []
            for n in range(m):
                pointer = (u + n) / m
                while j < m - 1 and cumulative + w[j] <= pointer:
                    cumulative += w[j]
                    j += 1
                keep.append(j)
            self.x = [self.x[j].copy() for j in keep]
            self.p = [self.p[j].copy() for j in keep]
            self.log_w = [-math.log(m)] * m
            w = [1.0 / m] * m
        else:
            self.log_w = [v - top for v in self.log_w]
        self.previous = current_a
        self.tracker.update(current_a, dt_s)
        mean = sum(wi * xi[0] for wi, xi in zip(w, self.x, strict=True))
        var = sum(wi * (pi[0, 0] + (xi[0] - mean) ** 2)
                  for wi, xi, pi in zip(w, self.x, self.p, strict=True))
        return mean, math.sqrt(var)


def _steps_us(step, recording: Recording, start: int, count: int,
              temperature_c: np.ndarray | None = None) -> float:
    """Wall time per step in µs over ``count`` samples from ``start`` (with each sample's
    ``temperature_c`` where given)."""
    current = recording.current_a[start:start + count].tolist()
    voltage = recording.voltage_v[start:start + count].tolist()
    if temperature_c is not None:
        temps = temperature_c[start:start + count].tolist()
        began = time.perf_counter()
        for i, v, t in zip(current, voltage, temps, strict=True):
            step(i, v, 0.1, t)
        return (time.perf_counter() - began) / count * 1e6
    began = time.perf_counter()
    for i, v in zip(current, voltage, strict=True):
        step(i, v, 0.1)
    return (time.perf_counter() - began) / count * 1e6


def sensor_temperature(temperature_c: float | None, samples: int, seed: int
                       ) -> np.ndarray | None:
    """``temperature_c`` (°C) with a sensor's 0.3 K white noise per sample (None: None)."""
    if temperature_c is None:
        return None
    return temperature_c + 0.3 * np.random.default_rng(seed).standard_normal(samples)


def _numpy_add_us() -> float:
    """Machine-speed reference: µs for one numpy add of two 200-element arrays."""
    a, b = np.ones(200), np.ones(200)
    best = math.inf
    for _ in range(5):
        began = time.perf_counter()
        for _ in range(2000):
            a + b
        best = min(best, (time.perf_counter() - began) / 2000 * 1e6)
    return best


def _particle_config(config: EstimatorConfig, particles: int) -> EstimatorConfig:
    import dataclasses

    part = config.particles or ParticleConfig(particles, 0.5, 0.5)
    return dataclasses.replace(config, filter="ekpf",
                               particles=dataclasses.replace(part, count=particles))


def bench(cell: CellParams, steps: int = 2000, repeats: int = 5, particles: int = 200,
          reference_steps: int = 100, full_run: bool = True, seed: int = 0,
          temperature_c: float | None = None) -> dict:
    """Measure and return the figures (see module docstring); with ``temperature_c`` the
    filters get a measured temperature every step (:func:`sensor_temperature`)."""
    from sim.scenario import make_recording

    recording = make_recording("validation", soc0=0.1, seed=seed)
    temps = sensor_temperature(temperature_c, len(recording), seed)
    ekf_cfg = load_config("ekf-dpr")
    ekpf_cfg = _particle_config(load_config("ekpf-dpr"), particles)
    start = 3000  # skip the first 5 minutes (convergence), time a steady stretch
    out: dict = {"particles": particles, "steps": steps, "repeats": repeats,
                 "reference_steps": reference_steps, "numpy_add_200_us": _numpy_add_us()}
    for label, cfg in (("ekf", ekf_cfg), ("ekpf", ekpf_cfg)):
        times = []
        for _ in range(repeats):
            est = make_estimator(cfg, cell, soc0=0.5, seed=seed)
            _steps_us(est.step, recording, 0, start, temps)  # warm up and converge
            times.append(_steps_us(est.step, recording, start, steps, temps))
        out[f"{label}_us_per_step"] = statistics.median(times)
    ref_times = []
    loop = None
    for _ in range(max(1, repeats // 2)):
        loop = LoopEKPF(ekpf_cfg, cell, 0.5, seed)
        ref_times.append(_steps_us(loop.step, recording, 0, reference_steps))
    out["loop_ekpf_us_per_step"] = statistics.median(ref_times)
    out["ekpf_speedup"] = out["loop_ekpf_us_per_step"] / out["ekpf_us_per_step"]
    # cross-check: the vectorized EKPF and the loop reference agree on the same samples
    # (the reference has the configuration's constant noise, not a cell file's model_error)
    constant = dataclasses.replace(ekpf_cfg, noise_source="config")
    est = make_estimator(constant, cell, soc0=0.5, seed=seed)
    loop = LoopEKPF(constant, cell, 0.5, seed)
    diff = 0.0
    for k in range(reference_steps):
        i, v = float(recording.current_a[k]), float(recording.voltage_v[k])
        diff = max(diff, abs(est.step(i, v, 0.1).soc - loop.step(i, v, 0.1)[0]))
    out["loop_vs_vectorized_max_soc_diff"] = diff
    if full_run:
        est = make_estimator(ekpf_cfg, cell, soc0=0.5, seed=seed)
        began = time.perf_counter()
        run(est, recording)
        out["full_run_samples"] = len(recording)
        out["full_run_s"] = time.perf_counter() - began
        out["loop_full_run_s_extrapolated"] = out["loop_ekpf_us_per_step"] * len(recording) / 1e6
        out["full_run_speedup"] = out["loop_full_run_s_extrapolated"] / out["full_run_s"]
    return out


def bench_pack(cell: CellParams, counts: list[int], steps: int = 300, particles: int = 200,
               seed: int = 0, temperature_c: float | None = None) -> list[dict]:
    """µs per batched step of C cells × EKPF-M (:class:`PackEstimator`) for each C in
    ``counts``, on a simulated pack (``sim.pack``: UDDS from 90 %, default spread) whose
    factors the estimator does not know; timed after 300 warm-up steps."""
    from sim.pack import draw_cells, simulate_pack

    config = _particle_config(load_config("ekpf-dpr"), particles)
    warm = 300
    pack = simulate_pack("udds", draw_cells(max(counts), 0.9, seed), seed)
    current = pack.current_a[:warm + steps].tolist()
    spread = sensor_temperature(temperature_c, (warm + steps) * max(counts), seed)
    temps = None if spread is None else spread.reshape(warm + steps, max(counts))
    out = []
    for n in counts:
        est = PackEstimator(config, cell, n, soc0=0.5, seed=seed)
        voltages = pack.voltage_v[:warm + steps, :n]
        cell_temps = [None] * (warm + steps) if temps is None else temps[:, :n]
        for k in range(warm):
            est.step(current[k], voltages[k], 0.1, cell_temps[k])
        began = time.perf_counter()
        for k in range(warm, warm + steps):
            est.step(current[k], voltages[k], 0.1, cell_temps[k])
        step_us = (time.perf_counter() - began) / steps * 1e6
        out.append({"cells": n, "us_per_step": step_us, "us_per_cell_step": step_us / n,
                    "core_share_at_10hz": step_us * 10.0 / 1e6})
    return out


def format_report(r: dict) -> str:
    """Human-readable report of :func:`bench` output."""
    lines = [
        f"machine reference: one numpy add of 200 floats takes {r['numpy_add_200_us']:.2f} µs",
        f"per step (median of {r['repeats']} repeats of {r['steps']} steps, validation "
        "profile, 10 Hz):",
        f"  EKF  (ekf-dpr)                 {r['ekf_us_per_step']:10.1f} µs",
        f"  EKPF (ekpf-dpr, M={r['particles']})       {r['ekpf_us_per_step']:10.1f} µs",
        f"  loop EKPF reference (M={r['particles']})  {r['loop_ekpf_us_per_step']:10.1f} µs "
        f"(median over {r['reference_steps']} steps)",
        f"  speed-up vs loop               {r['ekpf_speedup']:10.0f} ×",
        f"  agreement vectorized vs loop   {r['loop_vs_vectorized_max_soc_diff']:10.2e} "
        "max |ΔSOC|",
    ]
    if r.get("pack"):
        lines.append(f"pack, C cells × EKPF M={r['particles']} in one batched step "
                     "(PackEstimator, simulated UDDS pack):")
        lines += [f"  {p['cells']:4d} cells  {p['us_per_step'] / 1e3:8.2f} ms per step  "
                  f"{p['us_per_cell_step']:7.1f} µs per cell  "
                  f"{100 * p['core_share_at_10hz']:5.1f} % of one core at 10 Hz"
                  for p in r["pack"]]
    if "full_run_s" in r:
        lines += [
            f"7-hour Table 6 run ({r['full_run_samples']} samples), EKPF M={r['particles']}:",
            f"  vectorized                     {r['full_run_s']:10.1f} s",
            f"  loop reference (extrapolated)  {r['loop_full_run_s_extrapolated']:10.0f} s",
            f"  speed-up                       {r['full_run_speedup']:10.0f} ×",
        ]
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``bms-node bench`` and ``python -m bms_node.bench``."""
    p.add_argument("--cell", type=Path, default=resources.cell_path(),
                   help="cell parameter file (default: the shipped lfp-8ah)")
    p.add_argument("--steps", type=int, default=2000, help="timed steps per repeat")
    p.add_argument("--repeats", type=int, default=5, help="repeats (median reported)")
    p.add_argument("--particles", type=int, default=200, help="EKPF particle count M")
    p.add_argument("--reference-steps", type=int, default=100,
                   help="steps timed for the loop reference (slow)")
    p.add_argument("--no-full-run", action="store_true",
                   help="skip the 7-hour Table 6 run")
    p.add_argument("--cells", type=int, nargs="+", metavar="N",
                   help="also time a pack of N cells (one batched step; e.g. 1 16 96 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--temperature-c", type=float, metavar="T",
                   help="feed every step a measured temperature: T °C with 0.3 K sensor "
                        "noise (for a cell file with a temperature axis; default: none)")
    p.add_argument("--quick", action="store_true",
                   help="a few-second check that it runs: 200 steps, 1 repeat, 10 reference "
                   "steps, no full run (replaces those options)")
    p.add_argument("--json", action="store_true", help="print JSON")


def run_from_args(args: argparse.Namespace) -> int:
    """Run the benchmark with parsed options; prints the report."""
    cell = load_cell(args.cell)
    if args.cells is not None and min(args.cells) < 1:
        print("bms-node bench: --cells must be >= 1", file=sys.stderr)
        return 2
    if args.quick:
        args.steps, args.repeats, args.reference_steps, args.no_full_run = 200, 1, 10, True
    result = bench(cell, args.steps, args.repeats, args.particles, args.reference_steps,
                   not args.no_full_run, args.seed, args.temperature_c)
    if args.cells:
        result["pack"] = bench_pack(cell, args.cells, particles=args.particles, seed=args.seed,
                                    temperature_c=args.temperature_c)
    print(json.dumps(result, indent=2) if args.json else format_report(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m bms_node.bench``."""
    parser = argparse.ArgumentParser(prog="python -m bms_node.bench", description=__doc__)
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
