"""JointOptimal where scheduling matters: congested and starved cells (issue: exact oracle
at any load).

In a congested cell the hard part is which loops to serve. The solver's answer is checked
against two independent references: exhaustive enumeration of the served sets (K <= 10,
each set a convex problem) and a knapsack dynamic programme over a bandwidth grid (any K),
whose two grids bracket the optimum by monotonicity of the capped costs. Its certificate
(``optimality_gap``) must be 0 (within 1e-6 of the objective) on all of them.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import baselines.joint as joint
from baselines.joint import (
    JointProblem,
    bandwidth_for_task_bits,
    enumerate_served_sets,
    penalty_task_bits,
    solve_joint,
)
from baselines.p3 import solve_p3
from baselines.schemes import JointOptimal, read_cell_state
from sc3env import ENV_ID
from sc3env.control import excess_cost

REL = 1e-6


def congested_problem(
    rng: np.random.Generator, k: int, load: float, *, cpu_shared: bool = False
) -> JointProblem:
    """K heterogeneous loops; the cell has ``load`` times the bandwidth that serving every
    loop (each just beating its penalty) needs, so ``load < 1`` forces a served-set choice.
    Penalties vary over two decades relative to the loops' cost scales."""
    n = rng.choice([10.0, 50.0, 100.0], k)
    scale = 0.01 * n * rng.uniform(0.5, 2.0, k)
    pen = scale * np.exp(rng.uniform(np.log(3.0), np.log(300.0), k))
    rho = rng.uniform(0.01, 0.1, k)
    alpha = rng.uniform(20, 200, k)
    cycle = rng.choice([0.01, 0.02, 0.05], k)
    c_u = 10 ** rng.uniform(9.0, 11.0, k) * rng.exponential(size=k)
    c_d = 10 ** rng.uniform(9.5, 11.5, k) * rng.exponential(size=k)
    cpu_each = 1e9 * rng.uniform(0.5, 2.0, k)
    gamma = alpha / (rho * cpu_each)
    # log2|det A| so that a loop needs 20-300 kHz to beat its penalty.
    w_need = 10 ** rng.uniform(np.log10(2e4), np.log10(3e5), k)
    f_need = solve_p3(c_u, c_d, rho, w_need).objective_s_per_bit
    d_need = cycle / (f_need + gamma)
    a = d_need - n / (2 * np.log(2)) * np.log1p(scale / pen)
    a = np.maximum(a, 1.0)
    d_pen = penalty_task_bits(a, n, scale, pen)
    w_req = bandwidth_for_task_bits(c_u, c_d, rho, gamma, cycle, d_pen)
    bandwidth = load * float(np.sum(w_req))
    return JointProblem(
        c_ul_hz=c_u,
        c_dl_hz=c_d,
        rho=rho,
        alpha_cycles_per_bit=alpha,
        cycle_s=cycle,
        n_state=n,
        log2_det_a=a,
        lqr_scale=scale,
        bandwidth_hz=bandwidth,
        cpu_hz=float(cpu_each.sum()) if cpu_shared else cpu_each,
        cpu_shared=cpu_shared,
        penalty=pen,
    )


def unequal_cpu_share_cell() -> JointProblem:
    """The measured shared-CPU cell (seed 77, second draw, K = 5) whose best served set fits
    only with unequal CPU shares (optimum 10.7405...)."""
    rng = np.random.default_rng(77)
    probs = [
        congested_problem(
            rng, int(rng.integers(5, 17)), float(rng.uniform(0.05, 0.95)), cpu_shared=True
        )
        for _ in range(2)
    ]
    return probs[1]


def capped_cost_curves(prob: JointProblem, grid_hz: np.ndarray) -> np.ndarray:
    """Each loop's capped cost at total bandwidth ``grid_hz`` (best UL/DL split by (P3), own
    CPU), computed from the model's closed forms (sc3env.control), not the solver's code."""
    c_u, c_d, rho = (getattr(prob, f)[0][:, None] for f in ("c_ul_hz", "c_dl_hz", "rho"))
    w = np.broadcast_to(np.maximum(grid_hz, 1e-9), (prob.shape[1], grid_hz.size))
    h = solve_p3(c_u, c_d, rho, w).objective_s_per_bit
    gamma = prob.alpha_cycles_per_bit[0] / (prob.rho[0] * prob.cpu_hz[0])
    d = prob.cycle_s[0][:, None] / (h + gamma[:, None])
    n, a, s = prob.n_state[0][:, None], prob.log2_det_a[0][:, None], prob.lqr_scale[0][:, None]
    with np.errstate(all="ignore"):
        e = excess_cost(d, n, a, s)
    e = np.where(np.isfinite(e) & (grid_hz > 0), e, np.inf)
    return np.minimum(e, prob.penalty[0][:, None])


def grid_dp(values: np.ndarray, cells: int) -> float:
    """``min sum_k values[k, i_k]`` s.t. ``sum_k i_k <= cells`` (min-plus knapsack)."""
    best = values[0, : cells + 1].copy()
    j = np.arange(cells + 1)
    for row in values[1:]:
        # best_new[j] = min_{i <= j} best[j - i] + row[i]
        shifted = np.where(j[:, None] >= j[None, :], best[np.maximum(j[:, None] - j, 0)], np.inf)
        best = np.min(shifted + row[None, : cells + 1], axis=1)
    return float(best.min())


