"""A PettingZoo view of the multi-loop env: each loop (virtual user) is an agent.

``parallel_env(**env_kwargs)`` wraps one :class:`sc3env.env.MultiLoopEnv` (the same
simulator, the same seeds, the same channels) as a PettingZoo ``ParallelEnv`` with agents
``loop_0 .. loop_{K-1}``. Nothing is re-implemented: the agents' actions are assembled into
the env's action and the env steps once per cycle.

**Action of agent k** (``Box(-1, 1, (A / K,), float32)``): its slice of the env action, in the
env's order, ``[a_share_k, a_ul_k, a_cpu_k (shared CPU only), a_time_k (3, with
time_control="action": ul, comp, dl)]``. The slices come from
:func:`sc3env.action.action_slices`; the joint action of all agents is exactly the env action
(bit for bit: the float32 values are copied, not recomputed).

**Observation of agent k** (``Box(-1, 1, (F + 4,), float32)``): its own ``F`` features, then a
cell summary that every loop is told alike:

* own: element ``k`` of each of the env observation's ``F = n_obs / K`` feature-major blocks
  (UL gain, DL gain, the 7 static features, then whatever per-loop blocks the env appends:
  the dynamic state, ...); :func:`loop_feature_names` names them. ``F`` is read from the
  env's observation space, so new per-loop blocks are picked up without changes here.
* summary (:data:`SUMMARY_FEATURES`): ``log2(K) / 10``, ``log10(B / 1 MHz) / 3`` (B the cell
  bandwidth), and the mean over the K loops of the observed UL and of the observed DL gain
  features; all clipped to [-1, 1]. None depends on the agent or grows with K.

**Reward**: ``reward="shared"`` (default): every agent gets the env's cooperative reward
``-sum_k excess_k / K``; ``reward="own"``: agent k gets ``-excess_k`` (its own excess cost).

**Episode end**: the env truncates after its horizon; all agents then leave together.
``info`` of agent k: the env's per-loop info entries at index k (as numpy scalars).
``state()`` is the env's full observation (for centralized critics).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

import sc3env  # noqa: F401  (registers the env id)
from sc3env import ENV_ID
from sc3env.action import action_slices
from sc3env.env import STATIC_FEATURES

__all__ = [
    "REWARD_MODES",
    "SUMMARY_FEATURES",
    "MultiLoopParallelEnv",
    "agent_action_index",
    "cell_summary",
    "loop_feature_names",
    "n_loop_features",
    "parallel_env",
    "split_observation",
]

REWARD_MODES = ("shared", "own")
SUMMARY_FEATURES = (
    "log2(K) / 10",
    "log10(bandwidth_hz / 1 MHz) / 3",
    "mean over loops of the observed UL gain feature",
    "mean over loops of the observed DL gain feature",
)
"""The cell summary appended to every agent's own features (the same for all agents)."""


def n_loop_features(n_obs: int, n_loops: int) -> int:
    """``F``: per-loop features in an env observation of ``n_obs`` values (feature-major
    blocks of K, the env's documented layout); ValueError if ``n_obs`` is not a multiple."""
    if n_loops < 1 or n_obs % n_loops:
        raise ValueError(
            f"observation of {n_obs} values is not feature-major blocks of K={n_loops} loops"
        )
    return n_obs // n_loops


def loop_feature_names(n_obs: int, n_loops: int) -> tuple[str, ...]:
    """Names of one loop's ``F`` features (blocks past the documented ones: ``extra_i``)."""
    f = n_loop_features(n_obs, n_loops)
    known = ("gain_ul", "gain_dl", *STATIC_FEATURES)
    return tuple(known[i] if i < len(known) else f"extra_{i - len(known)}" for i in range(f))


def split_observation(obs: np.ndarray, n_loops: int) -> np.ndarray:
    """Env observations ``batch + (F K,)`` -> per-loop features ``batch + (K, F)``."""
    obs = np.asarray(obs)
    f = n_loop_features(obs.shape[-1], n_loops)
    return np.swapaxes(obs.reshape(*obs.shape[:-1], f, n_loops), -1, -2)


