"""The parameter-shared policy (agents/shared.py): features, mechanism, credit, save/load."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import sc3env  # noqa: F401
from agents.shared import (
    FORMAT,
    SharedAgent,
    SharedLoopVecEnv,
    SharedMap,
    _build_policy,
    load_shared_agent,
    save_shared_agent,
    train_shared,
)
from baselines.schemes import JointOptimal, PerLoopOptimal
from evaluation.rollout import run_episode
from sc3env import ENV_ID

SHIPPED = Path(__file__).resolve().parent.parent / "agents" / "trained" / "ppo_shared_k248"


def _map_and_obs(k: int, seed: int = 0, **kw):
    env = gym.make(ENV_ID, n_loops=k, **kw)
    obs, _ = env.reset(seed=seed)
    return env, SharedMap.from_env(env), obs


def test_features_do_not_depend_on_k_in_size_and_lie_in_range():
    sizes = set()
    for k in (1, 2, 5, 16, 40):
        _, m, obs = _map_and_obs(k)
        f = m.plan(obs).features
        assert f.shape == (1, k, m.n_features) and f.dtype == np.float32
        assert np.all(np.abs(f) <= 1.0) and np.all(np.isfinite(f))
        sizes.add(m.n_features)
    assert len(sizes) == 1


def test_marginal_matches_finite_differences():
    _, m, obs = _map_and_obs(8, seed=4)
    plan = m.plan(obs).plan
    w = plan.floor_hz + plan.slack_hz[:, None] / 8
    _, dm = m.cost_and_marginal(plan.c_ul_hz, plan.c_dl_hz, w)
    h = 1e-5
    e_hi, _ = m.cost_and_marginal(plan.c_ul_hz, plan.c_dl_hz, w * (1 + h))
    e_lo, _ = m.cost_and_marginal(plan.c_ul_hz, plan.c_dl_hz, w * (1 - h))
    fd = (e_lo - e_hi) / (2 * h * w)
    live = fd > 1e-12
    assert live.sum() >= 6
    np.testing.assert_allclose(dm[live], fd[live], rtol=1e-5)
    assert np.all(dm >= 0)
    # Where the cap binds the cost is flat: no marginal value.
    tiny = np.full_like(w, 1.0)
    e_cap, m_cap = m.cost_and_marginal(plan.c_ul_hz, plan.c_dl_hz, tiny)
    np.testing.assert_array_equal(m_cap, 0.0)
    np.testing.assert_allclose(e_cap, m.rmap.penalty[None])


def test_model_cost_of_the_action_equals_the_env_reward():
    env, _, obs = _map_and_obs(6, seed=2)
    m = SharedMap.from_env(env, served_rule="fit")  # the counterfactuals keep the fit floors
    rng = np.random.default_rng(0)
    for _ in range(5):
        sp = m.plan(obs)
        logits = np.zeros((1, 6))
        cf = m.counterfactual_cost(sp, logits)  # every variant is the action itself
        obs, reward, *_, info = env.step(m.env_action(sp, logits)[0])
        np.testing.assert_allclose(cf[0], info["excess_cost"].sum(), rtol=1e-6)
        np.testing.assert_allclose(-reward * 6, info["excess_cost"].sum(), rtol=1e-12)
        # A loop's counterfactual never depends on its own action.
        a = rng.uniform(-1, 1, (1, 6))
        b = a.copy()
        b[0, 3] = -a[0, 3]
        np.testing.assert_array_equal(
            m.counterfactual_cost(sp, a)[0, 3], m.counterfactual_cost(sp, b)[0, 3]
        )


def test_mechanism_is_permutation_equivariant():
    env, m, obs = _map_and_obs(5, seed=7)
    perm = np.array([3, 0, 4, 1, 2])
    loops = tuple(env.unwrapped.loops[i] for i in perm)
    pm = SharedMap(
        loops,
        bandwidth_hz=m.bandwidth_hz,
        center_db=env.unwrapped.gain_center_db,
        unstable_penalty=env.unwrapped.scenario.unstable_penalty,
        n_obs=m.n_obs,
    )
    pobs = obs.reshape(-1, 5)[:, perm].reshape(-1)
    sp, psp = m.plan(obs), pm.plan(pobs)
    np.testing.assert_allclose(psp.features[0], sp.features[0][perm], atol=1e-6)
    logits = np.array([[0.2, -0.1, 0.05, 0.3, -0.4]])
    act = m.env_action(sp, logits)
    pact = pm.env_action(psp, logits[:, perm])
    alloc = env.unwrapped.action_to_allocation(act[0])
    palloc = env.unwrapped.action_to_allocation(pact[0])
    np.testing.assert_allclose(palloc["bandwidth_ul_hz"], alloc["bandwidth_ul_hz"][perm], rtol=1e-5)
    np.testing.assert_allclose(palloc["bandwidth_dl_hz"], alloc["bandwidth_dl_hz"][perm], rtol=1e-5)


def test_whole_band_used_and_floors_kept():
    env, m, obs = _map_and_obs(8, seed=1)
    sp = m.plan(obs)
    logits = np.random.default_rng(3).uniform(-1, 1, (1, 8))
    alloc = env.unwrapped.action_to_allocation(m.env_action(sp, logits)[0])
    total = alloc["bandwidth_ul_hz"] + alloc["bandwidth_dl_hz"]
    assert total.sum() == pytest.approx(m.bandwidth_hz, rel=1e-9)
    served = sp.plan.served[0]
    assert np.all(total[served] >= sp.plan.floor_hz[0][served] * (1 - 1e-5))


def test_vec_env_credit_and_layout():
    v = SharedLoopVecEnv(((2, 2), (3, 1)), seed=0, credit="shared")
    assert v.num_envs == 2 * 2 + 3
    obs = v.reset()
    assert obs.shape == (7, v.n_features)
    v.step_async(np.random.default_rng(0).uniform(-1, 1, (7, 1)))
    _, rew, done, infos = v.step_wait()
    assert rew[0] == rew[1] and rew[2] == rew[3] and rew[4] == rew[5] == rew[6]
    assert not done.any() and len(infos) == 7
    d = SharedLoopVecEnv(((4, 1),), seed=0, served_rule="fit")
    d.reset()
    d.step_async(np.zeros((4, 1)))
    _, rew0, _, _ = d.step_wait()
    np.testing.assert_allclose(rew0, 0.0, atol=1e-6)  # the reference action has no credit
    with pytest.raises(ValueError, match="credit"):
        SharedLoopVecEnv(((2, 1),), credit="selfish")
    with pytest.raises(ValueError, match="positive"):
        SharedLoopVecEnv(((2, 0),))


def test_episode_end_gives_terminal_observation():
    v = SharedLoopVecEnv(((2, 1),), seed=0, env_kwargs={"horizon": 3})
    v.reset()
    for _ in range(3):
        v.step_async(np.zeros((2, 1)))
        _, _, done, infos = v.step_wait()
    assert done.all() and infos[0]["terminal_observation"].shape == (v.n_features,)
    assert v.episode_returns and v.episode_returns[0] < 0


def test_save_load_round_trip_without_pickle(tmp_path):
    torch.manual_seed(0)
    _, m, obs = _map_and_obs(4)
    policy = _build_policy(m.n_features, [16, 16], -1.0)
    cfg = {"n_features": m.n_features, "net_arch": [16, 16], "log_std_init": -1.0}
    save_shared_agent(tmp_path / "a", policy, cfg)
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [
        "policy.safetensors",
        "shared_policy.json",
    ]
    env = gym.make(ENV_ID, n_loops=4)
    obs, _ = env.reset(seed=0)
    a1, _ = SharedAgent(policy, cfg, env).predict(obs)
    a2, _ = load_shared_agent(tmp_path / "a").for_env(env).predict(obs)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == env.action_space.shape and env.action_space.contains(a1)
    with pytest.raises(ValueError, match="bind"):
        load_shared_agent(tmp_path / "a").predict(obs)
    bad = json.loads((tmp_path / "a" / "shared_policy.json").read_text())
    bad["format"] = "other"
    (tmp_path / "a" / "shared_policy.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="format"):
        load_shared_agent(tmp_path / "a")
    with pytest.raises(ValueError, match="not a shared-policy agent"):
        load_shared_agent(tmp_path / "missing")
    with pytest.raises(ValueError, match="closed_form"):
        SharedMap.from_env(gym.make(ENV_ID, time_control="action"))


def test_training_is_reproducible_under_a_seed(tmp_path):
    torch.set_num_threads(1)
    kw = {"timesteps": 64, "cells": ((2, 1), (3, 1)), "n_steps": 8, "batch_size": 20, "n_epochs": 2}
    c1 = train_shared(tmp_path / "r1", seed=5, **kw)
    train_shared(tmp_path / "r2", seed=5, **kw)
    assert c1["hyperparameters"]["credit"] == "difference"
    b1 = (tmp_path / "r1" / "policy.safetensors").read_bytes()
    b2 = (tmp_path / "r2" / "policy.safetensors").read_bytes()
    assert b1 == b2
    cfg = json.loads((tmp_path / "r1" / "shared_policy.json").read_text())
    assert cfg["format"] == FORMAT and cfg["timesteps"] >= 64
    with pytest.raises(ValueError, match="timesteps"):
        train_shared(tmp_path / "r3", timesteps=0)


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="shipped shared agent not present")
@pytest.mark.parametrize("k", [4, 16])
def test_shipped_shared_agent_is_near_optimal_and_beats_per_loop_optimal(k):
    agent = load_shared_agent(SHIPPED)
    kw = {"n_loops": k, "scenario": "default"}
    seed, steps = 5_000_000 + k, 60  # fresh seeds, short episodes
    shared = run_episode(agent.for_env, kw, seed, n_steps=steps).summed_excess_cost
    joint = run_episode(JointOptimal, kw, seed, n_steps=steps).summed_excess_cost
    per_loop = run_episode(PerLoopOptimal, kw, seed, n_steps=steps).summed_excess_cost
    assert joint <= shared * (1 + 1e-9)
    assert shared <= 1.05 * joint
    assert shared < per_loop


def test_drop_rule_never_costs_more_than_fit_and_is_bounded_by_enumeration():
    env = gym.make(ENV_ID, n_loops=5, bandwidth_hz=70e3)
    obs, _ = env.reset(seed=2)
    drop = SharedMap.from_env(env)
    fit = SharedMap.from_env(env, served_rule="fit")
    rng = np.random.default_rng(0)
    eye = np.arange(2**5)[:, None] >> np.arange(5) & 1
    n_dropped = 0
    for _ in range(30):
        sp = drop.plan(obs)
        plan = sp.plan
        a = rng.uniform(-0.3, 0.3, (1, 5))
        z = 5.0 * a
        p = np.exp(z) / np.exp(z).sum()

        def cost(served, plan=plan, p=p):
            w = drop._totals(plan, served, p)
            return drop.cost_and_marginal(plan.c_ul_hz, plan.c_dl_hz, w)[0].sum()

        s_drop = drop.served_set(plan, p)
        s_fit = fit.served_set(plan, p)
        assert not np.any(s_drop & ~s_fit)  # only drops
        n_dropped += int((s_fit & ~s_drop).sum())
        subsets = [eye[i].astype(bool)[None] for i in range(32) if not np.any(eye[i] & ~s_fit[0])]
        best = min(cost(s) for s in subsets)
        assert best <= cost(s_drop) * (1 + 1e-12) <= cost(s_fit) * (1 + 1e-12)
        obs, *_ = env.step(drop.env_action(sp, a)[0])
    assert n_dropped > 0  # the cell is congested enough to exercise the rule
    with pytest.raises(ValueError, match="served_rule"):
        SharedMap.from_env(env, served_rule="all")


def test_evaluation_run_writes_paired_report(tmp_path):
    from evaluation.shared_policy import plot_learning_curve, run

    torch.manual_seed(1)
    _, m, _ = _map_and_obs(2)
    policy = _build_policy(m.n_features, [8], -1.0)
    cfg = {
        "n_features": m.n_features,
        "net_arch": [8],
        "log_std_init": -1.0,
        "cells": [[2, 1]],
        "learning_curve": [[10, -2.0], [20, -1.0]],
    }
    save_shared_agent(tmp_path / "agent", policy, cfg)
    res = run(
        tmp_path / "out",
        agent_dir=tmp_path / "agent",
        ks=(2,),
        seeds=(7, 8),
        sweep_k=2,
        bandwidths=(50e3, 100e3),
        n_steps=3,
    )
    names = {p.name for p in (tmp_path / "out").iterdir()}
    assert {"results.csv", "results.json", "summary.md", "shared_policy.png"} <= names
    assert len(res["table"]) == 3  # K = 2 and the sweep's 50 kHz, 100 kHz (K = 2)
    for e in res["table"]:
        assert e["JointOptimal"]["gap_pct_paired"] == 0.0
        # The oracle is optimal per cycle: nothing beats it on the same traces.
        assert e["SharedPPO"]["mean"] >= e["JointOptimal"]["mean"] * (1 - 1e-9)
        assert e["PerLoopOptimal"]["mean"] >= e["JointOptimal"]["mean"] * (1 - 1e-9)
    # The K = 2 cell (100 kHz: the resized default) is run once and reported in both sweeps.
    k2 = [e for e in res["table"] if e["n_loops"] == 2 and e["bandwidth_hz"] == 100e3]
    assert len(k2) == 2 and k2[0]["SharedPPO"]["mean"] == k2[1]["SharedPPO"]["mean"]
    assert "| K sweep | 2 |" in (tmp_path / "out" / "summary.md").read_text()
    assert plot_learning_curve(tmp_path / "agent").is_file()
    with pytest.raises(ValueError, match="seeds"):
        run(tmp_path / "x", agent_dir=tmp_path / "agent", seeds=())


def test_agent_refuses_an_env_with_other_feature_blocks(tmp_path):
    _, m, _ = _map_and_obs(3)
    policy = _build_policy(m.n_features, [4], -1.0)
    save_shared_agent(
        tmp_path / "a", policy, {"n_features": m.n_features, "net_arch": [4], "log_std_init": -1.0}
    )
    agent = load_shared_agent(tmp_path / "a")
    with pytest.raises(ValueError, match="features per loop"):
        agent.for_env(gym.make(ENV_ID, n_loops=3, cost_mode="dynamic"))
