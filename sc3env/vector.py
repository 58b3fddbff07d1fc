"""Batched twin of :class:`sc3env.env.MultiLoopEnv`: N envs x K loops in numpy.

``gym.make_vec("sc3env/MultiLoop-v0", num_envs=N, vectorization_mode="vector_entry_point")``.
Sub-env ``i`` draws from its own ``np_random`` exactly as a single env does, so the vector
env reset with ``seed=[s_0, ..., s_{N-1}]`` (or ``seed=s``, meaning ``s + i``, as Gymnasium's
``SyncVectorEnv``) reproduces N single envs reset with those seeds, observation for
observation and reward for reward.

Autoreset mode ``NEXT_STEP`` (Gymnasium 1.x): the step after a sub-env truncates resets
it, returning its first observation with reward 0, ``terminated = truncated = False``, and
masked-out info. All sub-envs share the horizon and never terminate, so they truncate
and reset together (one counter serves all).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sc3env import env as _env_module
from sc3env.core import CoreViews, SimCore, check_action
from sc3env.env import scenario_from_kwargs
from sc3env.observation import gain_center_db
from sc3env.render import render_ansi, render_rgb
from sc3env.scenario import Scenario
from sc3env.seeding import reseed

__all__ = ["MultiLoopVectorEnv"]


class MultiLoopVectorEnv(CoreViews, VectorEnv):
    """N :class:`~sc3env.env.MultiLoopEnv` in lockstep, batched over ``(N, K)`` arrays.

    Arguments are those of :class:`~sc3env.env.MultiLoopEnv` plus ``num_envs``. Observations
    are ``(N, obs_dim)`` float32, rewards ``(N,)`` float64, and ``info`` holds the per-loop
    keys of the single env as ``(N, K)`` arrays, each with its Gymnasium ``_key`` mask.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["ansi", "rgb_array"],
        "render_fps": 10,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        *,
        n_loops: int | None = None,
        scenario: str | Scenario = "default",
        cost_mode: str | None = None,
        time_control: str | None = None,
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        **overrides: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self._check_render_mode(render_mode)
        if max_episode_steps is not None:
            overrides["horizon"] = max_episode_steps
        self.num_envs = num_envs
        self.render_mode = render_mode
        self._base_scenario = scenario_from_kwargs(
            scenario, n_loops, cost_mode, time_control, overrides
        )
        self.gain_center_db = gain_center_db(self._base_scenario)
        self._batch = (num_envs,)
        self._core = SimCore(
            self._base_scenario, self._batch, self.gain_center_db, _env_module.MAX_CHUNK_CYCLES
        )
        k = self._core.k
        self.single_action_space = spaces.Box(
            -1.0, 1.0, self._core.action_shape[1:], dtype=np.float32
        )
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.single_observation_space = spaces.Box(-1.0, 1.0, (self._core.n_obs,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._env_rngs: list[np.random.Generator] | None = None
        self._needs_reset = False
        self._k = k

    # -- views ---------------------------------------------------------------------------
    @property
    def current_gain_ul(self) -> np.ndarray:
        """``(N, K)`` true UL gains of the cycle the next action applies to."""
        return self._core.current_gains[:, : self._k]

    @property
    def current_gain_dl(self) -> np.ndarray:
        return self._core.current_gains[:, self._k :]

    # -- API -----------------------------------------------------------------------------
    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(self.num_envs)]
            super().reset(seed=int(seed))
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs} seeds")
        if self._env_rngs is None:
            self._env_rngs = [seeding.np_random(s)[0] for s in seeds]
        elif None in seeds or not reseed(self._env_rngs, seeds):  # reseed: np_random's streams
            for i, s in enumerate(seeds):
                if s is not None:
                    self._env_rngs[i] = seeding.np_random(s)[0]
        self._core = self._core.for_options(self._base_scenario, options)
        self._needs_reset = False
        return self._core.begin(self._env_rngs), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._env_rngs is None:
            raise RuntimeError("call reset() before step()")
        a = check_action(actions, self._core.action_shape)
        if self._needs_reset:
            # NEXT_STEP autoreset: every sub-env truncated on the last step (shared horizon).
            self._needs_reset = False
            self._core = self._core.for_options(self._base_scenario, None)
            obs = self._core.begin(self._env_rngs)
            zeros = np.zeros(self.num_envs)
            false = np.zeros(self.num_envs, dtype=bool)
            return obs, zeros, false, false.copy(), {}
        obs, reward, info = self._core.step(a)
        done = self._core.t >= self._core.horizon
        self._needs_reset = done
        truncated = np.full(self.num_envs, done)
        terminated = np.zeros(self.num_envs, dtype=bool)
        mask = np.ones(self.num_envs, dtype=bool)
        info.update({"_" + key: mask for key in list(info)})
        return obs, reward, terminated, truncated, info

    def render(self) -> tuple[Any, ...] | None:
        if self.render_mode is None:
            return None
        if self.render_mode == "ansi":
            return (render_ansi(self._core),)
        return (render_rgb(self._core),)
