"""Benchmark of the joint multi-loop optimum (issue: schemes).

    python -m benchmarks.joint [--quick]

Prints, in one run:

1. ``JointOptimal`` decision time (one cell, one cycle: state read, exact solve, action) for
   K in {4, 16, 64, 256, 1024} loops (the default scenario resized to K; real channel draws),
   median over cycles, with the fitted scaling exponent of time against K;
2. a scipy SLSQP solve of the same problem at K = 8 (the reference of the tests) and the ratio;
3. the summed excess cost of every scheme on the default scenario over 20 seeds (full
   horizon), as a table, with JointOptimal's gap.

Targets: K = 1024 in at most 5 ms; time growing no faster than K log K.
The last line reads ``joint_ms_k1024=<x> exponent=<y> slsqp_ratio_k8=<z>``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from scipy.optimize import minimize

import sc3env  # noqa: F401
from baselines.joint import JointProblem, _evaluate, solve_joint
from baselines.schemes import SCHEMES, JointOptimal, read_cell_state
from evaluation.rollout import run_episode

ENV_ID = "sc3env/MultiLoop-v0"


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
    for name, cls in SCHEMES.items():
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
    args = parser.parse_args(argv)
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