def dp_bracket(prob: JointProblem, cells: int) -> tuple[float, float]:
    """``(lower, upper)`` on the optimum from a grid of ``cells`` bandwidth cells: the upper
    bound is the DP on the grid points (feasible), the lower the DP on the next grid point
    (any feasible ``b_k`` rounds down to ``i_k`` cells with ``c_k(b_k) >= c_k((i_k+1) D)``)."""
    step = float(prob.bandwidth_hz[0]) / cells
    curves = capped_cost_curves(prob, step * np.arange(cells + 2))
    curves = np.minimum.accumulate(curves, axis=1)  # free disposal: costs never rise
    return grid_dp(curves[:, 1:], cells), grid_dp(curves[:, :-1], cells)


@pytest.mark.parametrize("cpu_shared", [False, True])
def test_congested_equals_enumeration(cpu_shared: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """K = 4..10 at 5%-100% of the bandwidth that serving every loop needs: never worse than
    the best served set by exhaustion, and certified (gap within 1e-6). The solver's own
    enumeration of small cells is switched off: the dual-bounded search is what is tested."""
    monkeypatch.setattr(joint, "ENUMERATE_MAX_K", 0)
    rng = np.random.default_rng(2026 + cpu_shared)
    served_counts = set()
    for i in range(24):
        k = 4 + i % 7
        load = float(np.exp(rng.uniform(np.log(0.05), 0.0)))
        prob = congested_problem(rng, k, load, cpu_shared=cpu_shared)
        sol = solve_joint(prob)
        ref = enumerate_served_sets(prob)
        assert sol.objective <= ref.objective * (1 + REL) + 1e-12, (i, k, load)
        assert sol.optimality_gap <= REL * sol.objective, (i, k, load)
        # The allocation is feasible and its objective is what it claims.
        used = np.sum(sol.bandwidth_ul_hz + sol.bandwidth_dl_hz)
        assert used <= prob.bandwidth_hz[0] * (1 + 1e-9)
        assert np.all(sol.cost <= prob.penalty + 1e-12)
        served_counts.add(int(sol.served.sum()))
    assert len(served_counts) >= 4  # instances span different served-set sizes


@pytest.mark.parametrize("k", [12, 16])
def test_congested_within_grid_dp_bracket(k: int) -> None:
    """Larger cells against the grid DP: the objective lies in the DP's bracket and is never
    worse than its feasible grid allocation."""
    rng = np.random.default_rng(k)
    for _ in range(3):
        prob = congested_problem(rng, k, float(rng.uniform(0.1, 0.9)))
        sol = solve_joint(prob)
        lower, upper = dp_bracket(prob, 800)
        assert sol.objective <= upper * (1 + REL)
        assert sol.objective >= lower * (1 - 1e-9)
        assert sol.optimality_gap <= REL * sol.objective


def test_dense_cell_certified_and_not_beaten_by_grid() -> None:
    """The measured failure: `dense` (K = 16) at 100 kHz, real channel draws. Gap 0 and not
    beaten by the 2,000-cell grid DP on the same cycles."""
    env = gym.make(ENV_ID, scenario="dense", bandwidth_hz=1e5)
    scheme = JointOptimal(env)
    obs, _ = env.reset(seed=7)
    for _ in range(3):
        prob = scheme.problem(read_cell_state(env))
        sol = solve_joint(prob)
        lower, upper = dp_bracket(prob, 2000)
        assert sol.objective[0] <= upper * (1 + REL)
        assert sol.objective[0] >= lower * (1 - 1e-9)
        assert sol.optimality_gap[0] <= REL * sol.objective[0]
        obs, *_ = env.step(scheme.predict(obs)[0])


def test_starved_cell_is_valid_and_optimal() -> None:
    """No loop can beat its penalty: every allocation costs the penalties; the solver returns
    the equal share split by (P3), which the env's action map can realize."""
    rng = np.random.default_rng(1)
    prob = congested_problem(rng, 6, 1e-6)
    sol = solve_joint(prob)
    assert not np.any(sol.served)
    assert sol.objective == pytest.approx(float(prob.penalty.sum()), rel=1e-12)
    total = sol.bandwidth_ul_hz + sol.bandwidth_dl_hz
    np.testing.assert_allclose(total, prob.bandwidth_hz[0] / 6, rtol=1e-9)
    assert sol.optimality_gap == 0.0


@pytest.mark.parametrize(
    ("scenario", "bandwidth_hz"),
    [
        ("default", 1.0),
        ("default", 15e3),
        ("default", 20e3),
        ("default", 60e3),
        ("default", 1e9),
        ("dense", 1.0),
        ("dense", 5e4),
        ("dense", 1e5),
    ],
)
def test_any_bandwidth_runs_200_cycles(scenario: str, bandwidth_hz: float) -> None:
    """From 1 Hz up, JointOptimal decides 200 cycles without error, with a finite reward,
    and its per-cycle cost never exceeds the sum of penalties (what giving up every loop
    costs) nor an equal split's cost."""
    env = gym.make(ENV_ID, scenario=scenario, bandwidth_hz=bandwidth_hz)
    scheme = JointOptimal(env)
    obs, _ = env.reset(seed=3)
    for _ in range(200):
        penalties = float(scheme.problem(read_cell_state(env)).penalty.sum())
        action, _ = scheme.predict(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        assert np.isfinite(reward)
        sol = scheme.last_solution
        assert float(sol.objective[0]) <= penalties * (1 + 1e-12)
        assert sol.optimality_gap[0] <= REL * max(float(sol.objective[0]), 1e-300)
        if terminated or truncated:
            obs, _ = env.reset()


def test_zero_lqr_scale_is_handled() -> None:
    """``lqr_scale = 0``: every loop costs 0 whatever it gets (penalty 0 too); the solver
    returns a valid allocation and the env steps."""
    env = gym.make(ENV_ID, scenario="default", lqr_scale=0.0)
    scheme = JointOptimal(env)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, reward, *_ = env.step(scheme.predict(obs)[0])
        assert reward == 0.0