def cell_summary(obs: np.ndarray, n_loops: int, bandwidth_hz: float) -> np.ndarray:
    """The cell summary ``batch + (4,)`` (:data:`SUMMARY_FEATURES`) of env observations."""
    obs = np.asarray(obs, dtype=np.float32)
    k = n_loops
    n_loop_features(obs.shape[-1], k)  # validates the layout
    batch = obs.shape[:-1]
    head = np.array(
        [math.log2(k) / 10.0, math.log10(float(bandwidth_hz) / 1e6) / 3.0], dtype=np.float64
    )
    gains = np.stack([obs[..., :k].mean(axis=-1), obs[..., k : 2 * k].mean(axis=-1)], axis=-1)
    out = np.concatenate([np.broadcast_to(head, (*batch, 2)), gains], axis=-1)
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def agent_action_index(
    n_loops: int, *, cpu_shared: bool = False, time_control: str = "closed_form"
) -> np.ndarray:
    """``(K, A / K)`` int array: entry ``[k, j]`` is where agent k's action value j sits in
    the env action (:func:`sc3env.action.action_slices`)."""
    k = n_loops
    sl = action_slices(k, cpu_shared=cpu_shared, time_control=time_control)
    cols = [np.arange(k) + sl["share"].start, np.arange(k) + sl["ul"].start]
    if "cpu" in sl:
        cols.append(np.arange(k) + sl["cpu"].start)
    if "time" in sl:
        t0 = sl["time"].start
        cols.extend(t0 + 3 * np.arange(k) + j for j in range(3))  # loop-major (ul, comp, dl)
    return np.stack(cols, axis=1)


