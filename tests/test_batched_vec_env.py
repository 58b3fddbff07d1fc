"""BatchedVecEnv equals make_vec_env's per-env stack bit for bit: rollouts, episode
statistics, reward transforms, wrappers on top, and whole PPO trainings."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor

from agents.batched import BatchedVecEnv
from agents.factory import make_vec_env
from agents.rewards import RewardTransform, transform_reward


def _assert_same_step(ra: tuple, rb: tuple, t: int) -> None:
    for x, y in zip(ra[:3], rb[:3], strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x, y), f"step {t}"
    for ia, ib in zip(ra[3], rb[3], strict=True):
        assert set(ia) == set(ib)
        for key, va in ia.items():
            vb = ib[key]
            if key == "episode":
                assert (va["r"], va["l"]) == (vb["r"], vb["l"])
            elif isinstance(va, np.ndarray):
                assert va.dtype == vb.dtype and np.array_equal(va, vb), (t, key)
            else:
                assert va == vb and type(va) is type(vb), (t, key)


@pytest.mark.parametrize(
    ("env_kwargs", "transform", "extra"),
    [
        ({}, "none", {}),
        ({"csi_delay": 1, "csi_history": 4}, "log", {}),
        ({"cost_mode": "dynamic", "horizon": 30}, "sqrt", {}),
        ({"horizon": 40}, "log", {"structure": "requirement"}),
        (
            {"horizon": 40},
            "none",
            {"normalize": {"norm_obs": True, "norm_reward": True, "gamma": 0.0}},
        ),
    ],
)
def test_rollouts_equal_the_per_env_stack(env_kwargs, transform, extra):
    a = make_vec_env(env_kwargs, n_envs=3, seed=5, reward_transform=transform, **extra)
    b = make_vec_env(
        env_kwargs, n_envs=3, seed=5, reward_transform=transform, batched=True, **extra
    )
    assert np.array_equal(a.reset(), b.reset())
    rng = np.random.default_rng(0)
    horizon = env_kwargs.get("horizon", 200)
    ends = 0
    for t in range(2 * horizon + 7):  # two episode ends: auto-reset on each env's stream
        act = rng.uniform(-1.2, 1.2, (3, *a.action_space.shape)).astype(np.float32)
        ra, rb = a.step(act), b.step(act)
        _assert_same_step(ra, rb, t)
        ends += int(ra[2].all())
    assert ends == 2
    # An explicit reseed (SB3's seed(): env i gets s + i at the next reset).
    a.seed(11)
    b.seed(11)
    assert np.array_equal(a.reset(), b.reset())
    act = np.zeros((3, *a.action_space.shape), dtype=np.float32)
    _assert_same_step(a.step(act), b.step(act), -1)


def test_ppo_trains_the_same_model():
    torch.set_num_threads(1)
    params, returns = [], []
    for batched in (False, True):
        venv = make_vec_env(
            {"horizon": 64},
            n_envs=4,
            seed=3,
            batched=batched,
            reward_transform="log",
            normalize={"norm_obs": True, "norm_reward": True, "gamma": 0.0},
        )
        model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=3, device="cpu")
        model.learn(512)
        params.append(torch.cat([p.detach().flatten() for p in model.policy.parameters()]))
        returns.append([e["r"] for e in model.ep_info_buffer])
    assert torch.equal(params[0], params[1])
    assert returns[0] == returns[1] and len(returns[0]) == 512 // 64  # 4 envs x 2 episodes of 64


def test_transform_reward_matches_the_wrapper_elementwise():
    rng = np.random.default_rng(1)
    r = -np.concatenate([[0.0], rng.exponential(1.0, 999) * 10 ** rng.uniform(-6, 3, 999)])
    for kind in ("log", "sqrt", "none"):
        batch = transform_reward(kind, 1e-3, r)
        one = np.array([transform_reward(kind, 1e-3, np.float64(x)) for x in r])
        assert np.array_equal(batch, one)
    assert np.array_equal(transform_reward("log", 1e-3, r), -np.log(1e-3 - r))
    with pytest.raises(ValueError, match="reward_transform"):
        transform_reward("exp", 1e-3, r)


def test_adapter_api_and_errors():
    venv = BatchedVecEnv({"n_loops": 3}, 2, seed=0, reward_transform="log")
    assert venv.get_attr("render_mode") == [None, None]
    assert venv.get_attr("num_envs", indices=1) == [2]
    assert venv.env_is_wrapped(Monitor) == [True, True]
    assert venv.env_is_wrapped(RewardTransform) == [True, True]
    with pytest.raises(NotImplementedError):
        venv.set_attr("x", 1)
    with pytest.raises(NotImplementedError):
        venv.env_method("render")
    with pytest.raises(RuntimeError, match="step_async"):
        venv.step_wait()
    venv.set_options([{"a": 1}, {}])
    with pytest.raises(ValueError, match="same options"):
        venv.reset()
    with pytest.raises(ValueError, match="n_envs"):
        BatchedVecEnv({}, 0, seed=0)
    with pytest.raises(ValueError, match="reward_transform"):
        BatchedVecEnv({}, 1, seed=0, reward_transform="exp")
    with pytest.raises(ValueError, match="subprocess or batched"):
        make_vec_env({}, n_envs=2, seed=0, subprocess=True, batched=True)
