"""The joint multi-loop optimum against independent references (issue: schemes).

References: a fine brute-force grid over the bandwidth split between two loops (each loop's
UL/DL split by (P3), itself checked against cvxpy in test_p3), and scipy SLSQP with several
starts over all 2K (3K) variables. Plus KKT conditions, the stable domain and the dynamic
mode's convexity.
"""

from __future__ import annotations

import numpy as np
import pytest
from _helpers import JOINT_PER_LOOP_FIELDS
from scipy.optimize import minimize, minimize_scalar

from baselines.joint import JointProblem, solve_joint
from baselines.joint_newton import _evaluate
from baselines.p3 import solve_p3
from sc3env import LoopConfig
from sc3env.link import rate_bps


def random_problem(
    rng: np.random.Generator,
    k: int,
    *,
    cpu_shared: bool = False,
    cost_mode: str = "stationary",
    penalty_factor: float = 100.0,
) -> JointProblem:
    """A cell with heterogeneous loops whose margins at an equal split are O(n) bits, so that
    the allocation matters (some loops near their stability edge, some comfortable)."""
    n = rng.choice([10, 50, 100], k)
    d = rng.uniform(100, 1000, k)
    loops = [
        LoopConfig.paper(
            n_state=int(n[i]),
            distance_ul_m=float(d[i]),
            distance_dl_m=float(d[i] * rng.uniform(0.5, 2.0)),
            rho=float(rng.uniform(0.01, 0.1)),
            alpha_cycles_per_bit=float(rng.uniform(20, 200)),
            cycle_s=float(rng.choice([0.01, 0.02, 0.05])),
            lqr_scale=0.01 * float(n[i]),
            lqr_floor=0.01 * float(n[i]),
        )
        for i in range(k)
    ]
    fade = rng.exponential(size=(2, k))
    g_u = np.array([lp.gain_ul for lp in loops]) * fade[0]
    g_d = np.array([lp.gain_dl for lp in loops]) * fade[1]
    bandwidth = 2.5e5 * k * rng.uniform(0.5, 2.0)
    c_u = np.array([lp.power_ul_w / lp.noise_w_per_hz for lp in loops]) * g_u
    c_d = np.array([lp.power_dl_w / lp.noise_w_per_hz for lp in loops]) * g_d
    rho = np.array([lp.rho for lp in loops])
    cpu_each = 1e9 / 2 if cpu_shared else 1e9
    gamma = np.array([lp.alpha_cycles_per_bit for lp in loops]) / (rho * cpu_each)
    f_star = solve_p3(c_u, c_d, rho, bandwidth / k).objective_s_per_bit
    d_equal = np.array([lp.cycle_s for lp in loops]) / (f_star + gamma)
    a = np.maximum(d_equal - n * rng.uniform(-0.1, 1.0, k), 1.0)
    loops = [lp.replace(log2_det_a=float(a[i])) for i, lp in enumerate(loops)]
    scale = np.array([lp.lqr_scale for lp in loops])
    return JointProblem.from_loops(
        loops,
        bandwidth_hz=bandwidth,
        gain_ul=g_u,
        gain_dl=g_d,
        cpu_shared=cpu_shared,
        cpu_hz=1e9 * k / 2 if cpu_shared else None,
        cost_mode=cost_mode,
        penalty=penalty_factor * scale if cost_mode == "stationary" else None,
        entropy_state=(
            np.array([lp.noise_entropy_power for lp in loops]) * rng.uniform(1, 5, k)
            if cost_mode == "dynamic"
            else None
        ),
    )


def capped_objective(prob: JointProblem, x: np.ndarray) -> float:
    """The env's stationary objective at normalized x (K, p), computed independently of the
    solver's bookkeeping: sum of min(excess, penalty); an unstable loop costs its penalty."""
    with np.errstate(all="ignore"):
        c, _ = _evaluate(prob, x[None], derivatives=False)
    if prob.cost_mode == "dynamic":
        return float(c[0].sum())
    return float(np.minimum(c[0], prob.penalty[0]).sum())


