"""agents.structured: the requirement-aware action map, its wrappers and loaded agents."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

import sc3env  # noqa: F401
from agents import load_agent, make_model, make_vec_env, save_agent
from agents.structured import (
    RequirementMap,
    RequirementVecEnv,
    RequirementWrapper,
    structure_map,
)
from baselines.joint import bandwidth_for_task_bits
from baselines.p3 import solve_p3

ENV_ID = "sc3env/MultiLoop-v0"
EK = {"scenario": "default", "cost_mode": "stationary"}


def _env(**kw: object) -> gym.Env:
    return gym.make(ENV_ID, **{**EK, **kw})


def _true_requirement(env: gym.Env, rmap: RequirementMap) -> np.ndarray:
    """The requirement from the env's true gains (test-only: the map never reads them)."""
    u = env.unwrapped
    return bandwidth_for_task_bits(
        rmap.c_per_gain_ul * u.current_gain_ul,
        rmap.c_per_gain_dl * u.current_gain_dl,
        rmap.rho,
        rmap.gamma_s_per_bit,
        rmap.cycle_s,
        rmap.task_bits_req,
    )


def _rollout(env: gym.Env, rmap: RequirementMap, steps: int, seed: int, rng_seed: int = 0):
    """Random policy actions (uniform and saturated) through the map; yields per cycle."""
    rng = np.random.default_rng(rng_seed)
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        a = rng.uniform(-1, 1, (1, 2 * rmap.k))
        if t % 3 == 0:
            a = np.sign(a)  # extremes of the policy's range
        plan = rmap.plan(obs)
        true_req = _true_requirement(env, rmap)
        env_action = rmap.env_action(plan, a)[0]
        obs_next, _, _, _, info = env.step(env_action)
        yield plan, a, env_action, true_req, info
        obs = obs_next


def test_requirement_from_observation_matches_the_true_gains() -> None:
    env = _env()
    rmap = RequirementMap.from_env(env)
    for plan, _, _, true_req, _ in _rollout(env, rmap, 100, seed=11):
        fin = np.isfinite(true_req)
        assert np.array_equal(np.isfinite(plan.requirement_hz[0]), fin)
        # Observed gains are float32 dB / 50: the requirement agrees to ~1e-5.
        np.testing.assert_allclose(plan.requirement_hz[0][fin], true_req[fin], rtol=2e-5)
        assert np.all(plan.requirement_hz > 0)


def test_every_loop_gets_its_requirement_and_stays_within_the_penalty() -> None:
    env = _env()
    rmap = RequirementMap.from_env(env, served_rule="fit")
    penalty = env.unwrapped.scenario.unstable_penalty * np.array(
        [lp.lqr_scale for lp in env.unwrapped.loops]
    )
    feasible = 0
    for plan, a, env_action, true_req, info in _rollout(env, rmap, 300, seed=12):
        b_u, b_d = rmap.allocation(plan, a)
        total = (b_u + b_d)[0]
        # The map hands out exactly the cell.
        assert total.sum() == pytest.approx(rmap.bandwidth_hz, rel=1e-12)
        assert plan.slack_hz[0] > 0
        # What the env realizes from the float32 action is the map's allocation.
        real = env.unwrapped.action_to_allocation(env_action)
        np.testing.assert_allclose(real["bandwidth_ul_hz"], b_u[0], rtol=1e-5)
        np.testing.assert_allclose(real["bandwidth_dl_hz"], b_d[0], rtol=1e-5)
        np.testing.assert_allclose(info["bandwidth_ul_hz"], b_u[0], rtol=1e-5)
        if np.sum(true_req) < rmap.bandwidth_hz * (1 - 1e-3):
            feasible += 1
            assert plan.served.all()
            got = real["bandwidth_ul_hz"] + real["bandwidth_dl_hz"]
            assert np.all(got >= true_req * (1 - 2e-5))
            assert np.all(info["excess_cost"] <= penalty * (1 + 1e-6))
    assert feasible >= 290  # the default cell is almost always feasible


