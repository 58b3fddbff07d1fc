"""stable-baselines3 algorithms for sc3env: hyperparameters, vectorized envs, save and load.

Hyperparameters live in ``agents/hyperparams.yaml`` keyed by env id, algorithm and scenario
(RL Baselines3 Zoo style): the ``default`` entry applies to every scenario; a scenario's own
entry, and then ``<scenario>:<cost_mode>``, override it key by key.

A saved agent is a folder with ``model.zip``, ``vecnormalize.pkl`` (when normalization is on)
and ``config.json`` (everything needed to rebuild the env and repeat the run). Loading it
gives a :class:`TrainedAgent` whose ``predict`` has the same signature as the schemes', so
evaluation treats agents and schemes alike.
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from stable_baselines3 import A2C, PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

import sc3env  # noqa: F401  (registers the env ids)

__all__ = [
    "ALGOS",
    "ENV_ID",
    "TrainedAgent",
    "load_agent",
    "load_hyperparams",
    "make_model",
    "make_vec_env",
    "save_agent",
]

ENV_ID = "sc3env/MultiLoop-v0"
ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "td3": TD3, "a2c": A2C}
HYPERPARAMS_PATH = Path(__file__).with_name("hyperparams.yaml")
# Keys of a hyperparameter entry that configure the run rather than the algorithm.
RUN_KEYS = ("n_envs", "normalize", "policy")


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
    for key in ("default", scenario, f"{scenario}:{cost_mode}"):
        merged.update(copy.deepcopy(per_algo.get(key) or {}))
    return merged


def _env_factory(env_kwargs: dict[str, Any], seed: int, rank: int) -> Callable[[], gym.Env]:
    def make() -> gym.Env:
        env = Monitor(gym.make(ENV_ID, **env_kwargs))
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
    normalize: dict[str, Any] | None = None,
    training: bool = True,
) -> VecEnv:
    """``n_envs`` copies of the env (env ``i`` seeded ``seed + i``), optionally in worker
    processes, optionally wrapped in ``VecNormalize``."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    fns = [_env_factory(env_kwargs, seed, i) for i in range(n_envs)]
    venv: VecEnv = SubprocVecEnv(fns, start_method="fork") if subprocess else DummyVecEnv(fns)
    venv.seed(seed)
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
    """Build the SB3 model from merged hyperparameters (run keys removed)."""
    kwargs = {k: v for k, v in hyper.items() if k not in RUN_KEYS}
    return ALGOS[algo](
        hyper.get("policy", "MlpPolicy"),
        venv,
        seed=seed,
        tensorboard_log=tensorboard_log,
        device=device,
        verbose=0,
        **kwargs,
    )


def _atomic_write_bytes(path: Path, write: Callable[[str], None]) -> None:
    """Write through a temporary file in the same folder, then rename (atomic on POSIX)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_agent(
    folder: str | Path,
    model: BaseAlgorithm,
    config: dict[str, Any],
    venv: VecEnv | None = None,
) -> Path:
    """Save model, normalization statistics and config into ``folder`` (each atomically)."""
    folder = Path(folder)

    def save_model(tmp: str) -> None:
        # SB3 appends ".zip" unless the name already ends with it.
        model.save(tmp)
        if os.path.exists(tmp + ".zip"):
            os.replace(tmp + ".zip", tmp)

    _atomic_write_bytes(folder / "model.zip", save_model)
    if isinstance(venv, VecNormalize):
        _atomic_write_bytes(folder / "vecnormalize.pkl", venv.save)
    text = json.dumps(config, indent=2, sort_keys=True, default=str)
    _atomic_write_bytes(folder / "config.json", lambda tmp: Path(tmp).write_text(text))
    return folder


@dataclass
class TrainedAgent:
    """A loaded agent with the schemes' ``predict`` interface (observations are normalized
    with the statistics saved at training time)."""

    model: BaseAlgorithm
    config: dict[str, Any]
    obs_rms: Any | None = None
    clip_obs: float = 10.0
    epsilon: float = 1e-8
    name: str = "agent"
    privileged = False

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return dict(self.config.get("env_kwargs", {}))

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
        return self.model.predict(
            self.normalize(observation),
            state=state,
            episode_start=episode_start,
            deterministic=deterministic,
        )


def load_agent(folder: str | Path) -> TrainedAgent:
    """Load an agent saved by :func:`save_agent` (or by ``train.py``)."""
    folder = Path(folder)
    if not (folder / "model.zip").exists():
        raise FileNotFoundError(f"no model.zip in {folder}")
    config = json.loads((folder / "config.json").read_text())
    algo = config.get("algo", "ppo")
    model = ALGOS[algo].load(folder / "model.zip", device="cpu")
    obs_rms = None
    clip = 10.0
    eps = 1e-8
    if (folder / "vecnormalize.pkl").exists():
        import pickle

        with open(folder / "vecnormalize.pkl", "rb") as fh:
            vn = pickle.load(fh)
        obs_rms = vn.obs_rms if vn.norm_obs else None
        clip = float(vn.clip_obs)
        eps = float(vn.epsilon)
    return TrainedAgent(
        model=model,
        config=config,
        obs_rms=obs_rms,
        clip_obs=clip,
        epsilon=eps,
        name=str(config.get("run_name", folder.name)),
    )
