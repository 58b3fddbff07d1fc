"""Schemes as policies on the env (issue: multi-loop schemes)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from baselines import optimal_allocation
from baselines.schemes import (
    SCHEMES,
    EqualShare,
    JointOptimal,
    PerLoopOptimal,
    RandomScheme,
    Static5G,
    SumRate,
    make_scheme,
    read_cell_state,
)
from baselines.static5g import STATIC_TIME_FRACTIONS
from sc3env import ENV_ID


def make_env(cls: type, **kwargs) -> gym.Env:
    return gym.make(ENV_ID, **{**cls.env_options, **kwargs})


@pytest.mark.parametrize("cls", [JointOptimal, PerLoopOptimal, EqualShare, Static5G, SumRate])
@pytest.mark.parametrize("kwargs", [{}, {"cpu_mode": "shared"}])
def test_env_realizes_the_computed_allocation(cls: type, kwargs: dict) -> None:
    env = make_env(cls, **kwargs)
    scheme = cls(env)
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        action, _ = scheme.predict(obs)
        alloc = scheme.last_allocation
        obs, _, _, _, info = env.step(action)
        for key in ("bandwidth_ul_hz", "bandwidth_dl_hz"):
            want = alloc[key][0]
            served = want > 1e-6 * env.unwrapped.scenario.bandwidth_hz
            np.testing.assert_allclose(info[key][served], want[served], rtol=2e-6)
        if "cpu_hz" in alloc:
            np.testing.assert_allclose(info["cpu_hz"], alloc["cpu_hz"][0], rtol=2e-6)
        if "time_fractions" in alloc:
            t = np.stack([info["time_ul_s"], info["time_comp_s"], info["time_dl_s"]], -1)
            frac = t / t.sum(axis=-1, keepdims=True)
            want = alloc["time_fractions"][0] / alloc["time_fractions"][0].sum(-1, keepdims=True)
            big = want > 1e-3
            np.testing.assert_allclose(frac[big], want[big], rtol=2e-6)


def test_static_5g_uses_slot_format_34() -> None:
    env = make_env(Static5G)
    scheme = Static5G(env)
    obs, _ = env.reset(seed=0)
    action, _ = scheme.predict(obs)
    _, _, _, _, info = env.step(action)
    t = np.stack([info["time_ul_s"], info["time_comp_s"], info["time_dl_s"]], -1)
    cycle = np.array([lp.cycle_s for lp in env.unwrapped.loops])
    np.testing.assert_allclose(
        t / cycle[:, None], np.tile(STATIC_TIME_FRACTIONS, (4, 1)), rtol=2e-6
    )
    b = env.unwrapped.scenario.bandwidth_hz
    np.testing.assert_allclose(info["bandwidth_ul_hz"], b / 8, rtol=2e-6)
    np.testing.assert_allclose(info["bandwidth_dl_hz"], b / 8, rtol=2e-6)


def test_per_loop_optimal_is_algorithm_1_on_equal_share() -> None:
    env = make_env(PerLoopOptimal)
    scheme = PerLoopOptimal(env)
    obs, _ = env.reset(seed=5)
    core = env.unwrapped
    g_u, g_d = core.current_gain_ul.copy(), core.current_gain_dl.copy()
    action, _ = scheme.predict(obs)
    _, _, _, _, info = env.step(action)
    k = core.n_loops
    for i, loop in enumerate(core.loops):
        ref = optimal_allocation(
            loop.replace(bandwidth_hz=core.scenario.bandwidth_hz / k),
            gain_ul=g_u[i],
            gain_dl=g_d[i],
        )
        assert info["bandwidth_ul_hz"][i] == pytest.approx(ref.bandwidth_ul_hz, rel=2e-6)
        assert info["task_bits"][i] == pytest.approx(ref.task_bits, rel=1e-5)


def test_joint_optimal_never_beaten_on_env_steps() -> None:
    """Per cycle, on identical channels, no scheme gets a higher reward than JointOptimal."""
    others = [PerLoopOptimal, EqualShare, Static5G, SumRate, RandomScheme]
    for seed in range(3):
        envs = {cls: make_env(cls) for cls in [JointOptimal, *others]}
        schemes = {cls: cls(env, seed=seed) for cls, env in envs.items()}
        obs = {cls: env.reset(seed=seed)[0] for cls, env in envs.items()}
        for _ in range(20):
            rewards = {}
            for cls, env in envs.items():
                a, _ = schemes[cls].predict(obs[cls])
                obs[cls], rewards[cls], _, _, _ = env.step(a)
            best = rewards[JointOptimal]
            for cls in others:
                assert rewards[cls] <= best + 1e-9 * abs(best), cls.name


def test_traces_do_not_depend_on_the_scheme() -> None:
    gains = []
    for cls in (JointOptimal, RandomScheme, Static5G):
        env = make_env(cls)
        scheme = cls(env, seed=1)
        obs, _ = env.reset(seed=11)
        trace = []
        for _ in range(10):
            a, _ = scheme.predict(obs)
            obs, _, _, _, info = env.step(a)
            trace.append(info["gain_ul"])
        gains.append(np.array(trace))
    np.testing.assert_array_equal(gains[0], gains[1])
    np.testing.assert_array_equal(gains[0], gains[2])


def test_sb3_evaluate_policy_runs_schemes() -> None:
    env = Monitor(make_env(JointOptimal, horizon=10))
    scheme = JointOptimal(env)
    mean_j, _ = evaluate_policy(scheme, env, n_eval_episodes=2, deterministic=True)
    env2 = Monitor(make_env(EqualShare, horizon=10))
    mean_e, _ = evaluate_policy(EqualShare(env2), env2, n_eval_episodes=2)
    assert np.isfinite(mean_j) and mean_j > mean_e


def test_dynamic_mode_joint_is_myopic_optimum() -> None:
    """In dynamic mode JointOptimal minimizes the next cycle's cost: it beats the others on
    the first step from the same state."""
    for cls in (PerLoopOptimal, EqualShare):
        env_j, env_o = (
            make_env(JointOptimal, cost_mode="dynamic"),
            make_env(cls, cost_mode="dynamic"),
        )
        sj, so = JointOptimal(env_j), cls(env_o)
        oj, _ = env_j.reset(seed=2)
        oo, _ = env_o.reset(seed=2)
        for _ in range(5):
            # Put both on the same uncertainty state, then compare one step.
            env_o.unwrapped._core.cost.entropy = env_j.unwrapped.entropy_state.copy()
            oj, rj, _, _, _ = env_j.step(sj.predict(oj)[0])
            oo, ro, _, _, _ = env_o.step(so.predict(oo)[0])
            assert rj >= ro - 1e-9 * abs(rj)


def test_scheme_declares_env_options() -> None:
    env = gym.make(ENV_ID)  # closed-form time control
    with pytest.raises(ValueError, match="time_control"):
        Static5G(env)
    with pytest.raises(ValueError, match="unknown scheme"):
        make_scheme("Nope", env)
    assert set(SCHEMES) >= {"JointOptimal", "PerLoopOptimal", "Static5G", "SumRate"}
    assert JointOptimal.privileged and not EqualShare.privileged


def test_vector_env_batch() -> None:
    """Schemes act on the batched vector env: one action row per cell, equal to single envs."""
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    scheme = JointOptimal(venv)
    obs, _ = venv.reset(seed=[0, 1, 2])
    action, _ = scheme.predict(obs)
    assert action.shape == (3, venv.single_action_space.shape[0])
    state = read_cell_state(venv)
    assert state.gain_ul.shape == (3, 4)
    for i in range(3):
        env = gym.make(ENV_ID)
        obs1, _ = env.reset(seed=i)
        a1, _ = JointOptimal(env).predict(obs1)
        np.testing.assert_allclose(action[i], a1, atol=1e-6)


def test_every_layer_computes_the_same_snr_coefficient() -> None:
    # One formula (sc3env.link.snr_coefficient_hz): the env's c = g (P/N0), the joint
    # problem's and the schemes' agree to the bit on a cell's current gains.
    from baselines.joint import JointProblem
    from baselines.schemes import _snr, read_cell_state
    from sc3env.constants import LoopConstants

    env = gym.make("sc3env/MultiLoop-v0", scenario="dense")
    env.reset(seed=11)
    env.step(env.action_space.sample())
    core = env.unwrapped
    g_u, g_d = np.asarray(core.current_gain_ul), np.asarray(core.current_gain_dl)
    per_gain = LoopConstants.from_scenario(core.scenario).snr_per_gain_hz  # the env's factor
    k = g_u.size
    env_c = (g_u * per_gain[:k], g_d * per_gain[k:])
    prob = JointProblem.from_loops(
        core.loops, bandwidth_hz=core.scenario.bandwidth_hz, gain_ul=g_u, gain_dl=g_d
    )
    c_u, c_d = _snr(read_cell_state(env))
    for got in ((prob.c_ul_hz, prob.c_dl_hz), (c_u, c_d)):
        np.testing.assert_array_equal(np.reshape(got[0], -1), env_c[0])
        np.testing.assert_array_equal(np.reshape(got[1], -1), env_c[1])
