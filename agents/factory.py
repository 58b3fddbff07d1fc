"""stable-baselines3 algorithms for sc3env: hyperparameters, vectorized envs and models.

Hyperparameters live in ``agents/hyperparams.yaml`` keyed by env id, algorithm and scenario
(RL Baselines3 Zoo style): the ``default`` entry applies to every scenario, then
``default:<cost_mode>`` to every scenario in that cost mode; a scenario's own entry, and then
``<scenario>:<cost_mode>``, override them key by key.

The run key ``structure: requirement`` (:mod:`agents.structured`) puts a requirement-aware
action map (and observation features) between the policy and the env, in training
(:func:`make_vec_env`) and in :meth:`agents.loading.TrainedAgent.predict` (rebuilt from
``config.json``), so a loaded agent still takes the env's observation and returns a raw env
action. Saving is :mod:`agents.storage`, loading :mod:`agents.loading`.
"""

from __future__ import annotations

import copy
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
import yaml
from stable_baselines3 import A2C, PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

from agents.batched import BatchedVecEnv
from agents.rewards import REWARD_TRANSFORMS, RewardTransform
from agents.structured import (
    RequirementVecEnv,
    structure_map,
)
from sc3env import ENV_ID  # importing sc3env also registers the env id

__all__ = [
    "ACTIVATIONS",
    "ALGOS",
    "ENV_ID",
    "REWARD_TRANSFORMS",
    "RUN_KEYS",
    "RewardTransform",
    "apply_overrides",
    "load_hyperparams",
    "make_model",
    "make_vec_env",
    "resolve_algo_kwargs",
]

ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "td3": TD3, "a2c": A2C}
HYPERPARAMS_PATH = Path(__file__).with_name("hyperparams.yaml")
# Keys of a hyperparameter entry that configure the run rather than the algorithm.
RUN_KEYS = ("n_envs", "normalize", "policy", "reward_transform", "structure", "structure_kwargs")
ACTIVATIONS: dict[str, type[torch.nn.Module]] = {
    "tanh": torch.nn.Tanh,
    "relu": torch.nn.ReLU,
    "elu": torch.nn.ELU,
    "silu": torch.nn.SiLU,
    "gelu": torch.nn.GELU,
}


def load_hyperparams(
    algo: str,
    *,
    env_id: str = ENV_ID,
    scenario: str = "default",
    cost_mode: str = "stationary",
    path: str | Path = HYPERPARAMS_PATH,
) -> dict[str, Any]:
    """Merged hyperparameters for ``algo`` on ``env_id``/``scenario``/``cost_mode``."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {algo!r}")
    with open(path) as fh:
        table = yaml.safe_load(fh)
    try:
        per_algo = table[env_id][algo]
    except KeyError:
        raise ValueError(f"no hyperparameters for {env_id!r}/{algo!r} in {path}") from None
    merged: dict[str, Any] = {}
    keys = ["default", f"default:{cost_mode}", scenario, f"{scenario}:{cost_mode}"]
    for key in dict.fromkeys(keys):  # in order, each once
        merged.update(copy.deepcopy(per_algo.get(key) or {}))
    return merged


def apply_overrides(hyper: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``hyper`` with ``overrides`` applied; dotted keys reach into nested dicts
    (``policy_kwargs.log_std_init``)."""
    out = copy.deepcopy(hyper)
    for key, value in overrides.items():
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            child = node.get(part)
            if not isinstance(child, dict):
                child = {}
                node[part] = child
            node = child
        node[leaf] = value
    return out


def _env_factory(
    env_kwargs: dict[str, Any], seed: int, rank: int, reward_transform: str = "none"
) -> Callable[[], gym.Env]:
    def make() -> gym.Env:
        # Monitor inside the transform: episode statistics stay in the env's reward.
        env: gym.Env = Monitor(gym.make(ENV_ID, **env_kwargs))
        if reward_transform != "none":
            env = RewardTransform(env, reward_transform)
        env.reset(seed=seed + rank)
        env.action_space.seed(seed + rank)
        return env

    return make