def brute_force_two_loops(prob: JointProblem) -> float:
    """Grid of 20001 splits of the cell between two loops, refined by bounded search."""
    b = prob.bandwidth_hz[0]

    def value(share: np.ndarray) -> np.ndarray:
        share = np.atleast_1d(share)
        w = np.stack([share * b, (1.0 - share) * b], axis=-1)
        sol = solve_p3(prob.c_ul_hz[0], prob.c_dl_hz[0], prob.rho[0], np.maximum(w, 1e-9))
        x = np.stack([sol.bandwidth_ul_hz / b, sol.bandwidth_dl_hz / b], axis=-1)
        c, _ = _evaluate(prob, x, derivatives=False)
        c = np.where(w > 1e-9 * b, c, np.inf)
        return np.minimum(c, prob.penalty[0]).sum(axis=-1)

    grid = np.linspace(0.0, 1.0, 20001)
    v = value(grid)
    i = int(np.argmin(v))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = minimize_scalar(lambda s: value(s)[0], bounds=(lo, hi), method="bounded")
    return float(min(v[i], res.fun, prob.penalty[0].sum()))


def slsqp_reference(prob: JointProblem, rng: np.random.Generator, starts: int = 4) -> float:
    k = prob.shape[1]
    p = 3 if prob.cpu_shared else 2
    row_b = np.tile([1.0, 1.0, 0.0][:p], k)
    row_f = np.tile([0.0, 0.0, 1.0], k)
    cons = [{"type": "eq", "fun": lambda z: row_b @ z - 1.0, "jac": lambda z: row_b}]
    if p == 3:
        cons.append({"type": "eq", "fun": lambda z: row_f @ z - 1.0, "jac": lambda z: row_f})

    def f(z: np.ndarray) -> float:
        return capped_objective(prob, np.maximum(z.reshape(k, p), 1e-12))

    def jac(z: np.ndarray) -> np.ndarray:
        # The model's analytic gradient (itself checked by finite differences in the KKT
        # test); zero where a loop sits at its penalty cap.
        x = np.maximum(z.reshape(k, p), 1e-12)[None]
        with np.errstate(all="ignore"):
            c, _, grad, _ = _evaluate(prob, x)
        if prob.cost_mode == "stationary":
            grad = np.where((c < prob.penalty)[..., None], grad, 0.0)
        grad = np.where(np.isfinite(grad), grad, 0.0)
        return grad[0].ravel()

    best = float(prob.penalty[0].sum()) if prob.cost_mode == "stationary" else np.inf
    for s in range(starts):
        if s == 0:
            z0 = np.tile([0.9 / k, 0.1 / k] + ([1.0 / k] if p == 3 else []), (k, 1))
        else:
            z0 = rng.dirichlet(np.ones(2 * k)).reshape(k, 2)
            if p == 3:
                z0 = np.concatenate([z0, rng.dirichlet(np.ones(k))[:, None]], axis=1)
        res = minimize(
            f,
            z0.ravel(),
            jac=jac,
            method="SLSQP",
            bounds=[(1e-12, 1.0)] * (k * p),
            constraints=cons,
            options={"ftol": 1e-13, "maxiter": 200},
        )
        if all(abs(c["fun"](res.x)) < 1e-9 for c in cons):
            best = min(best, f(res.x))
    return best


@pytest.mark.parametrize("k", [2, 4, 8])
def test_never_worse_than_references(k: int) -> None:
    rng = np.random.default_rng(100 + k)
    n_instances = 100
    for i in range(n_instances):
        shared = k > 2 and i % 4 == 0
        prob = random_problem(rng, k, cpu_shared=shared)
        sol = solve_joint(prob)
        assert np.all(sol.optimality_gap == 0.0)
        # The solver's objective is what its allocation really costs.
        x = np.stack(
            [sol.bandwidth_ul_hz / prob.bandwidth_hz[0], sol.bandwidth_dl_hz / prob.bandwidth_hz[0]]
            + ([sol.cpu_hz / prob.cpu_hz[0]] if shared else []),
            axis=-1,
        )
        assert capped_objective(prob, x) == pytest.approx(float(sol.objective), rel=1e-12)
        assert sol.bandwidth_ul_hz.sum() + sol.bandwidth_dl_hz.sum() <= prob.bandwidth_hz[0] * (
            1 + 1e-12
        )
        ref = brute_force_two_loops(prob) if k == 2 else slsqp_reference(prob, rng, starts=2)
        assert sol.objective <= ref * (1 + 1e-6) + 1e-300, (i, sol.objective, ref)


