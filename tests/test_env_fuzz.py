"""Random actions over many seeds and configurations: finite, in-space, robust inputs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sc3env  # noqa: F401
from sc3env import ENV_ID
from sc3env.env import INFO_KEYS

CONFIGS = [
    {},
    {"scenario": "paper"},
    {"n_loops": 16, "fading": "rician", "cost_mode": "dynamic"},
    {"n_loops": 3, "cpu_mode": "shared", "time_control": "action"},
    {"mobility": True, "mobility_model": "random_waypoint", "speed_m_per_s": 30.0},
    {"duplex": "tdd", "path_loss_model": "uma", "csi_noise_std_db": 5.0, "csi_delay": 1},
    {"bandwidth_hz": 1e3, "cost_mode": "dynamic", "unstable_penalty": 1e6},  # starved cell
    {"bandwidth_hz": 1e9, "shadowing_std_db": 30.0},  # huge and wild
]


@pytest.mark.parametrize("kw", CONFIGS)
def test_random_actions_stay_finite_and_in_space(kw: dict) -> None:
    env = gym.make(ENV_ID, horizon=60, **kw)
    space = env.observation_space
    for seed in range(6):
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        assert space.contains(obs)
        for t in range(60):
            scale = (0.5, 1.0, 3.0, 100.0)[t % 4]  # in range, at the bounds, beyond them
            a = (scale * rng.standard_normal(env.action_space.shape)).astype(np.float32)
            if t % 7 == 0:
                a = np.sign(a).astype(np.float32)  # corners of the box
            obs, reward, terminated, truncated, info = env.step(a)
            assert space.contains(obs), (seed, t)
            assert np.isfinite(reward) and reward <= 0.0
            assert terminated is False
            for key in INFO_KEYS:
                v = np.asarray(info[key], dtype=float)
                assert np.all(np.isfinite(v)), key
            for key in ("bandwidth_ul_hz", "bandwidth_dl_hz", "task_bits", "excess_cost"):
                assert np.all(info[key] >= 0), key
        assert truncated is True


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("kw", [{}, {"time_control": "action", "cpu_mode": "shared"}])
def test_non_finite_actions_raise(bad: float, kw: dict) -> None:
    env = gym.make(ENV_ID, **kw)
    env.reset(seed=0)
    n = env.action_space.shape[0]
    for pos in (0, n // 2, n - 1):
        a = np.zeros(n, dtype=np.float32)
        a[pos] = bad
        with pytest.raises(ValueError, match="finite"):
            env.step(a)
    env.step(np.zeros(n, dtype=np.float32))  # still usable afterwards


@pytest.mark.parametrize("shape", [(), (7,), (9,), (2, 8), (8, 1)])
def test_wrong_shape_raises(shape: tuple[int, ...]) -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(shape, dtype=np.float32))


def test_large_finite_actions_are_clipped_not_rejected() -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    a = np.full(8, 3e38, dtype=np.float32)
    a[::2] = -3e38
    info = env.step(a)[4]
    assert np.all(np.isfinite(info["bandwidth_ul_hz"]))
    info = env.step([0.1] * 8)[4]  # lists work too
    assert np.all(np.isfinite(info["task_bits"]))


def test_extreme_margins_do_not_overflow() -> None:
    """A loop with a huge margin (e^z overflows) and a huge growth factor (dynamic)."""
    for cost_mode in ("stationary", "dynamic"):
        env = gym.make(
            ENV_ID,
            scenario="paper",
            cost_mode=cost_mode,
            n_state=1,
            log2_det_a=0.0,
            bandwidth_hz=1e9,
        )
        env.reset(seed=0)
        info = env.step(np.zeros(2, dtype=np.float32))[4]
        assert info["excess_cost"][0] >= 0 and np.isfinite(info["excess_cost"][0])
        env = gym.make(ENV_ID, scenario="paper", cost_mode=cost_mode, n_state=1, log2_det_a=5000.0)
        env.reset(seed=0)
        for _ in range(3):
            info = env.step(np.zeros(2, dtype=np.float32))[4]
        assert not info["stable"][0] and np.isfinite(info["excess_cost"][0])