def make_vec_env(
    env_kwargs: dict[str, Any],
    *,
    n_envs: int,
    seed: int,
    subprocess: bool = False,
    batched: bool = False,
    normalize: dict[str, Any] | None = None,
    training: bool = True,
    reward_transform: str = "none",
    structure: str | None = None,
    structure_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """``n_envs`` copies of the env (env ``i`` seeded ``seed + i``), optionally in worker
    processes (``subprocess``) or stepped as one batch in this process (``batched``:
    :class:`agents.batched.BatchedVecEnv`, the same numbers as the per-env stack, several
    times faster per env-step), optionally wrapped in ``VecNormalize``; ``reward_transform`` see
    :class:`RewardTransform`; ``structure`` (``"requirement"``) puts the requirement map of
    :mod:`agents.structured` between the policy and the envs (batched, below the
    normalization)."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if reward_transform not in REWARD_TRANSFORMS:
        raise ValueError(
            f"reward_transform must be one of {REWARD_TRANSFORMS}, got {reward_transform!r}"
        )
    if subprocess and batched:
        raise ValueError("make_vec_env: choose subprocess or batched, not both")
    fns = [_env_factory(env_kwargs, seed, i, reward_transform) for i in range(n_envs)]
    if batched:
        venv: VecEnv = BatchedVecEnv(env_kwargs, n_envs, seed, reward_transform)
    elif subprocess:
        # Workers ignore Ctrl-C (forked: they inherit it): the parent stops them through
        # close(), so a SIGINT to the process group gives no worker tracebacks.
        import threading

        main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
        try:
            venv = SubprocVecEnv(fns, start_method="fork")
        finally:
            if main_thread:
                signal.signal(signal.SIGINT, previous)
    else:
        venv = DummyVecEnv(fns)
    venv.seed(seed)
    rmap = structure_map(structure, env_kwargs, structure_kwargs)
    if rmap is not None:
        venv = RequirementVecEnv(venv, rmap)
    if normalize:
        venv = VecNormalize(venv, training=training, **normalize)
    return venv


def make_model(
    algo: str,
    venv: VecEnv,
    hyper: dict[str, Any],
    *,
    seed: int,
    tensorboard_log: str | None = None,
    device: str = "cpu",
) -> BaseAlgorithm:
    """Build the SB3 model from merged hyperparameters (run keys removed).

    Strings ``"lin_<x>"`` for ``learning_rate``/``clip_range`` are linear schedules from
    ``x`` to 0 (Zoo style); ``policy_kwargs.activation_fn`` may name an activation
    (:data:`ACTIVATIONS`).
    """
    kwargs = resolve_algo_kwargs(hyper)
    return ALGOS[algo](
        hyper.get("policy", "MlpPolicy"),
        venv,
        seed=seed,
        tensorboard_log=tensorboard_log,
        device=device,
        verbose=0,
        **kwargs,
    )


def resolve_algo_kwargs(hyper: dict[str, Any]) -> dict[str, Any]:
    """The algorithm's keyword arguments: run keys dropped, schedules and names resolved."""
    kwargs = {k: copy.deepcopy(v) for k, v in hyper.items() if k not in RUN_KEYS}
    for key in ("learning_rate", "clip_range"):
        value = kwargs.get(key)
        if isinstance(value, str) and value.startswith("lin_"):
            kwargs[key] = LinearSchedule(float(value[4:]), 0.0, 1.0)
    pk = kwargs.get("policy_kwargs")
    if isinstance(pk, dict) and isinstance(pk.get("activation_fn"), str):
        name = pk["activation_fn"].lower()
        if name not in ACTIVATIONS:
            raise ValueError(f"activation_fn must be one of {sorted(ACTIVATIONS)}, got {name!r}")
        pk["activation_fn"] = ACTIVATIONS[name]
    return kwargs