@pytest.mark.parametrize("k", [2, 4, 8])
def test_never_beaten_by_simple_schemes(k: int) -> None:
    """Equal split of all 2K links, per-loop (P3) on equal shares, and random splits."""
    rng = np.random.default_rng(200 + k)
    for _ in range(40):
        prob = random_problem(rng, k)
        sol = solve_joint(prob)
        equal = np.full((k, 2), 0.5 / k)
        per_loop = solve_p3(prob.c_ul_hz[0], prob.c_dl_hz[0], prob.rho[0], prob.bandwidth_hz[0] / k)
        p3_equal = np.stack([per_loop.bandwidth_ul_hz, per_loop.bandwidth_dl_hz], -1)
        candidates = [equal, p3_equal / prob.bandwidth_hz[0]]
        candidates += [rng.dirichlet(np.ones(2 * k)).reshape(k, 2) for _ in range(20)]
        for x in candidates:
            assert sol.objective <= capped_objective(prob, x) * (1 + 1e-12)


@pytest.mark.parametrize("shared", [False, True])
def test_kkt_equal_marginal_cost_per_hz(shared: bool) -> None:
    """At the optimum every served loop has the same marginal cost per hertz on both links
    (and per cycle/s of CPU), equal to minus the price."""
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(60):
        prob = random_problem(rng, 4, cpu_shared=shared)
        sol = solve_joint(prob)
        served = sol.served
        if served.sum() < 2 or not np.all(sol.cost[served] < prob.penalty[0][served]):
            continue
        b = prob.bandwidth_hz[0]
        base = np.stack(
            [sol.bandwidth_ul_hz / b, sol.bandwidth_dl_hz / b]
            + ([sol.cpu_hz / prob.cpu_hz[0]] if shared else []),
            axis=-1,
        )
        with np.errstate(all="ignore"):
            _, _, grad, _ = _evaluate(prob, base[None])
        marg = grad[0]  # d cost / d (B / B_max): per hertz times B_max
        price = sol.price_bandwidth_per_hz * b
        np.testing.assert_allclose(marg[served, 0], -price, rtol=1e-6)
        np.testing.assert_allclose(marg[served, 1], -price, rtol=1e-6)
        if shared:
            np.testing.assert_allclose(
                marg[served, 2], -sol.price_cpu_per_hz * prob.cpu_hz[0], rtol=1e-6
            )
        checked += 1
    assert checked >= 20


def test_model_gradient_matches_finite_differences() -> None:
    """The analytic gradient that the KKT test relies on, against central differences."""
    rng = np.random.default_rng(5)
    for shared in (False, True):
        prob = random_problem(rng, 4, cpu_shared=shared)
        p = 3 if shared else 2
        for _ in range(10):
            x = rng.dirichlet(np.ones(2 * 4)).reshape(4, 2)
            if shared:
                x = np.concatenate([x, rng.dirichlet(np.ones(4))[:, None]], axis=1)
            with np.errstate(all="ignore"):
                c0, _, grad, _ = _evaluate(prob, x[None])
            ok = np.isfinite(c0[0]) & (c0[0] > 1e-12)
            for j in range(p):
                h = 1e-6 * x[:, j]
                xp, xm = x.copy(), x.copy()
                xp[:, j] += h
                xm[:, j] -= h
                with np.errstate(all="ignore"):
                    cp, _ = _evaluate(prob, xp[None], derivatives=False)
                    cm, _ = _evaluate(prob, xm[None], derivatives=False)
                    fd = (cp[0] - cm[0]) / (2 * h)
                np.testing.assert_allclose(grad[0][ok, j], fd[ok], rtol=1e-4)


def test_single_loop_is_algorithm_1() -> None:
    """K = 1: the joint optimum is the paper's (P3) split of the whole bandwidth."""
    loop = LoopConfig.paper()
    prob = JointProblem.from_loops([loop], bandwidth_hz=loop.bandwidth_hz, penalty=100.0)
    sol = solve_joint(prob)
    ref = solve_p3(loop.snr_coef_ul_hz, loop.snr_coef_dl_hz, loop.rho, loop.bandwidth_hz)
    assert sol.bandwidth_ul_hz[0] == pytest.approx(float(ref.bandwidth_ul_hz), rel=1e-12)
    r_u = rate_bps(sol.bandwidth_ul_hz[0], loop.snr_coef_ul_hz)
    r_d = rate_bps(sol.bandwidth_dl_hz[0], loop.snr_coef_dl_hz)
    g = 1 / (loop.rho * r_u) + 1 / r_d + loop.alpha_cycles_per_bit / (loop.rho * loop.cpu_hz)
    assert sol.task_bits[0] == pytest.approx(loop.cycle_s / g, rel=1e-12)


