"""MultiLoopVectorEnv equals N single envs seeded alike (sc3env/vector.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import sc3env
from sc3env import ENV_ID


def _compare(kw: dict, seeds: list[int], steps: int) -> None:
    n = len(seeds)
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **kw)
    assert isinstance(venv.unwrapped, sc3env.MultiLoopVectorEnv)
    singles = [gym.make(ENV_ID, **kw) for _ in range(n)]
    vobs, _ = venv.reset(seed=seeds)
    assert venv.observation_space.contains(vobs)
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(vobs[i], env.reset(seed=seeds[i])[0])
    rng = np.random.default_rng(0)
    done = np.zeros(n, dtype=bool)
    for _ in range(steps):
        actions = rng.uniform(-1.2, 1.2, venv.action_space.shape).astype(np.float32)
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(actions)
        for i, env in enumerate(singles):
            if done[i]:  # NEXT_STEP autoreset: this step resets the sub-env
                obs, _ = env.reset()
                rew, term, trunc, info = 0.0, False, False, None
            else:
                obs, rew, term, trunc, info = env.step(actions[i])
            np.testing.assert_array_equal(vobs[i], obs)
            assert vrew[i] == rew and vterm[i] == term and vtrunc[i] == trunc
            if info is not None:
                for key, value in info.items():
                    np.testing.assert_array_equal(vinfo[key][i], value, err_msg=key)
                    assert vinfo["_" + key][i]
        done = vterm | vtrunc


@pytest.mark.parametrize(
    "kw",
    [
        {"horizon": 13},
        {"n_loops": 8, "cost_mode": "dynamic", "fading": "rician", "horizon": 9},
        {"mobility": True, "shadowing_std_db": 6.0, "csi_noise_std_db": 2.0, "csi_delay": 1},
        {"cpu_mode": "shared", "time_control": "action", "duplex": "tdd", "horizon": 11},
    ],
)
def test_vector_equals_single_envs(kw: dict) -> None:
    _compare(kw, [3, 1, 4, 1, 5], 40)


def test_int_seed_means_seed_plus_index_and_spaces() -> None:
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", n_loops=8)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.single_action_space.shape == (16,) and venv.action_space.shape == (3, 16)
    assert venv.single_observation_space.shape == (72,)
    obs, _ = venv.reset(seed=10)
    env = gym.make(ENV_ID, n_loops=8)
    for i in range(3):
        np.testing.assert_array_equal(obs[i], env.reset(seed=10 + i)[0])
    assert venv.unwrapped.current_gain_ul.shape == (3, 8)
    assert len(venv.unwrapped.loops) == 8


def test_vector_bad_actions_and_reset_options() -> None:
    venv = sc3env.MultiLoopVectorEnv(num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 8), dtype=np.float32))
    venv.reset(seed=0, options={"fading": "none", "shadowing_std_db": 0.0})
    g = venv.unwrapped.current_gain_ul
    np.testing.assert_array_equal(g[0], g[1])  # static channel: same for both envs
    a = np.zeros((2, 8), dtype=np.float32)
    a[1, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        venv.step(a)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 8), dtype=np.float32))
    with pytest.raises(ValueError, match="seeds"):
        venv.reset(seed=[1, 2, 3])
    b = np.full((2, 4), 25e3)
    acts = venv.unwrapped.allocation_to_action(b, b)
    assert acts.shape == (2, 8)
    info = venv.step(acts)[4]
    np.testing.assert_allclose(info["bandwidth_ul_hz"], b, rtol=1e-6)
