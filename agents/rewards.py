"""Training-reward transforms: one formula (:func:`transform_reward`), used per env by
:class:`RewardTransform` and batched by :class:`agents.batched.BatchedVecEnv`."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["REWARD_TRANSFORMS", "RewardTransform", "transform_reward"]

REWARD_TRANSFORMS = ("none", "log", "sqrt")
"""Training-reward transforms (:class:`RewardTransform`); evaluation always uses the env's."""


def transform_reward(kind: str, epsilon: float, reward: np.ndarray) -> np.ndarray:
    """``-log(epsilon - r)`` (``"log"``), ``-sqrt(max(-r, 0))`` (``"sqrt"``) or ``r``
    (``"none"``), elementwise over a float64 array of env rewards (a new array).

    Element by element the same bits as on each reward alone: numpy's ``log`` and ``sqrt``
    give every element the same result whatever the array's length (a test checks it), so
    a batch of envs trains exactly as single envs do."""
    r = np.asarray(reward, dtype=np.float64)
    if kind == "log":
        return np.negative(np.log(np.subtract(epsilon, r)))
    if kind == "sqrt":
        return np.negative(np.sqrt(np.maximum(np.negative(r), 0.0)))
    if kind == "none":
        return r.copy()
    raise ValueError(f"reward_transform must be one of {REWARD_TRANSFORMS}, got {kind!r}")


class RewardTransform(gym.Wrapper):
    """Training reward ``-log(epsilon - r)`` (``"log"``) or ``-sqrt(-r)`` (``"sqrt"``), with
    ``r = -sum_k excess_k / K <= 0`` the env's reward.

    Each is a strictly increasing map of the reward. Where the reward is a deterministic
    function of the observation and the action (stationary mode with exact, current CSI: the
    default) and ``gamma = 0`` (a contextual bandit), the optimal policy is unchanged; only
    the landscape is reshaped: the unstable plateau (costs up to 100x the optimum) and the
    optimum's neighbourhood get comparable gradient scales. Measured on ``default`` (PPO,
    1M steps, 50 held-out seeds): ``"log"`` reaches the bar's precision on typical cycles
    fastest; none of ``"none"``, ``"sqrt"``, ``"log"`` learns the rare deep-fade cycles that
    dominate the mean gap (all ~8%; ``agents/trained/*/README.md``). Not valid for the dynamic
    mode (the return, not the per-step reward, counts there). The env's reward is kept in
    ``info["env_reward"]``; evaluation never sees the transform.
    """

    def __init__(self, env: gym.Env, kind: str = "log", epsilon: float = 1e-3) -> None:
        super().__init__(env)
        if kind not in REWARD_TRANSFORMS:
            raise ValueError(f"reward_transform must be one of {REWARD_TRANSFORMS}, got {kind!r}")
        self.kind = kind
        self.epsilon = float(epsilon)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["env_reward"] = reward
        if self.kind != "none":
            reward = float(transform_reward(self.kind, self.epsilon, np.float64(reward)))
        return obs, reward, terminated, truncated, info
