"""Same seed, same trajectory; channels never depend on actions (sc3env/env.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sc3env  # noqa: F401
from sc3env import ENV_ID


def _rollout(env: gym.Env, seed: int, actions: np.ndarray) -> dict[str, list]:
    out: dict[str, list] = {"obs": [], "reward": [], "info": [], "gain": []}
    obs, _ = env.reset(seed=seed)
    out["obs"].append(obs)
    u = env.unwrapped
    for a in actions:
        out["gain"].append(np.concatenate([u.current_gain_ul, u.current_gain_dl]))
        obs, reward, terminated, truncated, info = env.step(a)
        out["obs"].append(obs)
        out["reward"].append(reward)
        out["info"].append(info)
        if terminated or truncated:
            obs, _ = env.reset()
            out["obs"].append(obs)
    return out


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"cost_mode": "dynamic", "fading": "rician"},
        {"mobility": True, "csi_noise_std_db": 2.0, "csi_delay": 1, "horizon": 333},
        {"cpu_mode": "shared", "time_control": "action", "horizon": 1000},
    ],
)
def test_same_seed_same_trajectory_1000_steps(kw: dict) -> None:
    env_a, env_b = gym.make(ENV_ID, **kw), gym.make(ENV_ID, **kw)
    actions = np.random.default_rng(0).uniform(-1.1, 1.1, (1000, *env_a.action_space.shape))
    actions = actions.astype(np.float32)
    ra, rb = _rollout(env_a, 42, actions), _rollout(env_b, 42, actions)
    assert len(ra["obs"]) == len(rb["obs"])
    for x, y in zip(ra["obs"], rb["obs"], strict=True):
        np.testing.assert_array_equal(x, y)
    assert ra["reward"] == rb["reward"]
    for ia, ib in zip(ra["info"], rb["info"], strict=True):
        assert ia.keys() == ib.keys()
        for key in ia:
            np.testing.assert_array_equal(ia[key], ib[key])
    # Another seed gives another trajectory.
    rc = _rollout(env_b, 43, actions[:5])
    assert not np.array_equal(rc["gain"][0], ra["gain"][0])


@pytest.mark.parametrize("kw", [{}, {"mobility": True, "fading": "rician", "horizon": 50}])
def test_channels_do_not_depend_on_actions(kw: dict) -> None:
    env = gym.make(ENV_ID, **kw)
    rng = np.random.default_rng(1)
    shape = (400, *env.action_space.shape)
    a1 = rng.uniform(-1, 1, shape).astype(np.float32)
    a2 = -np.ones(shape, dtype=np.float32)  # a very different scheme
    r1, r2 = _rollout(env, 7, a1), _rollout(env, 7, a2)
    for g1, g2 in zip(r1["gain"], r2["gain"], strict=True):
        np.testing.assert_array_equal(g1, g2)
    for i1, i2 in zip(r1["info"], r2["info"], strict=True):
        np.testing.assert_array_equal(i1["gain_ul"], i2["gain_ul"])
        np.testing.assert_array_equal(i1["gain_dl"], i2["gain_dl"])
    assert r1["reward"] != r2["reward"]


def test_unseeded_resets_differ_but_follow_the_first_seed() -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=5)
    g1 = env.unwrapped.current_gain_ul
    env.reset()
    g2 = env.unwrapped.current_gain_ul
    assert not np.array_equal(g1, g2)
    env.reset(seed=5)
    np.testing.assert_array_equal(env.unwrapped.current_gain_ul, g1)
    env.reset()
    np.testing.assert_array_equal(env.unwrapped.current_gain_ul, g2)


def test_channel_chunks_continue_the_process(monkeypatch: pytest.MonkeyPatch) -> None:
    import sc3env.env as env_module

    monkeypatch.setattr(env_module, "MAX_CHUNK_CYCLES", 5)
    # Speed 0: J0 = 1, the fading never changes; it must carry over chunk boundaries.
    env = gym.make(ENV_ID, speed_m_per_s=0.0, horizon=23)
    assert env.unwrapped._core.chunk_cycles == 5
    env.reset(seed=3)
    first = env.unwrapped.current_gain_ul
    for _ in range(23):
        info = env.step(env.action_space.sample())[4]
        np.testing.assert_array_equal(info["gain_ul"], first)
    # With fading, chunked traces are still the same for the same seed, and the
    # vector env (same chunking) reproduces them.
    env = gym.make(ENV_ID, horizon=23)
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", horizon=23)
    venv.reset(seed=[8, 9])
    env.reset(seed=9)
    for _ in range(23):
        a = np.zeros((2, 8), dtype=np.float32)
        vinfo = venv.step(a)[4]
        info = env.step(a[1])[4]
        np.testing.assert_array_equal(vinfo["gain_dl"][1], info["gain_dl"])