def test_ul_split_is_the_p3_optimum_unless_a_residual_is_asked() -> None:
    env = _env()
    obs, _ = env.reset(seed=3)
    rmap = RequirementMap.from_env(env)
    plan = rmap.plan(obs)
    a = np.linspace(-1, 1, 8)[None]
    b_u, b_d = rmap.allocation(plan, a)
    sol = solve_p3(plan.c_ul_hz, plan.c_dl_hz, rmap.rho, b_u + b_d)
    np.testing.assert_allclose(b_u, sol.bandwidth_ul_hz, rtol=1e-12)
    a2 = a.copy()
    a2[0, 4:] = -a2[0, 4:]
    np.testing.assert_array_equal(rmap.env_action(plan, a), rmap.env_action(plan, a2))
    res = RequirementMap.from_env(env, ul_residual=0.5)
    bu_r, bd_r = res.allocation(res.plan(obs), a)
    np.testing.assert_allclose(bu_r + bd_r, b_u + b_d, rtol=1e-12)  # totals unchanged
    expected = np.log(b_u / b_d) + 0.5 * 6.0 * a[:, 4:]
    np.testing.assert_allclose(np.log(bu_r / bd_r), expected, rtol=1e-9, atol=1e-9)


def test_infeasible_cycle_serves_by_ascending_requirement() -> None:
    env = _env()
    obs, _ = env.reset(seed=4)
    rmap = RequirementMap.from_env(env)
    k = rmap.k
    deep = obs.copy()
    deep[1] = deep[k + 1] = -0.999  # loop 1 in a deep fade on both links
    deep[3] = -0.9  # loop 3's UL weak
    plan = rmap.plan(deep)
    req = plan.requirement_hz[0]
    assert req.sum() > rmap.bandwidth_hz  # the requirements do not fit together
    # Brute force: of the sets whose floors fit, the one keeping the most penalty served.
    best, best_val = None, -1.0
    for mask in range(2**k):
        sel = np.array([(mask >> i) & 1 for i in range(k)], dtype=bool)
        if req[sel].sum() < rmap.bandwidth_hz * (1 - 1e-6) and rmap.penalty[sel].sum() > best_val:
            best, best_val = sel, rmap.penalty[sel].sum()
    np.testing.assert_array_equal(plan.served[0], best)
    assert not plan.served[0].all() and plan.served[0].any()
    np.testing.assert_array_equal(plan.floor_hz[0], np.where(plan.served[0], req, 0.0))
    assert plan.slack_hz[0] > 0
    fit = RequirementMap.from_env(env, served_rule="fit")
    for a in (np.zeros((1, 8)), -np.ones((1, 8)), np.ones((1, 8))):
        b_u, b_d = fit.allocation(plan, a)
        total = (b_u + b_d)[0]
        assert np.all(total[plan.served[0]] >= req[plan.served[0]])
        assert total.sum() == pytest.approx(rmap.bandwidth_hz, rel=1e-12)
    # A loop no bandwidth can save has an infinite requirement and no floor.
    hopeless = obs.copy()
    hopeless[1] = hopeless[k + 1] = -1.0
    p2 = rmap.plan(hopeless)
    assert np.isinf(p2.requirement_hz[0, 1]) and np.isfinite(p2.requirement_hz[0, [0, 2, 3]]).all()
    np.testing.assert_array_equal(p2.served[0], [True, False, True, True])
    assert p2.floor_hz[0, 1] == 0.0 and p2.slack_hz[0] > 0
    for m in (rmap, fit):
        b_u, b_d = m.allocation(p2, np.zeros((1, 8)))
        assert np.all(b_u + b_d > 0) and np.all(np.isfinite(b_u + b_d))
    feats = rmap.observe(p2)[0, rmap.n_obs :]
    assert np.all(np.abs(feats) <= 1.0)


def test_features_are_the_requirement_shares() -> None:
    env = _env()
    obs, _ = env.reset(seed=5)
    rmap = RequirementMap.from_env(env)
    plan = rmap.plan(obs)
    full = rmap.observe(plan)
    k = rmap.k
    assert full.shape == (1, 36 + 2 * k + 1) and full.dtype == np.float32
    np.testing.assert_array_equal(full[0, :36], obs)
    np.testing.assert_allclose(
        full[0, 36 : 36 + k], plan.requirement_hz[0] / rmap.bandwidth_hz - 1.0, rtol=1e-6
    )
    np.testing.assert_array_equal(full[0, 36 + k : 36 + 2 * k], 1.0)
    assert full[0, -1] == pytest.approx(2 * plan.slack_hz[0] / rmap.bandwidth_hz - 1, rel=1e-6)
    assert rmap.observation_space().contains(full[0])
    bare = RequirementMap.from_env(env, features=False)
    np.testing.assert_array_equal(bare.observe(bare.plan(obs)), obs[None])


