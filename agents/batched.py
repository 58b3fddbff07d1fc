"""An SB3 ``VecEnv`` that steps all its envs as one batch: :class:`BatchedVecEnv`.

SB3's ``DummyVecEnv`` steps ``n`` Gymnasium envs one by one, so every env-step pays the
env's fixed cost of some twenty small numpy calls, and deep-copies its ``info``. The
simulator core is batched (:class:`sc3env.vector.MultiLoopVectorEnv`): one step of ``n``
envs costs about what one env costs. This adapter puts that batch behind SB3's ``VecEnv``
API and reproduces, bit for bit, what ``make_vec_env``'s per-env stack gives
(``DummyVecEnv`` of ``Monitor(gym.make(ENV_ID, **kw))``, optionally inside
:class:`agents.rewards.RewardTransform`):

* env ``i`` is ``reset(seed=seed + i)`` when built, ``seed(s)`` seeds the next reset with
  ``s + i`` (SB3's convention), and an episode's end resets with the envs' own streams
  (:class:`~sc3env.vector.MultiLoopVectorEnv` equals single envs bitwise, a tested contract);
* rewards are float32 (as ``DummyVecEnv`` stores them), transformed by
  :func:`agents.rewards.transform_reward`, the env's reward kept in ``info["env_reward"]``;
* each env's ``info`` holds its row of every per-loop array, ``"TimeLimit.truncated"``,
  and at an episode's end ``"terminal_observation"`` and Monitor's ``"episode"``
  (``{"r", "l", "t"}``, the return summed in the order Monitor sums it).

The envs share one horizon and never terminate early, so they end their episodes on the
same step. Training through this adapter gives the same model as through ``DummyVecEnv``
(``tests/test_batched_vec_env.py`` trains both and compares the weights).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv

from agents.rewards import REWARD_TRANSFORMS, RewardTransform, transform_reward
from sc3env.vector import MultiLoopVectorEnv

__all__ = ["BatchedVecEnv", "vec_indices"]


class BatchedVecEnv(VecEnv):
    """``n_envs`` envs of ``gym.make(ENV_ID, **env_kwargs)`` stepped as one batch, env ``i``
    seeded ``seed + i`` (module docstring).

    ``get_attr`` answers from the batch (every env has the same configuration);
    ``set_attr`` and ``env_method`` are refused (``NotImplementedError``): they would act
    on single envs this adapter does not hold.
    """

    def __init__(
        self,
        env_kwargs: dict[str, Any],
        n_envs: int,
        seed: int,
        reward_transform: str = "none",
        epsilon: float = 1e-3,
    ) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        if reward_transform not in REWARD_TRANSFORMS:
            raise ValueError(
                f"reward_transform must be one of {REWARD_TRANSFORMS}, got {reward_transform!r}"
            )
        self.venv = MultiLoopVectorEnv(num_envs=n_envs, **env_kwargs)
        self.reward_transform = reward_transform
        self.epsilon = float(epsilon)
        super().__init__(n_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions: np.ndarray | None = None
        # As make_vec_env's per-env factory: each env reset with seed + i once built.
        self.venv.reset(seed=[int(seed) + i for i in range(n_envs)])
        self._start_episode()

    def _start_episode(self) -> None:
        self._returns = np.zeros(self.num_envs)  # Monitor's running sum, from 0, in order
        self._length = 0
        self._t_start = time.time()

    # -- VecEnv API ----------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        options = self._options[0]
        if any(o != options for o in self._options):
            raise ValueError("BatchedVecEnv resets every env with the same options")
        obs, _ = self.venv.reset(seed=list(self._seeds), options=options or None)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        self._start_episode()
        return obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("call step_async() before step_wait()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        # Monitor sums float(reward) per env from 0 in step order: the same bits as here.
        self._returns += reward
        self._length += 1
        keys = [key for key in info if not key.startswith("_")]
        infos: list[dict[str, Any]] = [
            {key: info[key][i] for key in keys} for i in range(self.num_envs)
        ]
        if self.reward_transform != "none":  # RewardTransform keeps the env's reward
            for item, env_reward in zip(infos, reward.tolist(), strict=True):
                item["env_reward"] = env_reward
            reward = transform_reward(self.reward_transform, self.epsilon, reward)
        dones = np.logical_or(terminated, truncated)
        if dones.any():
            if not dones.all():  # a shared horizon and no early termination: never
                raise RuntimeError("BatchedVecEnv's envs must end their episodes together")
            elapsed = round(time.time() - self._t_start, 6)
            for i, item in enumerate(infos):
                item["episode"] = {
                    "r": round(float(self._returns[i]), 6),
                    "l": self._length,
                    "t": elapsed,
                }
                item["terminal_observation"] = obs[i].copy()
            obs, _ = self.venv.reset()  # each env's own stream continues (no seed)
            self._start_episode()
        for i, item in enumerate(infos):
            item["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs.copy(), reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise NotImplementedError("BatchedVecEnv holds no single envs to set attributes on")

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
        raise NotImplementedError("BatchedVecEnv holds no single envs to call methods on")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        # Monitor's episode statistics are reproduced; the reward transform when set.
        wrapped = wrapper_class is Monitor or (
            wrapper_class is RewardTransform and self.reward_transform != "none"
        )
        return [wrapped] * len(self._indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    def _indices(self, indices: Any) -> list[int]:
        return vec_indices(indices, self.num_envs)


def vec_indices(indices: Any, num_envs: int) -> list[int]:
    """SB3's ``VecEnvIndices`` (``None``: all, an int, or an iterable) as a list."""
    if indices is None:
        return list(range(num_envs))
    if isinstance(indices, int):
        return [indices]
    return list(indices)
