"""The PettingZoo view (sc3env.multiagent): API tests, slicing, bitwise agreement with the env."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test
from pettingzoo.utils import parallel_to_aec

from sc3env import ENV_ID
from sc3env.env import STATIC_FEATURES
from sc3env.multiagent import (
    SUMMARY_FEATURES,
    agent_action_index,
    cell_summary,
    parallel_env,
    split_observation,
)

CONFIGS = [
    {"n_loops": 4},
    {"n_loops": 3, "cost_mode": "dynamic"},
    {"n_loops": 5, "cpu_mode": "shared", "time_control": "action"},
]


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_pettingzoo_api_and_seed_tests_pass_without_warnings(kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(parallel_env(horizon=30, **kwargs), num_cycles=40)
        parallel_seed_test(lambda: parallel_env(horizon=30, **kwargs), num_cycles=40)
        seed_test(lambda: parallel_to_aec(parallel_env(horizon=30, **kwargs)), num_cycles=40)
        api_test(parallel_to_aec(parallel_env(horizon=30, **kwargs)), num_cycles=40)


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_joint_action_reproduces_single_env_bit_for_bit(kwargs):
    penv = parallel_env(horizon=25, **kwargs)
    env = gym.make(ENV_ID, horizon=25, **kwargs)
    obs_d, _ = penv.reset(seed=11)
    obs, _ = env.reset(seed=11)
    rng = np.random.default_rng(0)
    k = penv.n_loops
    index = agent_action_index(
        k, cpu_shared=kwargs.get("cpu_mode") == "shared", time_control=kwargs.get("time_control")
    )
    for t in range(25):
        np.testing.assert_array_equal(penv.state(), obs)
        action = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
        # Each agent's slice, read straight from the documented layout.
        actions = {f"loop_{i}": action[index[i]] for i in range(k)}
        np.testing.assert_array_equal(penv.joint_action(actions), action)
        obs_d, rew_d, term_d, trunc_d, info_d = penv.step(actions)
        obs, reward, terminated, truncated, info = env.step(action)
        assert all(r == reward for r in rew_d.values())  # shared reward, exactly equal
        for i in range(k):
            agent = f"loop_{i}"
            for key in ("excess_cost", "task_bits", "bandwidth_ul_hz", "gain_ul", "cpu_hz"):
                assert info_d[agent][key] == info[key][i]
            assert trunc_d[agent] == truncated and term_d[agent] == terminated
        if t < 24:
            np.testing.assert_array_equal(
                np.stack([obs_d[f"loop_{i}"][: penv.n_features] for i in range(k)]),
                split_observation(obs, k),
            )
    assert truncated and penv.agents == []


def test_action_index_matches_documented_layout():
    # [share (K), ul (K), cpu (K), time (3K loop-major)] for K = 3.
    idx = agent_action_index(3, cpu_shared=True, time_control="action")
    np.testing.assert_array_equal(idx[1], [1, 4, 7, 9 + 3, 9 + 4, 9 + 5])
    assert sorted(idx.ravel().tolist()) == list(range(18))
    np.testing.assert_array_equal(agent_action_index(2), [[0, 2], [1, 3]])


def test_own_features_are_the_loops_entries_of_each_block():
    penv = parallel_env(n_loops=4, cost_mode="dynamic")
    obs_d, _ = penv.reset(seed=3)
    obs = penv.state()
    k, f = 4, penv.n_features
    assert f == 2 + len(STATIC_FEATURES) + 1  # gains, static, dynamic state
    assert penv.feature_names[: 2 + len(STATIC_FEATURES)] == (
        "gain_ul",
        "gain_dl",
        *STATIC_FEATURES,
    )
    for i in range(k):
        own = obs_d[f"loop_{i}"][:f]
        np.testing.assert_array_equal(own, obs[i::k])
        # The observed UL gain is what the env's normalization gives the true gain (csi_delay 0).
        g = penv.unwrapped_env.current_gain_ul[i]
        expect = np.clip((10 * np.log10(g) - penv.unwrapped_env.gain_center_db) / 50.0, -1, 1)
        assert own[0] == pytest.approx(expect, abs=1e-6)


def test_cell_summary_values_and_independence_of_agent():
    penv = parallel_env(n_loops=8, bandwidth_hz=400e3)
    obs_d, _ = penv.reset(seed=5)
    obs = penv.state()
    summary = obs_d["loop_0"][penv.n_features :]
    assert summary.shape == (len(SUMMARY_FEATURES),)
    assert summary[0] == pytest.approx(np.log2(8) / 10)
    assert summary[1] == pytest.approx(np.log10(0.4) / 3)
    assert summary[2] == pytest.approx(obs[:8].mean(), abs=1e-6)
    assert summary[3] == pytest.approx(obs[8:16].mean(), abs=1e-6)
    for a in penv.agents:
        np.testing.assert_array_equal(obs_d[a][penv.n_features :], summary)
    np.testing.assert_array_equal(cell_summary(obs, 8, 400e3), summary)
    assert penv.observation_space("loop_3").contains(obs_d["loop_3"])


def test_same_seed_same_channels_as_single_env():
    penv = parallel_env(n_loops=6)
    env = gym.make(ENV_ID, n_loops=6)
    penv.reset(seed=123)
    env.reset(seed=123)
    np.testing.assert_array_equal(penv.unwrapped_env.current_gain_ul, env.unwrapped.current_gain_ul)
    np.testing.assert_array_equal(penv.unwrapped_env.current_gain_dl, env.unwrapped.current_gain_dl)


def test_own_reward_is_each_loops_excess_and_sums_to_k_times_shared():
    own = parallel_env(n_loops=4, reward="own")
    shared = parallel_env(n_loops=4)
    own.reset(seed=9)
    shared.reset(seed=9)
    rng = np.random.default_rng(1)
    for _ in range(5):
        acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in own.agents}
        _, r_own, _, _, info = own.step(acts)
        _, r_sh, _, _, _ = shared.step(acts)
        for a in own.agents:
            assert r_own[a] == -info[a]["excess_cost"] and r_own[a] <= 0
        assert sum(r_own.values()) == pytest.approx(4 * r_sh["loop_0"], rel=1e-12)


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="reward"):
        parallel_env(reward="selfish")
    penv = parallel_env(n_loops=2)
    penv.reset(seed=0)
    with pytest.raises(ValueError, match="missing"):
        penv.step({"loop_0": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="2 values"):
        penv.step({"loop_0": np.zeros(3), "loop_1": np.zeros(2)})
    with pytest.raises(ValueError, match="unknown agent"):
        penv.action_space("loop_7")
    with pytest.raises(ValueError, match="feature-major"):
        split_observation(np.zeros(7), 2)
    with pytest.raises(ValueError, match="scenario"):
        penv.reset(options={"scenario": 3})


def test_reset_scenario_options_are_passed_to_the_env():
    penv = parallel_env(n_loops=2)
    penv.reset(seed=0, options={"scenario": {"fading": "rician"}})
    assert penv.unwrapped_env.scenario.fading == "rician"


def test_appended_per_loop_blocks_are_picked_up():
    import dataclasses

    from sc3env.scenario import Scenario

    fields = {f.name for f in dataclasses.fields(Scenario)}
    if "csi_age_feature" not in fields:
        pytest.skip("this env has no CSI age block")
    kw = {"n_loops": 3, "csi_delay": 1, "csi_age_feature": True, "horizon": 6}
    penv = parallel_env(**kw)
    env = gym.make(ENV_ID, **kw)
    obs_d, _ = penv.reset(seed=1)
    obs, _ = env.reset(seed=1)
    assert penv.n_features == env.observation_space.shape[0] // 3 > 2 + len(STATIC_FEATURES)
    assert penv.feature_names[penv.n_features - 1].startswith("extra_")
    rng = np.random.default_rng(2)
    for _ in range(6):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs_d, rew_d, *_ = penv.step({f"loop_{i}": action[[i, 3 + i]] for i in range(3)})
        obs, reward, *_ = env.step(action)
        assert rew_d["loop_2"] == reward
        np.testing.assert_array_equal(obs_d["loop_1"][: penv.n_features], obs[1::3])