def test_gym_wrapper_and_vec_wrapper_agree_and_are_deterministic() -> None:
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (60, 2, 8)).astype(np.float32)

    def run_gym() -> tuple[np.ndarray, np.ndarray]:
        obs_all, rew_all = [], []
        for i in range(2):
            env = RequirementWrapper(_env())
            obs, _ = env.reset(seed=100 + i)
            o, r = [obs], []
            for t in range(60):
                obs, rew, _, _, info = env.step(actions[t, i])
                assert env.action_space.contains(info["env_action"])
                o.append(obs)
                r.append(rew)
            obs_all.append(o)
            rew_all.append(r)
        return np.array(obs_all).swapaxes(0, 1), np.array(rew_all).T

    def run_vec() -> tuple[np.ndarray, np.ndarray]:
        venv = DummyVecEnv([_env, _env])
        venv.seed(100)
        venv = RequirementVecEnv(venv, structure_map("requirement", EK))
        o, r = [venv.reset()], []
        for t in range(60):
            obs, rew, _, _ = venv.step(actions[t])
            o.append(obs)
            r.append(rew)
        return np.array(o), np.array(r)

    go, gr = run_gym()
    vo, vr = run_vec()
    np.testing.assert_allclose(vo, go, rtol=0, atol=1e-6)
    np.testing.assert_allclose(vr, gr, rtol=1e-5)
    go2, gr2 = run_gym()
    np.testing.assert_array_equal(go2, go)
    np.testing.assert_array_equal(gr2, gr)


def test_vec_wrapper_fills_terminal_observations() -> None:
    kw = {**EK, "horizon": 5}
    venv = make_vec_env(kw, n_envs=2, seed=0, structure="requirement")
    venv.reset()
    for _ in range(5):
        _, _, dones, infos = venv.step(np.zeros((2, 8), dtype=np.float32))
    assert dones.all()
    for info in infos:
        assert info["terminal_observation"].shape == (36 + 9,)


def test_saved_agent_restores_the_structure_and_predicts_identically(tmp_path: Path) -> None:
    torch.manual_seed(0)
    hyper = {
        "n_steps": 32,
        "batch_size": 32,
        "n_epochs": 1,
        "policy_kwargs": {"net_arch": [16]},
        "structure": "requirement",
    }
    norm = {"norm_obs": True, "norm_reward": False}
    venv = make_vec_env(EK, n_envs=2, seed=0, normalize=norm, structure="requirement")
    model = make_model("ppo", venv, hyper, seed=0)
    model.learn(64)
    config = {"algo": "ppo", "env_kwargs": EK, "hyperparams": hyper, "run_name": "t"}
    save_agent(tmp_path / "a", model, config, venv)
    agent = load_agent(tmp_path / "a")
    assert isinstance(agent.structure, RequirementMap)
    env = _env()
    # Callers see the env's observation space; the policy keeps the augmented one.
    assert agent.observation_shape == env.observation_space.shape
    assert agent.model.policy.observation_space.shape == (36 + 9,)
    obs, _ = env.reset(seed=21)
    rmap = agent.structure
    for _ in range(20):
        action, _ = agent.predict(obs)
        assert action.shape == env.action_space.shape and action.dtype == np.float32
        plan = rmap.plan(obs)
        normed = (rmap.observe(plan) - venv.obs_rms.mean) / np.sqrt(venv.obs_rms.var + 1e-8)
        pa, _ = model.predict(np.clip(normed, -10, 10).astype(np.float32), deterministic=True)
        np.testing.assert_allclose(action, rmap.env_action(plan, pa)[0], atol=1e-6)
        again, _ = load_agent(tmp_path / "a").predict(obs)
        np.testing.assert_array_equal(again, action)
        batch, _ = agent.predict(np.stack([obs, obs]))
        np.testing.assert_allclose(batch[0], action, atol=1e-6)
        obs, *_ = env.step(action)
    # Deployed in a cell of another bandwidth, the floors follow that cell's bandwidth
    # (its static scenario); the policy is the same object.
    narrow = gym.make(ENV_ID, **EK, bandwidth_hz=1e5)
    bound = agent.for_env(narrow)
    assert bound.model is agent.model and bound.structure.bandwidth_hz == 1e5
    obs, _ = narrow.reset(seed=3)
    plan = bound.structure.plan(obs)
    action, _ = bound.predict(obs)
    _, _, _, _, info = narrow.step(action)
    total = info["bandwidth_ul_hz"] + info["bandwidth_dl_hz"]
    assert total.sum() == pytest.approx(1e5, rel=1e-5)
    assert np.all(total[plan.served[0]] >= plan.floor_hz[0][plan.served[0]] * (1 - 1e-5))
    with pytest.raises(ValueError, match="loops"):
        agent.for_env(gym.make(ENV_ID, **EK, n_loops=5))


