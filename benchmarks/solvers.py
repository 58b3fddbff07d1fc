"""Benchmark of the (P3) solvers: the fast vectorized solver against the cvxpy reference.

``python -m benchmarks.solvers`` prints, in one run:

* the cvxpy per-solve time of (P3): one parametrized (DPP) problem, compiled once and
  re-solved for ``--n-cvxpy`` random instances (the first, compiling solve is not timed);
* the fast solver's per-instance time on one batch of ``--n-batch`` random instances (best of
  ``--repeats`` runs);
* their ratio, and the largest relative objective gap ``|F_fast - F_cvxpy| / F_cvxpy`` over
  the cvxpy instances, both objectives evaluated by :func:`baselines.p3.p3_objective` at the
  returned bandwidths.

Its last line reads ``speedup_vs_cvxpy=<x> max_rel_gap=<y>`` (targets: ``x >= 1000``,
``y <= 1e-9``).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from baselines.p3 import p3_objective, solve_p3
from baselines.p3_cvxpy import P3CvxpyProblem

__all__ = ["Args", "main", "random_instances"]


@dataclass(frozen=True)
class Args:
    n_cvxpy: int = 200
    n_batch: int = 10_000
    repeats: int = 20
    seed: int = 0
    solver: str = "CLARABEL"

    def __post_init__(self) -> None:
        for name in ("n_cvxpy", "n_batch", "repeats"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def random_instances(
    n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(c_u, c_d, rho, B_max)``: ``B_max`` log-uniform in [1 kHz, 30 MHz], full-band SNRs
    ``c/B_max`` log-uniform in [0.03, 3e6] (about -15 dB to 65 dB), ``rho`` log-uniform in
    [1e-3, 0.98]."""
    b = 10.0 ** rng.uniform(3.0, 7.5, n)
    c_u = b * 10.0 ** rng.uniform(-1.5, 6.5, n)
    c_d = b * 10.0 ** rng.uniform(-1.5, 6.5, n)
    rho = 10.0 ** rng.uniform(-3.0, np.log10(0.98), n)
    return c_u, c_d, rho, b


def parse_args(argv: Sequence[str] | None = None) -> Args:
    p = argparse.ArgumentParser(prog="python -m benchmarks.solvers", description=__doc__)
    p.add_argument("--n-cvxpy", type=int, default=Args.n_cvxpy)
    p.add_argument("--n-batch", type=int, default=Args.n_batch)
    p.add_argument("--repeats", type=int, default=Args.repeats)
    p.add_argument("--seed", type=int, default=Args.seed)
    p.add_argument("--solver", default=Args.solver)
    ns = p.parse_args(argv)
    return Args(ns.n_cvxpy, ns.n_batch, ns.repeats, ns.seed, ns.solver)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    rng = np.random.default_rng(args.seed)

    # cvxpy: one parametrized problem, re-solved.
    c_u, c_d, rho, b = random_instances(args.n_cvxpy, rng)
    problem = P3CvxpyProblem(args.solver)
    problem.solve(c_u[0], c_d[0], rho[0], b[0])  # compiles the problem (not timed)
    cvx_bu = np.empty(args.n_cvxpy)
    cvx_bd = np.empty(args.n_cvxpy)
    t0 = time.perf_counter()
    for i in range(args.n_cvxpy):
        sol = problem.solve(c_u[i], c_d[i], rho[i], b[i])
        cvx_bu[i], cvx_bd[i] = sol.bandwidth_ul_hz, sol.bandwidth_dl_hz
    t_cvx = (time.perf_counter() - t0) / args.n_cvxpy

    # Gap on the same instances, both objectives evaluated in numpy.
    fast = solve_p3(c_u, c_d, rho, b)
    f_fast = p3_objective(fast.bandwidth_ul_hz, fast.bandwidth_dl_hz, c_u, c_d, rho)
    f_cvx = p3_objective(cvx_bu, cvx_bd, c_u, c_d, rho)
    rel = (f_fast - f_cvx) / f_cvx
    max_gap = float(np.max(np.abs(rel)))

    # Fast solver: one batch, best of several runs.
    bc_u, bc_d, brho, bb = random_instances(args.n_batch, rng)
    solve_p3(bc_u, bc_d, brho, bb)  # warm-up
    best = np.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = solve_p3(bc_u, bc_d, brho, bb)
        best = min(best, time.perf_counter() - t0)
    t_fast = best / args.n_batch
    speedup = t_cvx / t_fast

    print(f"(P3) benchmark, seed {args.seed}")
    print(
        f"cvxpy/{problem.solver} parametrized re-solve: {t_cvx * 1e3:.4f} ms per solve "
        f"({args.n_cvxpy} re-solves)"
    )
    print(
        f"fast solve_p3: {t_fast * 1e6:.4f} us per instance (batch of {args.n_batch}, best of "
        f"{args.repeats}; {out.iterations} iterations)"
    )
    print(f"per-instance speedup (cvxpy / fast): {speedup:.1f}x")
    print(
        f"relative objective gap (fast - cvxpy)/cvxpy over {args.n_cvxpy} instances: "
        f"max |gap| {max_gap:.3e}, min {rel.min():.3e}, max {rel.max():.3e}"
    )
    print(f"speedup_vs_cvxpy={speedup:.1f} max_rel_gap={max_gap:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