def test_unstabilizable_loop_is_given_up() -> None:
    """A loop that no allocation can stabilize costs its penalty and gets no bandwidth."""
    good = LoopConfig.paper(n_state=100, log2_det_a=500.0, lqr_scale=1.0)
    hopeless = LoopConfig.paper(n_state=100, log2_det_a=1e6, lqr_scale=1.0)
    prob = JointProblem.from_loops([good, hopeless], bandwidth_hz=1e6, penalty=100.0)
    sol = solve_joint(prob)
    assert sol.served.tolist() == [True, False]
    assert sol.cost[1] == 100.0
    assert sol.bandwidth_ul_hz[1] == 0.0 and sol.bandwidth_dl_hz[1] == 0.0
    alone = solve_joint(JointProblem.from_loops([good], bandwidth_hz=1e6, penalty=100.0))
    assert sol.cost[0] == pytest.approx(float(alone.cost[0]), rel=1e-10)


def test_batched_equals_one_by_one() -> None:
    rng = np.random.default_rng(3)
    probs = [random_problem(rng, 4) for _ in range(6)]
    stacked = JointProblem(
        **{
            f: np.stack([getattr(p, f)[0] for p in probs])
            for f in (*JOINT_PER_LOOP_FIELDS, "cpu_hz", "penalty")
        },
        bandwidth_hz=np.array([p.bandwidth_hz[0] for p in probs]),
    )
    batch = solve_joint(stacked)
    for i, p in enumerate(probs):
        one = solve_joint(p)
        np.testing.assert_allclose(batch.bandwidth_ul_hz[i], one.bandwidth_ul_hz, rtol=1e-9)
        assert batch.objective[i] == pytest.approx(float(one.objective), rel=1e-12)


