"""Shared CPU in congested cells (issue 11): a served set may fit only with unequal CPU
shares. The solver and its exhaustive check are compared with a reference that shares none
of their code past the requirement of one loop: each set's feasibility from a fine CPU grid
(the least bandwidth over every split, by a Lagrangian over tabulated requirements), then
SLSQP on the closed-form costs from that feasible start."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from _helpers import JOINT_PER_LOOP_FIELDS
from scipy.optimize import minimize
from test_joint_congested import congested_problem, unequal_cpu_share_cell

import baselines.joint as joint
from baselines.joint import (
    JointProblem,
    bandwidth_for_task_bits,
    enumerate_served_sets,
    penalty_task_bits,
    solve_joint,
)
from baselines.p3 import solve_p3
from sc3env.control import excess_cost

REL = 1e-6
LN2 = np.log(2.0)


def _inv_rate(b, c, w=1.0):
    """``w / R(b)`` with ``R = b log2(1 + c/b)``, and its derivative."""
    lg = np.log1p(c / b) / LN2
    r = b * lg
    r1 = lg - c / ((b + c) * LN2)
    return w / r, -w * r1 / r**2


def _set_cost(p: dict, x: np.ndarray) -> tuple[float, np.ndarray]:
    """Sum of the served loops' costs at normalized ``x = (bu, bd, y)`` (closed forms),
    with its gradient; a huge value outside the domain (SLSQP backtracks)."""
    k = p["k"]
    bu, bd, y = x[:k] * p["b"], x[k : 2 * k] * p["b"], x[2 * k :]
    with np.errstate(all="ignore"):
        u, u1 = _inv_rate(bu, p["cu"], 1.0 / p["rho"])
        v, v1 = _inv_rate(bd, p["cd"])
        gam = p["g"] / y
        g = u + v + gam
        d = p["t"] / g
        z = 2.0 * LN2 * (d - p["a"]) / p["n"]
        e = np.expm1(z)
        c = p["s"] / e
    if not (np.all(np.isfinite(c)) and np.all(z > 0) and np.all(x > 0)):
        return 1e6 * p["pen_total"], np.zeros_like(x)
    dc_dd = -p["s"] * (e + 1.0) * (2.0 * LN2 / p["n"]) / e**2
    dc_dg = dc_dd * (-p["t"] / g**2)
    grad = np.concatenate([dc_dg * u1 * p["b"], dc_dg * v1 * p["b"], dc_dg * (-gam / y)])
    return float(c.sum()), grad


def _constraints(kk: int) -> list[dict]:
    """Bandwidth and CPU budgets on normalized ``x = (bu, bd, y)`` of ``kk`` loops."""
    ones, zeros = np.ones(kk), np.zeros(kk)
    return [
        {
            "type": "ineq",
            "fun": lambda x: 1.0 - x[: 2 * kk].sum(),
            "jac": lambda x: -np.r_[ones, ones, zeros],
        },
        {
            "type": "ineq",
            "fun": lambda x: 1.0 - x[2 * kk :].sum(),
            "jac": lambda x: -np.r_[zeros, zeros, ones],
        },
    ]


def reference_optimum(prob: JointProblem, grid: int = 4000) -> float:
    """Best served set by exhaustion: feasible iff a split of the CPU grid (y in (0, 1],
    log-spaced from each loop's least share) leaves the set's least total bandwidth below
    the cell; then its convex problem by SLSQP from that point. Sets are tried by a lower
    bound (each served loop's cost with the whole cell and CPU), which prunes."""
    k = prob.shape[1]
    get = {f: getattr(prob, f)[0] for f in ("c_ul_hz", "c_dl_hz", "rho", "cycle_s", "penalty")}
    cu, cd, rho, t, pen = (get[f] for f in ("c_ul_hz", "c_dl_hz", "rho", "cycle_s", "penalty"))
    n, a, s = prob.n_state[0], prob.log2_det_a[0], prob.lqr_scale[0]
    b, f_max = float(prob.bandwidth_hz[0]), float(prob.cpu_hz[0])
    g = prob.alpha_cycles_per_bit[0] / (rho * f_max)
    d_pen = penalty_task_bits(a, n, s, pen, strict=True)
    limit = LN2 * (1.0 / (rho * cu) + 1.0 / cd)
    room = t / d_pen - limit
    y_min = np.where(room > 0, g / np.where(room > 0, room, 1.0), np.inf)
    # Tabulated least bandwidth at each CPU share, log-spaced from the least share to 1.
    y_lo = np.minimum(y_min * (1 + 1e-6), 1.0)
    y = np.exp(np.linspace(np.log(y_lo), 0.0, grid).T)  # (K, grid)
    w_tab = bandwidth_for_task_bits(
        cu[:, None], cd[:, None], rho[:, None], g[:, None] / y, t[:, None], d_pen[:, None]
    )
    alone = w_tab[:, -1]
    allowed = (alone < b) & (y_min < 1.0)
    # Each loop's cost with everything: a lower bound on its cost in any set.
    h = solve_p3(cu, cd, rho, np.full(k, b)).objective_s_per_bit
    with np.errstate(all="ignore"):
        c_alone = np.minimum(excess_cost(t / (h + g), n, a, s), pen)
    p = {"k": 0, "b": b, "pen_total": float(pen.sum())}
    best = float(pen.sum())
    sets = []
    for m in range(1, 2**k):
        served = ((m >> np.arange(k)) & 1).astype(bool)
        if np.all(allowed | ~served):
            sets.append((float(np.where(served, c_alone, pen).sum()), m, served))
    sets.sort(key=lambda e: e[0])
    for bound, _, served in sets:
        if bound >= best:
            break
        idx = np.flatnonzero(served)
        wt, yt = w_tab[idx], y[idx]
        # Least total bandwidth with sum y <= 1: the CPU price where the shares fit.
        lo, hi = -60.0, 60.0
        pick = None
        for _ in range(80):
            mu = np.exp(0.5 * (lo + hi)) * b
            j = np.argmin(np.where(np.isfinite(wt), wt + mu * yt, np.inf), axis=1)
            rows = np.arange(idx.size)
            if yt[rows, j].sum() <= 1.0:
                hi, pick = 0.5 * (lo + hi), j
            else:
                lo = 0.5 * (lo + hi)
        if pick is None:
            continue
        rows = np.arange(idx.size)
        w0, y0 = wt[rows, pick], yt[rows, pick]
        if not w0.sum() < b * (1 - 1e-9):
            continue
        # Start: the requirements, the rest shared equally (UL/DL by the channels' ratio).
        w0 = w0 + (b - w0.sum()) / idx.size * (1 - 1e-6)
        y0 = y0 / y0.sum() * (1 - 1e-9)
        split = solve_p3(cu[idx], cd[idx], rho[idx], w0)
        x0 = np.concatenate([split.bandwidth_ul_hz / b, split.bandwidth_dl_hz / b, y0])
        p.update(
            k=idx.size,
            cu=cu[idx],
            cd=cd[idx],
            rho=rho[idx],
            g=g[idx],
            t=t[idx],
            a=a[idx],
            n=n[idx],
            s=s[idx],
        )
        kk = idx.size
        cons = _constraints(kk)
        # SLSQP may stop slightly outside the constraints ("positive directional
        # derivative"): scaled back in, and restarted from there (several starts).
        x, val = x0, _set_cost(p, x0)[0]
        for _ in range(3):
            res = minimize(
                lambda x: _set_cost(p, x),
                x,
                jac=True,
                method="SLSQP",
                bounds=[(1e-12, 1.0)] * (3 * kk),
                constraints=cons,
                options={"ftol": 1e-15, "maxiter": 500},
            )
            xr = res.x.copy()
            xr[: 2 * kk] /= max(1.0, xr[: 2 * kk].sum())
            xr[2 * kk :] /= max(1.0, xr[2 * kk :].sum())
            vr = _set_cost(p, xr)[0]
            if not vr < val * (1 - 1e-13):
                break
            x, val = xr, vr
        best = min(best, val + float(pen[~served].sum()))
    return best


def tight_shared_problem(rng: np.random.Generator, k: int) -> JointProblem:
    """A congested shared-CPU cell (5-100% of the bandwidth need) whose CPU pool is
    tight: scaled so the loops' least shares sum to 0.1-0.6 of it, their CPU loads
    (cycles per bit) spread over two decades."""
    load = float(np.exp(rng.uniform(np.log(0.05), 0.0)))
    prob = congested_problem(rng, k, load, cpu_shared=True)
    # CPU loads spread over two decades: unequal shares matter.
    alpha = prob.alpha_cycles_per_bit[0] * 10 ** rng.uniform(-1.0, 1.0, k)
    prob = replace(prob, alpha_cycles_per_bit=alpha)
    rho, t = prob.rho[0], prob.cycle_s[0]
    d_pen = penalty_task_bits(
        prob.log2_det_a[0], prob.n_state[0], prob.lqr_scale[0], prob.penalty[0], strict=True
    )
    limit = LN2 * (1.0 / (rho * prob.c_ul_hz[0]) + 1.0 / prob.c_dl_hz[0])
    # CPU (cycles/s) each loop needs with infinite bandwidth.
    f_min = prob.alpha_cycles_per_bit[0] / (rho * (t / d_pen - limit))
    f_min = np.where(f_min > 0, f_min, 0.0)
    pool = f_min.sum() / rng.uniform(0.1, 0.6)
    fields = {f: getattr(prob, f)[0] for f in (*JOINT_PER_LOOP_FIELDS, "penalty")}
    return JointProblem(**fields, bandwidth_hz=prob.bandwidth_hz[0], cpu_hz=pool, cpu_shared=True)


def _equal_share_fits(prob: JointProblem, served: np.ndarray) -> bool:
    rho, t = prob.rho[0], prob.cycle_s[0]
    d_pen = penalty_task_bits(
        prob.log2_det_a[0], prob.n_state[0], prob.lqr_scale[0], prob.penalty[0], strict=True
    )
    gam = prob.alpha_cycles_per_bit[0] * served.sum() / (rho * prob.cpu_hz[0])
    with np.errstate(all="ignore"):
        w = bandwidth_for_task_bits(prob.c_ul_hz[0], prob.c_dl_hz[0], rho, gam, t, d_pen)
    return bool(w[served].sum() < prob.bandwidth_hz[0])


def _check(prob: JointProblem, ref: float) -> None:
    for sol in (solve_joint(prob), enumerate_served_sets(prob)):
        obj = float(np.ravel(sol.objective)[0])
        assert obj == pytest.approx(ref, rel=REL)
        assert float(np.ravel(sol.optimality_gap)[0]) <= REL * obj
        used = np.sum(sol.bandwidth_ul_hz + sol.bandwidth_dl_hz)
        assert used <= float(prob.bandwidth_hz[0]) * (1 + 1e-9)
        assert np.sum(np.ravel(sol.cpu_hz)[np.ravel(sol.served)]) <= float(prob.cpu_hz[0]) * (
            1 + 1e-9
        )


def test_k5_instance_that_fits_only_with_unequal_shares() -> None:
    """The measured case (seed 77, second draw): HEAD and the exhaustive check both gave
    37.0 with a gap of 0; the best set (loops 1-4) needs unequal CPU shares."""
    prob = unequal_cpu_share_cell()
    sol = solve_joint(prob)
    assert not _equal_share_fits(prob, sol.served)
    ref = reference_optimum(prob)
    assert ref == pytest.approx(10.740534520641146, rel=REL)
    _check(prob, ref)


# Draws (1-based, seed 12345) where HEAD's equal-share start gave a worse set with gap 0,
# K = 3..8: e.g. #313 (K = 7) 47.94 for 7.106, #99 (K = 3) 41.06 for 28.38.
FLAWED = (99, 111, 129, 149, 164, 218, 237, 244, 313, 317, 353)


def test_tight_cpu_congested_equals_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """K = 3..8, bandwidth 5-100% of the need, CPU pools where equal shares fail: the
    solver (its own enumeration of small cells, and its search) and the exhaustive check
    equal the reference within 1e-6, certified; the first draws and those HEAD got wrong."""
    rng = np.random.default_rng(12345)
    ks = set()
    for n in range(1, max(FLAWED) + 1):
        k = int(rng.integers(3, 9))
        prob = tight_shared_problem(rng, k)
        if n <= 6 or n in FLAWED:
            ref = reference_optimum(prob)
            _check(prob, ref)
            with monkeypatch.context() as m:
                m.setattr(joint, "ENUMERATE_MAX_K", 0)
                _check(prob, ref)
            ks.add(k)
    assert ks == set(range(3, 9))
