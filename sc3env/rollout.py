"""Run any policy (scheme or agent) on the env over fixed seeds: common random numbers.

Below every layer that runs policies (the agents' callbacks, the evaluation), so it lives
in :mod:`sc3env`; :mod:`evaluation.rollout` re-exports it.

The env's channel trace depends only on its seed (never on actions), so running every
policy on ``reset(seed=s)`` gives every policy the same channels: differences are paired.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from sc3env import ENV_ID  # importing sc3env also registers the env id

__all__ = ["ENV_ID", "EpisodeResult", "PolicyFactory", "run_episode"]

PolicyFactory = Callable[[gym.Env], Any]
"""Builds a policy (anything with ``predict``) for a given env."""


@dataclass
class EpisodeResult:
    """Per-cycle, per-loop records of one episode (arrays ``(steps, K)``)."""

    seed: int
    reward: np.ndarray
    excess_cost: np.ndarray
    lqr_cost: np.ndarray
    stable: np.ndarray
    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    task_bits: np.ndarray
    decision_time_s: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)
    cpu_hz: np.ndarray | None = None
    """``(steps, K)`` CPU frequency each loop computed at (its own, or its pool share)."""

    @property
    def n_loops(self) -> int:
        return self.excess_cost.shape[1]

    @property
    def summed_excess_cost(self) -> float:
        """Sum over loops, mean over cycles (the env's reward is minus this over K, capped
        loop-cycles included)."""
        return float(self.excess_cost.sum(axis=1).mean())

    @property
    def summed_lqr_cost(self) -> float:
        return float(self.lqr_cost.sum(axis=1).mean())

    @property
    def unstable_fraction(self) -> float:
        return float(1.0 - self.stable.mean())


def run_episode(
    make_policy: PolicyFactory,
    env_kwargs: dict[str, Any],
    seed: int,
    *,
    n_steps: int | None = None,
    deterministic: bool = True,
) -> EpisodeResult:
    """One episode of ``n_steps`` cycles (default: the env's horizon) on ``reset(seed)``."""
    env = gym.make(ENV_ID, **env_kwargs)
    try:
        policy = make_policy(env)
        obs, _ = env.reset(seed=seed)
        horizon = int(env.unwrapped.scenario.horizon)
        steps = horizon if n_steps is None else int(n_steps)
        rec: dict[str, list[np.ndarray]] = {
            k: []
            for k in (
                "excess_cost",
                "lqr_cost",
                "stable",
                "bandwidth_ul_hz",
                "bandwidth_dl_hz",
                "task_bits",
                "cpu_hz",
            )
        }
        rewards, times = [], []
        state = None
        start = np.ones((1,), dtype=bool)
        for _ in range(steps):
            t0 = time.perf_counter()
            action, state = policy.predict(
                obs, state=state, episode_start=start, deterministic=deterministic
            )
            times.append(time.perf_counter() - t0)
            start = np.zeros((1,), dtype=bool)
            obs, reward, terminated, truncated, info = env.step(action)
            rewards.append(float(reward))
            for k in rec:
                rec[k].append(np.asarray(info[k]))
            if terminated or truncated:
                obs, _ = env.reset()
                start = np.ones((1,), dtype=bool)
        return EpisodeResult(
            seed=seed,
            reward=np.asarray(rewards),
            decision_time_s=np.asarray(times),
            **{k: np.stack(v) for k, v in rec.items()},
        )
    finally:
        env.close()