def test_dynamic_mode_convex_and_optimal() -> None:
    """The myopic dynamic cost exp(log_coef - beta D) is not convex in G where D < n / ln 2,
    but it is convex in the bandwidths (D is concave in them): check midpoint convexity on
    random segments, then optimality against SLSQP."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        prob = random_problem(rng, 4, cost_mode="dynamic")
        for _ in range(20):
            x1 = rng.dirichlet(np.ones(8)).reshape(4, 2)
            x2 = rng.dirichlet(np.ones(8)).reshape(4, 2)
            mid = capped_objective(prob, 0.5 * (x1 + x2))
            assert mid <= 0.5 * (capped_objective(prob, x1) + capped_objective(prob, x2)) * (
                1 + 1e-12
            )
        sol = solve_joint(prob)
        ref = slsqp_reference(prob, rng, starts=2)
        assert sol.objective <= ref * (1 + 1e-6)


def test_invalid_problem_raises() -> None:
    loop = LoopConfig.paper()
    with pytest.raises(ValueError, match="bandwidth_hz"):
        JointProblem.from_loops([loop], bandwidth_hz=-1.0)
    with pytest.raises(ValueError, match="cost_mode"):
        JointProblem.from_loops([loop], bandwidth_hz=1e6, cost_mode="nope")
    with pytest.raises(ValueError, match="penalty"):
        JointProblem.from_loops([loop], bandwidth_hz=1e6, penalty=-1.0)


def test_bandwidth_for_task_bits_meets_target_exactly() -> None:
    """The 2-D Newton requirement against its definition (the (P3) value at W equals the
    target, and 1e-6 less bandwidth misses it) and against the nested bracketing solve."""
    from baselines.requirement import _LN2, _bandwidth_nested, bandwidth_for_task_bits

    rng = np.random.default_rng(7)
    n = 3000
    c_u, c_d = 10 ** rng.uniform(3, 10, (2, n))
    rho = rng.uniform(0.005, 0.5, n)
    gamma = rng.uniform(0.0, 1e-6, n)
    cycle = rng.choice([0.01, 0.05], n)
    limit = _LN2 * (1 / (rho * c_u) + 1 / c_d)
    target = limit * (1 + 10 ** rng.uniform(-3, 3, n))
    task_bits = cycle / (target + gamma)
    w = bandwidth_for_task_bits(c_u, c_d, rho, gamma, cycle, task_bits)
    assert np.all(np.isfinite(w)) and np.all(w > 0)
    f_at = solve_p3(c_u, c_d, rho, w).objective_s_per_bit
    np.testing.assert_allclose(f_at, target, rtol=1e-9)
    assert np.all(solve_p3(c_u, c_d, rho, w * (1 - 1e-6)).objective_s_per_bit > target)
    np.testing.assert_allclose(w, _bandwidth_nested(c_u, c_d, rho, target), rtol=1e-9)
    # Below the infinite-bandwidth limit nothing suffices; no task bits need no bandwidth.
    out = bandwidth_for_task_bits(c_u[:3], c_d[:3], rho[:3], 0.0, 1.0, [1 / limit[0], 0.0, -1.0])
    assert np.isinf(out[0]) and out[1] == 0.0 and out[2] == 0.0


def test_bandwidth_newton_equals_general_newton() -> None:
    """The closed-form 2x2 Newton path (per-loop CPU) and the general batched-linear-algebra
    path reach the same optimum and price from the same start."""
    from baselines.joint_newton import _BlockModel, _newton
    from baselines.served_sets import _start_point

    rng = np.random.default_rng(11)
    for _ in range(20):
        prob = random_problem(rng, 6)
        served = solve_joint(prob).served[None]
        with np.errstate(all="ignore"):
            x0 = _start_point(prob, served)
            c0, _ = _evaluate(prob, x0, derivatives=False)
        assert np.all(np.isfinite(c0[served]))  # the start is inside the domain
        with np.errstate(all="ignore"):
            xa, nua, _ = _newton(prob, x0, served, model=_BlockModel(prob))
            xb, nub, _ = _newton(prob, x0, served)
        np.testing.assert_allclose(xb, xa, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(nub, nua, rtol=1e-6)


def test_newton_final_evaluation_and_model_start() -> None:
    """``_newton(return_eval=True)`` returns the cost and task bits at its optimum exactly
    as a fresh evaluation gives them (the solver reuses them), and the start's two
    exponential-marginal steps leave few Newton iterations (default-like cells)."""
    from baselines.joint_newton import _newton
    from baselines.served_sets import _cost_and_bits, _start_point

    rng = np.random.default_rng(23)
    for i in range(20):
        prob = random_problem(rng, 3 + 5 * i)
        served = solve_joint(prob).served[None]
        with np.errstate(all="ignore"):
            x, nu, it, (c, d) = _newton(prob, _start_point(prob, served), served, return_eval=True)
            c_ref, d_ref = _cost_and_bits(prob, x)
            x2, nu2, it2 = _newton(prob, _start_point(prob, served), served)
        np.testing.assert_array_equal(c[served], c_ref[served])
        np.testing.assert_array_equal(d[served], d_ref[served])
        np.testing.assert_array_equal(x, x2)
        np.testing.assert_array_equal(nu, nu2)
        assert it == it2 <= 6


def test_branch_and_bound_equals_enumeration(monkeypatch: pytest.MonkeyPatch) -> None:
    """The dual-bounded search over served sets (used above ENUMERATE_MAX_K loops) finds the
    optimum of exhaustive enumeration, with a proven gap of 0, on instances whose root is
    not proven optimal (low penalties: giving loops up pays)."""
    import baselines.joint as joint
    from baselines.joint import enumerate_served_sets

    monkeypatch.setattr(joint, "ENUMERATE_MAX_K", 0)

    rng = np.random.default_rng(5)
    dropped = set()
    for i in range(40):
        k = 5 + i % 4
        prob = random_problem(rng, k, penalty_factor=float(np.exp(rng.uniform(0.0, 3.0))))
        exact = enumerate_served_sets(prob)
        searched = solve_joint(prob)
        dropped.add(int(k - exact.served.sum()))
        assert searched.optimality_gap <= 1e-9 * searched.objective
        assert searched.objective <= exact.objective * (1 + 1e-9) + 1e-12
        assert exact.objective <= searched.objective * (1 + 1e-9) + 1e-12
    assert len(dropped) >= 2  # optima give up different numbers of loops
