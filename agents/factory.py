"""stable-baselines3 algorithms for sc3env: hyperparameters, vectorized envs, save and load.

Hyperparameters live in ``agents/hyperparams.yaml`` keyed by env id, algorithm and scenario
(RL Baselines3 Zoo style): the ``default`` entry applies to every scenario, then
``default:<cost_mode>`` to every scenario in that cost mode; a scenario's own entry, and then
``<scenario>:<cost_mode>``, override them key by key.

A saved agent is a folder (:func:`save_agent`) that loads without unpickling anything:
``policy.safetensors`` (weights), ``agent.json`` (spaces, policy kwargs, normalization
statistics), ``config.json`` (everything needed to rebuild the env and repeat the run),
``training_state.pt`` (optimizer states, ``torch.load(weights_only=True)``) and
``manifest.json`` (hashes that loading checks); SB3's ``model.zip`` is also written but only
read by ``load_agent(folder, trusted=True)``. Loading it gives a :class:`TrainedAgent`
whose ``predict`` has the same signature as the schemes', so evaluation treats agents and
schemes alike.

The run key ``structure: requirement`` (:mod:`agents.structured`) puts a requirement-aware
action map (and observation features) between the policy and the env, in training
(:func:`make_vec_env`) and in :meth:`TrainedAgent.predict` (rebuilt from ``config.json``), so a
loaded agent still takes the env's observation and returns a raw env action.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import A2C, PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

from agents.structured import (
    RequirementMap,
    RequirementVecEnv,
    resolve_structure_kwargs,
    structure_map,
)
from sc3env import ENV_ID  # importing sc3env also registers the env id

__all__ = [
    "AGENT_FORMAT",
    "ALGOS",
    "ENV_ID",
    "REWARD_TRANSFORMS",
    "AgentFormatError",
    "RewardTransform",
    "TrainedAgent",
    "apply_overrides",
    "atomic_dir",
    "atomic_write_text",
    "build_model_from_record",
    "is_agent_folder",
    "load_agent",
    "load_hyperparams",
    "load_policy_weights",
    "load_training_state",
    "make_model",
    "make_vec_env",
    "normalization_record",
    "read_agent_record",
    "resolve_algo_kwargs",
    "restore_normalization",
    "save_agent",
    "save_agent_atomic",
    "structure_of",
    "verify_manifest",
    "write_manifest",
]

ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "td3": TD3, "a2c": A2C}
HYPERPARAMS_PATH = Path(__file__).with_name("hyperparams.yaml")
_UMASK = os.umask(0)
os.umask(_UMASK)
# Keys of a hyperparameter entry that configure the run rather than the algorithm.
RUN_KEYS = ("n_envs", "normalize", "policy", "reward_transform", "structure", "structure_kwargs")
REWARD_TRANSFORMS = ("none", "log", "sqrt")
"""Training-reward transforms (:class:`RewardTransform`); evaluation always uses the env's."""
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
        if self.kind == "log":
            reward = -float(np.log(self.epsilon - float(reward)))
        elif self.kind == "sqrt":
            reward = -float(np.sqrt(max(-float(reward), 0.0)))
        return obs, reward, terminated, truncated, info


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
    normalize: dict[str, Any] | None = None,
    training: bool = True,
    reward_transform: str = "none",
    structure: str | None = None,
    structure_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """``n_envs`` copies of the env (env ``i`` seeded ``seed + i``), optionally in worker
    processes, optionally wrapped in ``VecNormalize``; ``reward_transform`` see
    :class:`RewardTransform`; ``structure`` (``"requirement"``) puts the requirement map of
    :mod:`agents.structured` between the policy and the envs (batched, below the
    normalization)."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if reward_transform not in REWARD_TRANSFORMS:
        raise ValueError(
            f"reward_transform must be one of {REWARD_TRANSFORMS}, got {reward_transform!r}"
        )
    fns = [_env_factory(env_kwargs, seed, i, reward_transform) for i in range(n_envs)]
    if subprocess:
        # Workers ignore Ctrl-C (forked: they inherit it): the parent stops them through
        # close(), so a SIGINT to the process group gives no worker tracebacks.
        import threading

        main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
        try:
            venv: VecEnv = SubprocVecEnv(fns, start_method="fork")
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


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    _atomic_write_bytes(Path(path), lambda tmp: Path(tmp).write_text(text))


def _atomic_write_bytes(path: Path, write: Callable[[str], None]) -> None:
    """Write through a temporary file in the same folder, then rename (atomic on POSIX)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; publish as open() would
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


