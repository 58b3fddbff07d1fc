"""Benchmark of the joint multi-loop optimum (issue: schemes).

    python -m benchmarks.joint [--quick] [--congested-only | --decision-only]

Prints, in one run:

1. ``JointOptimal`` decision time (one cell, one cycle: state read, exact solve, action) for
   K in {4, 16, 64, 256, 1024} loops (the default scenario resized to K; real channel draws),
   median over cycles, with the fitted scaling exponent of time against K;
2. a scipy SLSQP solve of the same problem at K = 8 (the reference of the tests) and the ratio;
3. the summed excess cost of every scheme on the default scenario over 20 seeds (full
   horizon), as a table, with JointOptimal's gap;
4. congested cells, where the served set is the problem: ``dense`` (K = 16) at 100 and
   200 kHz, and the default resized to K = 256 and 1024 with half of the bandwidth that
   serving every loop needs; decision time (median) and the largest certified relative
   gap ``optimality_gap / objective`` over the cycles.

Targets: K = 1024 in at most 5 ms uncongested; congested at most 10 ms at K = 16 and 50 ms
at K = 1024, every decision certified (gap <= 1e-6). The congested targets were set on a
machine where the uncongested K = 1024 decision of the code before them took 2.6 ms, so
section 4 also times that uncongested decision in the same process and prints the congested
times over it (``k16_over_k1024_uncongested``, ``k1024_congested_over_uncongested``): the
targets read 10 / 2.6 = 3.8 and 50 / 2.6 = 19 there. The ratios tell a slow machine from a
slow solver (measured on a 2-core VM where the code before the targets took 10-14 ms for
that decision, 3.7-5.5x the 2.6 ms, and 368-385 ms at K = 16, 200 kHz against the 76 ms it
took where the targets were set); this code's own uncongested decision is faster than that
code's, so the ratios are the stricter reading.
The line ``joint_ms_k1024=<x> exponent=<y> slsqp_ratio_k8=<z>`` gives the uncongested
figures; the last line reads ``joint_ms_k16_congested=<x> joint_ms_k1024_congested=<y>
max_rel_gap=<z>`` (K = 16: the slower of 100 and 200 kHz). ``--congested-only`` runs
section 4 alone (same last line); ``--decision-only`` section 1 alone (its K = 1024 line).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from scipy.optimize import minimize

from baselines.joint import (
    JointProblem,
    bandwidth_for_task_bits,
    penalty_task_bits,
    solve_joint,
)
from baselines.joint_newton import _evaluate
from baselines.schemes import SCHEMES, JointOptimal, read_cell_state
from sc3env import ENV_ID
from sc3env.rollout import run_episode


def _problem(env: gym.Env) -> JointProblem:
    return JointOptimal(env).problem(read_cell_state(env))


def decision_times(k: int, cycles: int) -> np.ndarray:
    """Seconds per ``predict`` over ``cycles`` consecutive cycles of one episode."""
    env = gym.make(ENV_ID, n_loops=k)
    scheme = JointOptimal(env)
    obs, _ = env.reset(seed=k)
    scheme.predict(obs)  # warm up
    times = []
    for _ in range(cycles):
        t0 = time.perf_counter()
        action, _ = scheme.predict(obs)
        times.append(time.perf_counter() - t0)
        obs, *_ = env.step(action)
    return np.array(times)


def congested_times(
    scenario: str, k: int | None, bandwidth_hz: float | None, cycles: int, seed: int = 0
) -> tuple[np.ndarray, float]:
    """Decision times and the largest relative gap over ``cycles`` cycles of a congested
    cell: ``bandwidth_hz``, or (None) half of what serving every loop needs at reset."""
    kw = {"scenario": scenario}
    if k is not None:
        kw["n_loops"] = k
    if bandwidth_hz is None:
        env = gym.make(ENV_ID, **kw)
        env.reset(seed=seed)
        need = float(np.sum(_required_bandwidth_hz(_problem(env))))
        bandwidth_hz = 0.5 * need
    env = gym.make(ENV_ID, bandwidth_hz=bandwidth_hz, **kw)
    scheme = JointOptimal(env)
    obs, _ = env.reset(seed=seed)
    scheme.predict(obs)  # warm up
    times, gaps = [], []
    for _ in range(cycles):
        t0 = time.perf_counter()
        action, _ = scheme.predict(obs)
        times.append(time.perf_counter() - t0)
        sol = scheme.last_solution
        gaps.append(float(sol.optimality_gap[0] / max(float(sol.objective[0]), 1e-300)))
        obs, *_ = env.step(action)
    return np.array(times), max(gaps)


def _required_bandwidth_hz(prob: JointProblem) -> np.ndarray:
    """Bandwidth each loop needs to beat its penalty at its own CPU (``inf``: cannot)."""
    gamma = prob.alpha_cycles_per_bit / (prob.rho * prob.cpu_hz)
    d_pen = penalty_task_bits(prob.log2_det_a, prob.n_state, prob.lqr_scale, prob.penalty)
    w = bandwidth_for_task_bits(prob.c_ul_hz, prob.c_dl_hz, prob.rho, gamma, prob.cycle_s, d_pen)
    return w[np.isfinite(w)]


def slsqp_time(k: int) -> tuple[float, float, float]:
    env = gym.make(ENV_ID, n_loops=k)
    env.reset(seed=123)
    prob = _problem(env)
    t0 = time.perf_counter()
    sol = solve_joint(prob)
    t_joint = time.perf_counter() - t0

    def f(z: np.ndarray) -> float:
        with np.errstate(all="ignore"):
            c, _ = _evaluate(prob, np.maximum(z.reshape(1, k, 2), 1e-12), derivatives=False)
        return float(np.minimum(c, prob.penalty).sum())

    cons = [{"type": "eq", "fun": lambda z: z.sum() - 1.0, "jac": lambda z: np.ones_like(z)}]
    z0 = np.tile([0.9 / k, 0.1 / k], k)
    t0 = time.perf_counter()
    res = minimize(f, z0, method="SLSQP", bounds=[(1e-12, 1)] * (2 * k), constraints=cons)
    t_slsqp = time.perf_counter() - t0
    return t_slsqp, t_joint, float((res.fun - sol.objective[0]) / sol.objective[0])


def scheme_table(n_seeds: int, steps: int | None) -> list[tuple[str, float, float]]:
    rows = []
    # The stationary, per-cycle schemes (the dynamic-mode planners and the causal schemes
    # have their own benchmarks and settings).
    for name in ("JointOptimal", "PerLoopOptimal", "SumRate", "EqualShare", "Static5G"):
        cls = SCHEMES[name]
        costs = [
            run_episode(
                lambda env, c=cls: c(env, seed=0), dict(cls.env_options), seed, n_steps=steps
            ).summed_excess_cost
            for seed in range(n_seeds)
        ]
        rows.append((name, float(np.mean(costs)), float(np.std(costs, ddof=1) / np.sqrt(n_seeds))))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer cycles and seeds")
    only = parser.add_mutually_exclusive_group()
    only.add_argument("--congested-only", action="store_true", help="section 4 alone")
    only.add_argument("--decision-only", action="store_true", help="section 1 alone")
    args = parser.parse_args(argv)
    if not args.congested_only:
        _uncongested(args)
    if not args.decision_only:
        _congested(args)
    return 0


def _uncongested(args: argparse.Namespace) -> None:
    ks = (4, 16, 64, 256, 1024)
    cycles = 5 if args.quick else 30
    print("JointOptimal decision time per cycle (median; mean and max over the cycles):")
    times = []
    for k in ks:
        t = decision_times(k, cycles)
        times.append(float(np.median(t)))
        print(
            f"  K={k:5d}: {np.median(t) * 1e3:8.3f} ms"
            f"   (mean {t.mean() * 1e3:7.3f}, max {t.max() * 1e3:7.3f})"
        )
    slope = float(np.polyfit(np.log(ks), np.log(times), 1)[0])
    print(f"  scaling exponent (log t vs log K): {slope:.2f}  (K log K would read about 1.1)")
    if args.decision_only:
        print(f"joint_ms_k1024={times[-1] * 1e3:.3f} exponent={slope:.2f}")
        return
    t_slsqp, t_joint8, slsqp_gap = slsqp_time(8)
    ratio = t_slsqp / t_joint8
    print(
        f"SLSQP at K=8: {t_slsqp * 1e3:.1f} ms vs joint {t_joint8 * 1e3:.2f} ms "
        f"(ratio {ratio:.0f}x; SLSQP objective {slsqp_gap:+.2e} relative to joint)"
    )
    n_seeds = 3 if args.quick else 20
    steps = 20 if args.quick else None
    print(f"\nSummed excess cost on the default scenario, {n_seeds} seeds (mean ± s.e.):")
    rows = scheme_table(n_seeds, steps)
    joint = dict((r[0], r[1]) for r in rows)["JointOptimal"]
    print("| scheme | summed excess cost | vs JointOptimal |")
    print("|---|---|---|")
    for name, mean, se in rows:
        print(f"| {name} | {mean:.4g} ± {se:.2g} | {100 * (mean / joint - 1):+.1f}% |")
    print(f"joint_ms_k1024={times[-1] * 1e3:.3f} exponent={slope:.2f} slsqp_ratio_k8={ratio:.0f}")


def _congested(args: argparse.Namespace) -> None:
    print("\nCongested cells (the served set is the problem): median decision time, worst gap")
    cyc = 5 if args.quick else 20
    cases = [
        ("dense K=16 @ 100 kHz", "dense", None, 1e5),
        ("dense K=16 @ 200 kHz", "dense", None, 2e5),
        ("default K=256 @ half need", "default", 256, None),
        ("default K=1024 @ half need", "default", 1024, None),
    ]
    med, worst = {}, 0.0
    for label, sc, k, bw in cases:
        t, g = congested_times(sc, k, bw, cyc)
        med[label] = float(np.median(t))
        worst = max(worst, g)
        print(f"  {label:28s} {np.median(t) * 1e3:8.2f} ms (max {t.max() * 1e3:7.2f})  gap {g:.1e}")
    k16 = max(med["dense K=16 @ 100 kHz"], med["dense K=16 @ 200 kHz"])
    k1024 = med["default K=1024 @ half need"]
    # The machine's speed, in the same process: the uncongested K = 1024 decision.
    ref = float(np.median(decision_times(1024, 5 if args.quick else 30)))
    print(
        f"  uncongested K=1024 (same process) {ref * 1e3:8.2f} ms; "
        f"k16_over_k1024_uncongested={k16 / ref:.2f} (target 3.8) "
        f"k1024_congested_over_uncongested={k1024 / ref:.2f} (target 19)"
    )
    print(
        f"joint_ms_k16_congested={k16 * 1e3:.3f} joint_ms_k1024_congested={k1024 * 1e3:.3f} "
        f"max_rel_gap={worst:.2e}"
    )


if __name__ == "__main__":
    raise SystemExit(main())