def test_unsupported_configurations_are_refused() -> None:
    with pytest.raises(ValueError, match="per-loop CPUs"):
        RequirementMap.from_env(_env(cpu_mode="shared"))
    with pytest.raises(ValueError, match="closed_form"):
        RequirementMap.from_env(_env(time_control="action"))
    with pytest.raises(ValueError, match="structure must be one of"):
        structure_map("bogus", EK)
    assert structure_map("none", EK) is None
    with pytest.raises(ValueError, match="floor_scale"):
        RequirementMap.from_env(_env(), floor_scale=0.0)


def test_infeasible_cycle_gives_up_the_cheapest_penalty_like_the_optimum() -> None:
    """Held-out seed 3,000,026, cycle 193: the floors do not fit; serving the most loops
    would give up loop 1 (penalty 200), the joint optimum gives up loop 2 (penalty 50)."""
    from baselines.schemes import JointOptimal, read_cell_state

    env = _env()
    obs, _ = env.reset(seed=3_000_026)
    zero = np.zeros(8, dtype=np.float32)
    for _ in range(193):
        obs, *_ = env.step(zero)
    rmap = RequirementMap.from_env(env)
    plan = rmap.plan(obs)
    assert plan.requirement_hz.sum() > rmap.bandwidth_hz
    np.testing.assert_array_equal(rmap.penalty, [100.0, 200.0, 50.0, 100.0])
    sol = JointOptimal(env).allocate(read_cell_state(env))
    served_opt = (sol["bandwidth_ul_hz"] + sol["bandwidth_dl_hz"])[0] > 1.0
    np.testing.assert_array_equal(served_opt, [True, True, False, True])
    np.testing.assert_array_equal(plan.served[0], served_opt)


def test_cost_rule_matches_the_env_cost_and_never_loses_to_all_floors() -> None:
    """served_rule="cost": the map's cost model is the env's (exact CSI), and picking the
    cheapest set of floors for the policy's split never does worse than flooring all."""
    env = _env()
    cost_map = RequirementMap.from_env(env)  # default rule
    assert cost_map.served_rule == "cost"
    fit_map = RequirementMap.from_env(env, served_rule="fit")
    probe = _env()
    rng = np.random.default_rng(7)
    obs, _ = env.reset(seed=31)
    probe.reset(seed=31)
    dropped = 0
    for _ in range(150):
        a = rng.uniform(-1, 1, (1, 8))
        plan = cost_map.plan(obs)
        b_u, b_d = cost_map.allocation(plan, a)
        est = cost_map.estimated_cost(plan.c_ul_hz, plan.c_dl_hz, b_u, b_d)[0]
        f_u, f_d = fit_map.allocation(fit_map.plan(obs), a)
        est_fit = fit_map.estimated_cost(plan.c_ul_hz, plan.c_dl_hz, f_u, f_d)[0]
        assert est.sum() <= est_fit.sum() * (1 + 1e-9) + 1e-12
        dropped += int(not np.allclose(b_u, f_u, rtol=1e-9))
        obs, _, _, _, info = env.step(cost_map.env_action(plan, a)[0])
        np.testing.assert_allclose(info["excess_cost"], est, rtol=1e-4, atol=1e-9)
        _, _, _, _, info_fit = probe.step(fit_map.env_action(plan, a)[0])
        assert info["excess_cost"].sum() <= info_fit["excess_cost"].sum() * (1 + 1e-4) + 1e-9
    assert dropped > 0  # random splits make dropping a small floor worth it at times