AGENT_FORMAT = "sc3env-agent/1"
"""Format tag of a saved agent folder (``manifest.json``)."""
MANIFEST = "manifest.json"
SAFE_FILES = ("config.json", "agent.json", "policy.safetensors")
"""What :func:`load_agent` reads by default: JSON and safetensors only (nothing unpickled)."""
TRAINING_STATE = "training_state.pt"
"""Optimizer states and torch variables (``torch.load(weights_only=True)``): for resuming."""
_TORCH_CLASSES: dict[str, type] = {
    **{f"torch.nn.{c.__name__}": c for c in ACTIVATIONS.values()},
    **{f"torch.optim.{n}": getattr(torch.optim, n) for n in ("Adam", "AdamW", "RMSprop", "SGD")},
}


class AgentFormatError(ValueError):
    """An agent folder that cannot be loaded safely (missing, inconsistent or unsafe file)."""


def _encode_json(value: Any, where: str) -> Any:
    """JSON-safe copy of policy kwargs: classes by allow-listed name, no pickles."""
    if isinstance(value, type):
        for name, cls in _TORCH_CLASSES.items():
            if value is cls:
                return {"__class__": name}
        raise ValueError(f"{where}: class {value!r} cannot be saved without pickle")
    if isinstance(value, dict):
        return {str(k): _encode_json(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_encode_json(v, where) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise ValueError(f"{where}: {type(value).__name__} cannot be saved without pickle")


def _decode_json(value: Any, where: str) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__class__"}:
            name = value["__class__"]
            if name not in _TORCH_CLASSES:
                raise AgentFormatError(f"{where}: class {name!r} is not allowed")
            return _TORCH_CLASSES[name]
        return {k: _decode_json(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [_decode_json(v, where) for v in value]
    return value


def _floats(a: Any) -> list[Any]:
    """Float array as a JSON list (repr round-trips float64 exactly; inf as a string)."""
    return [float(x) if np.isfinite(x) else str(float(x)) for x in np.asarray(a, float).ravel()]


def _array(values: list[Any], shape: list[int]) -> np.ndarray:
    return np.asarray([float(v) for v in values], dtype=np.float64).reshape(shape)


def _space_record(space: gym.Space) -> dict[str, Any]:
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(f"only Box spaces can be saved, got {space}")
    return {
        "shape": list(space.shape),
        "dtype": str(space.dtype),
        "low": _floats(space.low),
        "high": _floats(space.high),
    }


def _space(rec: dict[str, Any]) -> gym.spaces.Box:
    shape = [int(n) for n in rec["shape"]]
    dtype = np.dtype(str(rec["dtype"]))
    return gym.spaces.Box(
        low=_array(rec["low"], shape).astype(dtype),
        high=_array(rec["high"], shape).astype(dtype),
        shape=tuple(shape),
        dtype=dtype,
    )


def _rms_record(rms: Any) -> dict[str, Any]:
    mean = np.asarray(rms.mean, dtype=np.float64)
    return {
        "shape": list(mean.shape),
        "mean": _floats(mean),
        "var": _floats(rms.var),
        "count": float(rms.count),
    }


def _rms(rec: dict[str, Any]) -> Any:
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    shape = [int(n) for n in rec["shape"]]
    rms = RunningMeanStd(shape=tuple(shape))
    rms.mean = _array(rec["mean"], shape)
    rms.var = _array(rec["var"], shape)
    rms.count = float(rec["count"])
    return rms


def normalization_record(venv: Any) -> dict[str, Any] | None:
    """A ``VecNormalize``'s statistics and settings as JSON (``None`` without one)."""
    if not isinstance(venv, VecNormalize):
        return None
    return {
        "norm_obs": bool(venv.norm_obs),
        "norm_reward": bool(venv.norm_reward),
        "clip_obs": float(venv.clip_obs),
        "clip_reward": float(venv.clip_reward),
        "epsilon": float(venv.epsilon),
        "gamma": float(venv.gamma),
        "obs_rms": _rms_record(venv.obs_rms),
        "ret_rms": _rms_record(venv.ret_rms),
    }


def restore_normalization(venv: VecNormalize, record: dict[str, Any]) -> VecNormalize:
    """Put saved statistics (:func:`normalization_record`) into ``venv``."""
    venv.obs_rms = _rms(record["obs_rms"])
    venv.ret_rms = _rms(record["ret_rms"])
    for key in ("norm_obs", "norm_reward"):
        setattr(venv, key, bool(record[key]))
    for key in ("clip_obs", "clip_reward", "epsilon", "gamma"):
        setattr(venv, key, float(record[key]))
    return venv


def _sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(folder: str | Path, names: Sequence[str]) -> Path:
    """``manifest.json``: the format and the SHA-256 of each file, written last (atomically),
    so a save interrupted half-way leaves files that do not match it."""
    folder = Path(folder)
    files = {name: _sha256(folder / name) for name in sorted(names)}
    text = json.dumps({"format": AGENT_FORMAT, "files": files}, indent=2, sort_keys=True)
    atomic_write_text(folder / MANIFEST, text)
    return folder / MANIFEST


def verify_manifest(folder: str | Path, names: Sequence[str]) -> dict[str, Any]:
    """Check that each of ``names`` is in ``folder``'s manifest with the recorded hash."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.exists():
        old = (folder / "model.zip").exists()
        hint = (
            " (an old pickle-based agent: load it with trusted=True only if you trust its "
            "source, or convert it with `python -m agents.convert FOLDER`)"
            if old
            else ""
        )
        raise AgentFormatError(f"{path}: missing: not a saved agent folder{hint}")
    try:
        manifest = json.loads(path.read_text())
        files = dict(manifest["files"])
    except (ValueError, KeyError, TypeError) as exc:
        raise AgentFormatError(f"{path}: unreadable manifest ({exc})") from None
    if manifest.get("format") != AGENT_FORMAT:
        raise AgentFormatError(f"{path}: format {manifest.get('format')!r}, need {AGENT_FORMAT}")
    for name in names:
        if name not in files:
            raise AgentFormatError(f"{folder / name}: not listed in {MANIFEST}")
        if not (folder / name).exists():
            raise AgentFormatError(f"{folder / name}: missing (listed in {MANIFEST})")
        if _sha256(folder / name) != files[name]:
            raise AgentFormatError(
                f"{folder / name}: does not match {MANIFEST} (an interrupted or mixed save; "
                "the folder's files come from different saves)"
            )
    return manifest


def save_agent(
    folder: str | Path,
    model: BaseAlgorithm,
    config: dict[str, Any],
    venv: VecEnv | None = None,
    *,
    sb3_zip: bool = True,
    training_state: bool = True,
) -> Path:
    """Save an agent into ``folder`` in a format that loads without unpickling.

    Files: ``policy.safetensors`` (the policy's weights), ``agent.json`` (format, spaces,
    policy kwargs, counters, the ``VecNormalize`` statistics), ``config.json``,
    ``training_state.pt`` (optimizer states, read with ``weights_only=True``, for resuming),
    optionally SB3's own ``model.zip`` (read only by ``load_agent(..., trusted=True)``), and
    ``manifest.json`` last: the SHA-256 of each file, which loading checks, so a folder
    mixing two saves is refused. :func:`save_agent_atomic` also publishes the folder at once.
    """
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = list(SAFE_FILES)
    # clone(): safetensors refuses tensors that share memory.
    weights = {
        k: v.detach().cpu().contiguous().clone() for k, v in model.policy.state_dict().items()
    }
    _atomic_write_bytes(folder / "policy.safetensors", lambda tmp: save_file(weights, tmp))
    if training_state:
        state_names, variable_names = model._get_torch_save_params()
        from stable_baselines3.common.save_util import recursive_getattr

        state = {
            "optimizers": {
                n: recursive_getattr(model, n).state_dict() for n in state_names if n != "policy"
            },
            "variables": {n: recursive_getattr(model, n).detach().cpu() for n in variable_names},
        }
        _atomic_write_bytes(folder / TRAINING_STATE, lambda tmp: torch.save(state, tmp))
        names.append(TRAINING_STATE)
    # The policy by its SB3 alias ("MlpPolicy"): rebuilt from the name, never unpickled.
    aliases = [k for k, v in model.policy_aliases.items() if v is model.policy_class]
    if not aliases:
        raise ValueError(f"policy class {model.policy_class!r} has no SB3 alias to save it by")
    policy_alias = aliases[0]
    record = {
        "format": AGENT_FORMAT,
        "algo": next((k for k, v in ALGOS.items() if isinstance(model, v)), None),
        "policy": str(policy_alias),
        "policy_kwargs": _encode_json(dict(model.policy_kwargs), "policy_kwargs"),
        "observation_space": _space_record(model.observation_space),
        "action_space": _space_record(model.action_space),
        "use_sde": bool(getattr(model, "use_sde", False)),
        "counters": {
            "num_timesteps": int(model.num_timesteps),
            "n_updates": int(getattr(model, "_n_updates", 0)),
            "episode_num": int(getattr(model, "_episode_num", 0)),
        },
        "normalization": normalization_record(venv),
    }
    atomic_write_text(folder / "agent.json", json.dumps(record, indent=2, sort_keys=True))
    text = json.dumps(config, indent=2, sort_keys=True, default=str)
    atomic_write_text(folder / "config.json", text)
    if sb3_zip:

        def save_model(tmp: str) -> None:
            # SB3 appends ".zip" unless the name already ends with it.
            model.save(tmp)
            if os.path.exists(tmp + ".zip"):
                os.replace(tmp + ".zip", tmp)

        _atomic_write_bytes(folder / "model.zip", save_model)
        names.append("model.zip")
    write_manifest(folder, names)
    return folder


def atomic_dir(target: str | Path, fill: Callable[[Path], Any]) -> Path:
    """Fill a temporary sibling folder, then rename it to ``target`` (atomic on POSIX);
    an existing ``target`` is replaced (moved aside first, then removed)."""
    import shutil

    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        fill(tmp)
        os.chmod(tmp, 0o777 & ~_UMASK)  # mkdtemp makes 0700
        if target.exists():
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def save_agent_atomic(
    folder: str | Path,
    model: BaseAlgorithm,
    config: dict[str, Any],
    venv: VecEnv | None = None,
    **kwargs: Any,
) -> Path:
    """:func:`save_agent` into a temporary sibling folder, renamed into place: a kill leaves
    either the previous folder or the new one, never a mix."""
    return atomic_dir(Path(folder), lambda tmp: save_agent(tmp, model, config, venv, **kwargs))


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

    def __post_init__(self) -> None:
        if self.structure is None:
            self.structure = structure_of(self.config)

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
        plan = self.structure.plan(raw)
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
    obs_space = _space(record["observation_space"])
    act_space = _space(record["action_space"])
    venv = DummyVecEnv([lambda: _SpacesEnv(obs_space, act_space)])
    extra: dict[str, Any] = {
        "policy_kwargs": _decode_json(record.get("policy_kwargs") or {}, "policy_kwargs")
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
        obs_rms=_rms(norm["obs_rms"]) if use else None,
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
