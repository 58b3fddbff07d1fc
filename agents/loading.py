"""Loading saved agents: :func:`load_agent` gives a :class:`TrainedAgent` whose ``predict``
has the same signature as the schemes', so evaluation treats agents and schemes alike.

By default only JSON and safetensors are read (:mod:`agents.storage`'s safe files, checked
against the manifest) and the SB3 model is rebuilt from the recorded configuration;
``trusted=True`` reads SB3's pickle-based ``model.zip`` instead.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from agents.factory import ALGOS
from agents.storage import (
    AGENT_FORMAT,
    MANIFEST,
    SAFE_FILES,
    TRAINING_STATE,
    AgentFormatError,
    decode_json,
    normalization_record,
    rms_from_record,
    space_from_record,
    verify_manifest,
)
from agents.structured import (
    EpisodeTracker,
    RequirementMap,
    episode_tracker,
    resolve_structure_kwargs,
    structure_map,
)

__all__ = [
    "TrainedAgent",
    "build_model_from_record",
    "expects_obs_normalization",
    "is_agent_folder",
    "load_agent",
    "load_policy_weights",
    "load_training_state",
    "read_agent_record",
    "structure_of",
]


def structure_of(config: dict[str, Any]) -> RequirementMap | None:
    """The action/observation structure a run's ``config.json`` names (``hyperparams``
    ``structure`` / ``structure_kwargs``; absent: none)."""
    hyper = config.get("hyperparams") or {}
    return structure_map(
        hyper.get("structure"), dict(config.get("env_kwargs", {})), hyper.get("structure_kwargs")
    )


@dataclass
class TrainedAgent:
    """A loaded agent with the schemes' ``predict`` interface (observations are normalized
    with the statistics saved at training time).

    With a ``structure`` (:mod:`agents.structured`, rebuilt from ``config`` when not given)
    ``predict`` takes the env's raw observation, adds the structure's features, and maps the
    policy's action through the structure to the raw env action: the agent runs on the
    plain env.
    """

    model: BaseAlgorithm
    config: dict[str, Any]
    obs_rms: Any | None = None
    clip_obs: float = 10.0
    epsilon: float = 1e-8
    name: str = "agent"
    structure: RequirementMap | None = None
    privileged = False
    _tracker: EpisodeTracker | None = field(init=False, default=None, repr=False, compare=False)
    """The structure's per-env episode statistics (``large_scale="episode"``): reset by
    ``predict``'s ``episode_start``, as the causal schemes' statistics are."""

    def __post_init__(self) -> None:
        if self.structure is None:
            self.structure = structure_of(self.config)
        self._tracker = episode_tracker(self.structure)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return dict(self.config.get("env_kwargs", {}))

    def for_env(self, env: gym.Env) -> TrainedAgent:
        """This agent with its structure sized for ``env``'s static scenario (the cell
        bandwidth and loop configurations it is deployed in; never the channel state); the
        policy is unchanged. Without a structure, the agent itself."""
        if self.structure is None:
            return self
        hyper = self.config.get("hyperparams") or {}
        rmap = RequirementMap.from_env(
            env, **resolve_structure_kwargs(hyper.get("structure_kwargs"))
        )
        if (rmap.k, rmap.n_obs) != (self.structure.k, self.structure.n_obs):
            raise ValueError(
                f"env has {rmap.k} loops and {rmap.n_obs} observations; the agent was trained "
                f"on {self.structure.k} and {self.structure.n_obs}"
            )
        return replace(self, structure=rmap)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        """Shape of the observation ``predict`` takes: the env's (a structure appends its
        features itself, so the policy's own space is larger)."""
        if self.structure is None:
            return tuple(self.model.observation_space.shape)
        return (self.structure.n_obs,)

    def normalize(self, observation: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return np.asarray(observation, dtype=np.float32)
        obs = (np.asarray(observation) - self.obs_rms.mean) / np.sqrt(
            self.obs_rms.var + self.epsilon
        )
        return np.clip(obs, -self.clip_obs, self.clip_obs).astype(np.float32)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        if self.structure is None:
            return self.model.predict(
                self.normalize(observation),
                state=state,
                episode_start=episode_start,
                deterministic=deterministic,
            )
        raw = np.asarray(observation)
        large = None
        if self._tracker is not None:
            large = self._tracker.update(raw, episode_start)
        plan = self.structure.plan(raw, large)
        action, state = self.model.predict(
            self.normalize(self.structure.observe(plan)),
            state=state,
            episode_start=episode_start,
            deterministic=deterministic,
        )
        env_action = self.structure.env_action(
            plan, np.asarray(action).reshape(plan.obs.shape[0], -1)
        )
        return (env_action[0] if raw.ndim == 1 else env_action), state


class _SpacesEnv(gym.Env):
    """An env that only carries spaces: SB3 needs one to build a model for inference."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, False, False, {}


def read_agent_record(folder: str | Path, *, resume: bool = False) -> dict[str, Any]:
    """``folder``'s ``agent.json`` and ``config.json`` after the manifest check (JSON only).
    ``resume``: also check ``training_state.pt``."""
    folder = Path(folder)
    names = [*SAFE_FILES, *([TRAINING_STATE] if resume else [])]
    verify_manifest(folder, names)
    try:
        record = json.loads((folder / "agent.json").read_text())
        config = json.loads((folder / "config.json").read_text())
    except ValueError as exc:
        raise AgentFormatError(f"{folder}: unreadable JSON ({exc})") from None
    if record.get("format") != AGENT_FORMAT:
        raise AgentFormatError(f"{folder / 'agent.json'}: format {record.get('format')!r}")
    record["config"] = config
    return record


def expects_obs_normalization(config: dict[str, Any]) -> bool:
    """Whether the run normalized observations (hyperparameter ``normalize``)."""
    norm = (config.get("hyperparams") or {}).get("normalize") or {}
    return bool(norm) and bool(norm.get("norm_obs", True))


def load_policy_weights(model: BaseAlgorithm, folder: str | Path) -> None:
    """``policy.safetensors`` into ``model.policy`` (every key must match)."""
    from safetensors.torch import load_file

    path = Path(folder) / "policy.safetensors"
    try:
        weights = load_file(str(path), device="cpu")
        model.policy.load_state_dict(weights, strict=True)
    except (RuntimeError, OSError, ValueError) as exc:
        raise AgentFormatError(f"{path}: does not fit the recorded policy ({exc})") from None


def load_training_state(model: BaseAlgorithm, folder: str | Path) -> None:
    """Optimizer states and torch variables from ``training_state.pt`` (no unpickling of
    anything but tensors and plain containers: ``weights_only=True``)."""
    from stable_baselines3.common.save_util import recursive_getattr

    path = Path(folder) / TRAINING_STATE
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError for anything that is not plain data
        raise AgentFormatError(f"{path}: refused by the safe loader ({exc})") from None
    for name, sd in state.get("optimizers", {}).items():
        recursive_getattr(model, name).load_state_dict(sd)
    with torch.no_grad():
        for name, value in state.get("variables", {}).items():
            recursive_getattr(model, name).copy_(value)  # in place: optimizers hold it


def build_model_from_record(
    record: dict[str, Any], *, seed: int | None = None, device: str = "cpu"
) -> BaseAlgorithm:
    """The SB3 model (no weights yet) rebuilt for inference from a saved record: its
    algorithm, policy kwargs and spaces (``train.py --resume`` rebuilds from the run's
    hyperparameters with :func:`make_model` instead)."""
    algo = str(record.get("algo") or record["config"].get("algo", "ppo"))
    if algo not in ALGOS:
        raise AgentFormatError(f"unknown algo {algo!r} in agent.json")
    obs_space = space_from_record(record["observation_space"])
    act_space = space_from_record(record["action_space"])
    venv = DummyVecEnv([lambda: _SpacesEnv(obs_space, act_space)])
    extra: dict[str, Any] = {
        "policy_kwargs": decode_json(record.get("policy_kwargs") or {}, "policy_kwargs")
    }
    if algo in ("sac", "td3"):
        extra["buffer_size"] = 1  # inference only: no replay memory
    if algo == "ppo":
        extra.update(n_steps=2, batch_size=2)  # a tiny rollout buffer, never filled
    if record.get("use_sde"):
        extra["use_sde"] = True
    return ALGOS[algo](
        str(record.get("policy", "MlpPolicy")), venv, seed=seed, device=device, verbose=0, **extra
    )


def _trusted_load(folder: Path, config: dict[str, Any]) -> TrainedAgent:
    """The pickle-based path (SB3's ``model.zip``, ``vecnormalize.pkl``): runs code from the
    files, so only for agents whose source you trust."""
    algo = config.get("algo", "ppo")
    if not (folder / "model.zip").exists():
        raise FileNotFoundError(f"{folder / 'model.zip'}: missing (trusted=True loads it)")
    if (folder / MANIFEST).exists():
        verify_manifest(folder, ["model.zip", "config.json"])
    model = ALGOS[algo].load(folder / "model.zip", device="cpu")
    norm: dict[str, Any] | None = None
    if (folder / "vecnormalize.pkl").exists():
        import pickle

        with open(folder / "vecnormalize.pkl", "rb") as fh:
            vn = pickle.load(fh)
        if not isinstance(vn, VecNormalize):
            raise AgentFormatError(f"{folder / 'vecnormalize.pkl'}: not a VecNormalize")
        norm = normalization_record(vn)
    elif (folder / "agent.json").exists():
        norm = json.loads((folder / "agent.json").read_text()).get("normalization")
    if norm is None and expects_obs_normalization(config):
        raise FileNotFoundError(
            f"{folder / 'vecnormalize.pkl'}: missing, but config.json says observations were "
            "normalized in training (the agent would act on unnormalized observations)"
        )
    return _agent(model, config, norm, folder)


def _agent(
    model: BaseAlgorithm, config: dict[str, Any], norm: dict[str, Any] | None, folder: Path
) -> TrainedAgent:
    use = norm is not None and norm.get("norm_obs")
    return TrainedAgent(
        model=model,
        config=config,
        obs_rms=rms_from_record(norm["obs_rms"]) if use else None,
        clip_obs=float(norm["clip_obs"]) if norm else 10.0,
        epsilon=float(norm["epsilon"]) if norm else 1e-8,
        name=str(config.get("run_name", folder.name)),
    )


def load_agent(folder: str | Path, *, trusted: bool = False) -> TrainedAgent:
    """Load an agent saved by :func:`save_agent` (or by ``train.py``).

    By default only JSON and safetensors are read (``config.json``, ``agent.json``,
    ``policy.safetensors``, each checked against ``manifest.json``) and the policy is
    rebuilt from the recorded configuration: a downloaded agent cannot run code on load.
    ``trusted=True`` instead reads SB3's ``model.zip`` (and ``vecnormalize.pkl``), which
    unpickles data and so can run arbitrary code: only for agents whose source you trust
    (old folders without ``manifest.json``). A folder path or its ``model.zip`` /
    ``policy.safetensors`` is accepted.
    """
    folder = Path(folder)
    if folder.name in ("model.zip", "policy.safetensors", MANIFEST):
        folder = folder.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such agent folder")
    if trusted:
        config = json.loads((folder / "config.json").read_text())
        return _trusted_load(folder, config)
    record = read_agent_record(folder)
    config = record["config"]
    norm = record.get("normalization")
    if expects_obs_normalization(config) and not (norm and norm.get("norm_obs")):
        raise AgentFormatError(
            f"{folder / 'agent.json'}: no observation statistics, but config.json says "
            "observations were normalized in training"
        )
    seed = config.get("seed")
    model = build_model_from_record(record, seed=int(seed) if seed is not None else None)
    load_policy_weights(model, folder)
    model.num_timesteps = int(record.get("counters", {}).get("num_timesteps", 0))
    return _agent(model, config, norm, folder)


def is_agent_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds a saved agent (either format), without reading it."""
    folder = Path(folder)
    return (folder / "config.json").exists() and (
        (folder / MANIFEST).exists() or (folder / "model.zip").exists()
    )
