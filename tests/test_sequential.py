"""The sequential problem (dynamic cost mode): clairvoyant program, certified bound, MPC.

Checked against independent methods: the env itself (replay), :mod:`sc3env` pure functions,
the (P3) solver, a brute-force grid over a tiny episode, and the myopic JointOptimal.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

import sc3env  # noqa: F401
from baselines.p3 import solve_p3
from baselines.schemes import EqualShare, JointOptimal, RandomScheme
from baselines.sequential import (
    MPC,
    MPC1,
    Clairvoyant,
    SequentialProblem,
    lagrangian_bound,
    schedule_cost,
    solve_sequential,
)
from evaluation.rollout import run_episode
from sc3env import ENV_ID
from sc3env.control import dynamic_entropy_step


def _env(**kw):
    env = gym.make(ENV_ID, **{"scenario": "default", "cost_mode": "dynamic", **kw})
    return env


def _replay(seed: int, kw: dict) -> tuple[float, Clairvoyant]:
    holder: dict[str, Clairvoyant] = {}

    def make(env):
        holder["p"] = Clairvoyant(env)
        return holder["p"]

    res = run_episode(make, {"scenario": "default", "cost_mode": "dynamic", **kw}, seed)
    return res.summed_excess_cost, holder["p"]


@pytest.mark.parametrize(("seed", "kw"), [(11, {}), (12, {"scenario": "vehicular"})])
def test_replayed_clairvoyant_equals_objective(seed: int, kw: dict) -> None:
    kw = {"horizon": 40, **kw}
    cost, pol = _replay(seed, kw)
    plan, bound = pol.last_plan, pol.last_bound
    assert plan is not None and bound is not None
    # The env's replay, the float64 recursion and the program's value agree.
    assert cost == pytest.approx(plan.objective, rel=1e-6)
    assert plan.mean_cost == pytest.approx(plan.objective, rel=1e-6)
    # No loop-cycle reached the cap, so the bound is the program's value (strong duality).
    assert not bound.cap_can_pay
    assert bound.bound <= cost
    assert bound.bound == pytest.approx(cost, rel=1e-5)


def test_bound_below_every_policy_on_random_traces() -> None:
    rng = np.random.default_rng(2024)
    policies = {
        "JointOptimal": JointOptimal,
        "MPC-H2": lambda env: MPC(env, horizon=2),
        "EqualShare": EqualShare,
        "Random": lambda env: RandomScheme(env, seed=3),
    }
    from agents import load_agent

    agent = load_agent("agents/trained/ppo_default_dynamic")  # trained on default, K = 4
    policies["agent"] = lambda env: agent.for_env(env)
    for scenario in ("default", "vehicular"):
        seed = int(rng.integers(0, 2**31))
        kw = {"scenario": scenario, "horizon": 15}
        clair, pol = _replay(seed, kw)
        bound = pol.last_bound.bound
        assert bound <= clair * (1 + 1e-9)
        for name, make in policies.items():
            cost = run_episode(make, {"cost_mode": "dynamic", **kw}, seed).summed_excess_cost
            assert bound <= cost * (1 + 1e-9), (scenario, name, bound, cost)
            assert np.isfinite(cost)


def test_bound_valid_where_the_cap_pays() -> None:
    # A tiny penalty makes giving a loop up cheap: the myopic optimum does, the convex
    # program cannot, and the bound must still sit below every policy (cap included).
    kw = {"scenario": "vehicular", "horizon": 25, "unstable_penalty": 0.3}
    env = _env(**kw)
    env.reset(seed=5)
    prob = SequentialProblem.from_env(env)
    plan = solve_sequential(prob)
    bound = lagrangian_bound(prob, plan.price_per_hz)
    assert bound.cap_can_pay
    assert bound.bound < plan.objective
    for make in (JointOptimal, EqualShare, lambda e: MPC(e, horizon=2)):
        cost = run_episode(make, {"cost_mode": "dynamic", **kw}, 5).summed_excess_cost
        assert bound.bound <= cost * (1 + 1e-9)
    assert bound.bound <= plan.mean_cost


def test_bound_at_any_prices_and_program_prices_best() -> None:
    env = _env(horizon=20)
    env.reset(seed=7)
    prob = SequentialProblem.from_env(env)
    plan = solve_sequential(prob)
    best = lagrangian_bound(prob, plan.price_per_hz).bound
    rng = np.random.default_rng(0)
    for scale in (0.0, 0.5, 2.0):
        prices = plan.price_per_hz * scale * rng.uniform(0.5, 1.5, prob.n_cycles)
        lb = lagrangian_bound(prob, prices).bound
        assert lb <= plan.mean_cost * (1 + 1e-9)  # weak duality at any prices
        assert lb <= best + 1e-7 * abs(best)  # the program's prices maximize the dual


def test_single_loop_takes_the_whole_band_at_the_p3_split() -> None:
    # One loop: the optimum gives it the whole band each cycle, split as (P3) says.
    env = _env(n_loops=1, horizon=15)
    env.reset(seed=3)
    prob = SequentialProblem.from_env(env)
    plan = solve_sequential(prob)
    total = plan.bandwidth_ul_hz + plan.bandwidth_dl_hz
    np.testing.assert_allclose(total, prob.bandwidth_hz, rtol=1e-6)
    p3 = solve_p3(prob.c_ul_hz[:, 0], prob.c_dl_hz[:, 0], prob.rho[0], prob.bandwidth_hz)
    np.testing.assert_allclose(plan.bandwidth_ul_hz[:, 0], p3.bandwidth_ul_hz, rtol=1e-4)
    full_u = p3.bandwidth_ul_hz[:, None]
    full_d = p3.bandwidth_dl_hz[:, None]
    cost, _ = schedule_cost(prob, full_u, full_d)
    assert plan.objective == pytest.approx(cost.sum(axis=1).mean(), rel=1e-6)


def test_tiny_episode_matches_brute_force_grid() -> None:
    # Two loops, two cycles: a grid over each cycle's share (each loop split by (P3)), the
    # recursion evaluated with sc3env's own step on the whole grid at once.
    env = _env(n_loops=2, horizon=2, scenario="vehicular")
    env.reset(seed=1)
    prob = SequentialProblem.from_env(env)
    plan = solve_sequential(prob)
    shares = np.linspace(1e-4, 1 - 1e-4, 401)
    w = np.stack([shares, 1 - shares], axis=1)  # (S, K)
    bits = []
    for t in range(2):
        sol = solve_p3(prob.c_ul_hz[t], prob.c_dl_hz[t], prob.rho, w * prob.bandwidth_hz)
        comp = prob.alpha_cycles_per_bit / (prob.rho * prob.cpu_hz)
        bits.append(prob.cycle_s / (sol.objective_s_per_bit + comp))  # (S, K)
    cap = 1.0 + prob.unstable_penalty
    step = functools.partial(
        dynamic_entropy_step,
        n_state=prob.n_state,
        log2_det_a=prob.log2_det_a,
        noise_entropy_power=1.0,
    )
    r1 = np.minimum(step(prob.entropy_ratio0, bits[0]), cap)  # (S0, K)
    r2 = np.minimum(step(r1[:, None, :], bits[1][None, :, :]), cap)  # (S0, S1, K)
    total = (prob.weight * (r1 - 1)).sum(-1)[:, None] + (prob.weight * (r2 - 1)).sum(-1)
    best = float(total.min()) / 2
    assert plan.mean_cost <= best * (1 + 1e-7)  # the program is at least as good as the grid
    assert plan.mean_cost >= best * (1 - 2e-3)  # and the grid (step 1/400) comes close


def test_mpc_horizon_one_is_the_myopic_joint_optimum() -> None:
    kw = {"scenario": "default", "cost_mode": "dynamic", "horizon": 30}
    for seed in (21, 22):
        jo = run_episode(JointOptimal, kw, seed)
        m1 = run_episode(MPC1, kw, seed)
        assert m1.summed_excess_cost == pytest.approx(jo.summed_excess_cost, rel=1e-6)
        # Cycle by cycle (the optimum is flat across loops: allocations agree less closely).
        np.testing.assert_allclose(m1.excess_cost.sum(1), jo.excess_cost.sum(1), rtol=5e-6)
        np.testing.assert_allclose(m1.bandwidth_ul_hz, jo.bandwidth_ul_hz, rtol=2e-4)
        np.testing.assert_allclose(m1.bandwidth_dl_hz, jo.bandwidth_dl_hz, rtol=2e-4)


def test_mpc_lookahead_never_worse_than_myopic_much_and_deterministic() -> None:
    kw = {"scenario": "vehicular", "horizon": 30}
    a = run_episode(lambda env: MPC(env, horizon=3), kw, 4)
    b = run_episode(lambda env: MPC(env, horizon=3), kw, 4)
    np.testing.assert_array_equal(a.excess_cost, b.excess_cost)
    jo = run_episode(JointOptimal, kw, 4)
    clair, _ = _replay(4, kw)
    assert clair <= a.summed_excess_cost * (1 + 1e-7)
    assert a.summed_excess_cost < jo.summed_excess_cost  # planning helps on this preset


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="dynamic"):
        Clairvoyant(gym.make(ENV_ID, scenario="default"))
    with pytest.raises(ValueError, match="per_loop"):
        MPC(_env(cpu_mode="shared"))
    with pytest.raises(ValueError, match="horizon"):
        MPC(_env(), horizon=0)
    with pytest.raises(ValueError, match="unbatched"):
        MPC(
            gym.make_vec(
                ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", cost_mode="dynamic"
            )
        )
    env = _env(horizon=5)
    env.reset(seed=0)
    prob = SequentialProblem.from_env(env)
    with pytest.raises(ValueError, match="price"):
        lagrangian_bound(prob, -np.ones(prob.n_cycles))
    with pytest.raises(ValueError, match="price"):
        lagrangian_bound(prob, np.full(prob.n_cycles, np.nan))
    with pytest.raises(ValueError, match="bandwidths"):
        schedule_cost(prob, -np.ones((5, 4)), np.ones((5, 4)))
    with pytest.raises(ValueError, match="n_cycles"):
        SequentialProblem.from_env(env, n_cycles=6)


def test_evaluation_table(tmp_path) -> None:
    from evaluation.sequential import BOUND, CLAIRVOYANT, MYOPIC, run

    summary = run(tmp_path, "vehicular", [5, 6], horizons=(2,), n_steps=10, log=None)
    for name in ("results.csv", "results.json", "summary.md", "sequential.png"):
        assert (tmp_path / name).stat().st_size > 0
    by = {s["policy"]: s for s in summary}
    assert set(by) == {MYOPIC, "MPC H=2", CLAIRVOYANT, BOUND}
    assert by[MYOPIC]["gap_to_myopic_pct"] == 0.0
    assert by[BOUND]["share_of_room"] == pytest.approx(1.0)
    for s in summary:
        assert by[BOUND]["cost"] <= s["cost"] * (1 + 1e-9)
        assert np.isfinite(s["cost"]) and np.isfinite(s["gap_to_myopic_pct"])
    assert by[CLAIRVOYANT]["share_of_room"] == pytest.approx(1.0, abs=1e-4)
    with pytest.raises(ValueError, match="seeds"):
        run(tmp_path, "vehicular", [])