class MultiLoopParallelEnv(ParallelEnv):
    """PettingZoo ``ParallelEnv`` over one ``sc3env/MultiLoop-v0`` (module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "sc3env_multiloop_v0",
        "render_modes": ["ansi", "rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(self, *, reward: str = "shared", **env_kwargs: Any) -> None:
        if reward not in REWARD_MODES:
            raise ValueError(f"reward must be one of {REWARD_MODES}, got {reward!r}")
        self.reward_mode = reward
        self.env = gym.make(ENV_ID, **env_kwargs)
        u = self.env.unwrapped
        self.render_mode = u.render_mode
        sc = u.scenario
        self.n_loops = k = int(u.n_loops)
        self.bandwidth_hz = float(sc.bandwidth_hz)
        self._n_obs = int(self.env.observation_space.shape[0])
        self.n_features = n_loop_features(self._n_obs, k)
        self.feature_names = loop_feature_names(self._n_obs, k) + SUMMARY_FEATURES
        self._index = agent_action_index(k, cpu_shared=sc.cpu_shared, time_control=sc.time_control)
        if self._index.size != self.env.action_space.shape[0]:
            raise ValueError(
                f"action layout mismatch: {self._index.size} agent values for an env action of "
                f"{self.env.action_space.shape[0]}"
            )
        self.possible_agents = [f"loop_{i}" for i in range(k)]
        self.agents: list[str] = []
        self._agent_ids = {a: i for i, a in enumerate(self.possible_agents)}
        n_agent_obs = self.n_features + len(SUMMARY_FEATURES)
        self._obs_spaces = {
            a: spaces.Box(-1.0, 1.0, (n_agent_obs,), dtype=np.float32) for a in self.possible_agents
        }
        self._act_spaces = {
            a: spaces.Box(-1.0, 1.0, (self._index.shape[1],), dtype=np.float32)
            for a in self.possible_agents
        }
        self.state_space = self.env.observation_space
        self._last_obs: np.ndarray | None = None

    # -- spaces --------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        self._check_agent(agent)
        return self._obs_spaces[agent]  # the same object each call (PettingZoo checks it)

    def action_space(self, agent: str) -> spaces.Box:
        self._check_agent(agent)
        return self._act_spaces[agent]

    def _check_agent(self, agent: str) -> None:
        if agent not in self._agent_ids:
            raise ValueError(f"unknown agent {agent!r}; agents are loop_0..loop_{self.n_loops - 1}")

    # -- joint <-> per-agent -------------------------------------------------------------
    def agent_observations(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Per-agent observations of one env observation."""
        own = split_observation(obs, self.n_loops)
        summary = cell_summary(obs, self.n_loops, self.bandwidth_hz)
        rows = np.concatenate([own, np.broadcast_to(summary, (self.n_loops, summary.size))], 1)
        rows = rows.astype(np.float32)
        return {a: rows[i] for i, a in enumerate(self.possible_agents)}

    def joint_action(self, actions: dict[str, Any]) -> np.ndarray:
        """The env action (float32) holding each agent's values in its slots."""
        missing = set(self.agents) - set(actions)
        unknown = set(actions) - set(self.possible_agents)
        if missing or unknown:
            raise ValueError(
                f"actions must be given for exactly the live agents: missing {sorted(missing)}, "
                f"unknown {sorted(unknown)}"
            )
        width = self._index.shape[1]
        out = np.empty(self._index.size, dtype=np.float32)
        for agent, value in actions.items():
            a = np.asarray(value, dtype=np.float32).reshape(-1)
            if a.shape != (width,):
                raise ValueError(f"action of {agent} must have {width} values, got {a.shape}")
            out[self._index[self._agent_ids[agent]]] = a
        return out

    # -- PettingZoo API ------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Reset the env; ``options["scenario"]`` (a dict) is passed on as the env's reset
        options (per-episode scenario overrides). Other keys are not used (PettingZoo's API
        test passes arbitrary ones)."""
        env_options = None
        if options and "scenario" in options:
            env_options = options["scenario"]
            if not isinstance(env_options, dict):
                raise ValueError(f"options['scenario'] must be a dict, got {env_options!r}")
        obs, _ = self.env.reset(seed=seed, options=env_options)
        self.agents = list(self.possible_agents)
        self._last_obs = obs
        return self.agent_observations(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("all agents are done: call reset()")
        obs, reward, terminated, truncated, info = self.env.step(self.joint_action(actions))
        self._last_obs = obs
        ids = range(self.n_loops)
        excess = np.asarray(info["excess_cost"], dtype=np.float64)
        if self.reward_mode == "shared":
            rewards = {a: float(reward) for a in self.agents}
        else:
            rewards = {a: -float(excess[i]) for a, i in zip(self.agents, ids, strict=True)}
        per_loop = {key: v for key, v in info.items() if np.ndim(v) == 1 and len(v) == len(ids)}
        infos = {
            a: {key: v[i] for key, v in per_loop.items()}
            for a, i in zip(self.agents, ids, strict=True)
        }
        for a in self.agents:
            infos[a]["env_reward"] = float(reward)
        obs_d = self.agent_observations(obs)
        terms = dict.fromkeys(self.agents, bool(terminated))
        truncs = dict.fromkeys(self.agents, bool(truncated))
        if terminated or truncated:
            self.agents = []
        return obs_d, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """The env's full observation (the global state a centralized critic may see)."""
        if self._last_obs is None:
            raise RuntimeError("call reset() before state()")
        return self._last_obs.copy()

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    @property
    def unwrapped_env(self) -> gym.Env:
        """The single-agent env underneath (``MultiLoopEnv``)."""
        return self.env.unwrapped


def parallel_env(**env_kwargs: Any) -> MultiLoopParallelEnv:
    """The PettingZoo ``ParallelEnv`` view; ``reward="shared" | "own"`` plus the keyword
    arguments of ``gymnasium.make("sc3env/MultiLoop-v0", ...)``."""
    return MultiLoopParallelEnv(**env_kwargs)
