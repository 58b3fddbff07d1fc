"""The safe agent format: a saved agent is a folder that loads without unpickling anything.

``policy.safetensors`` (weights), ``agent.json`` (spaces, policy kwargs, normalization
statistics), ``config.json`` (everything needed to rebuild the env and repeat the run),
``training_state.pt`` (optimizer states, ``torch.load(weights_only=True)``) and
``manifest.json`` (hashes that loading checks, written last); SB3's ``model.zip`` is also
written but only read by ``load_agent(folder, trusted=True)`` (:mod:`agents.loading`).
Every file goes through :mod:`sc3env.files` (a temporary sibling, then a rename).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from agents.factory import ACTIVATIONS, ALGOS
from sc3env.files import atomic_dir, atomic_write_bytes, atomic_write_text

__all__ = [
    "AGENT_FORMAT",
    "MANIFEST",
    "SAFE_FILES",
    "TRAINING_STATE",
    "AgentFormatError",
    "atomic_dir",
    "atomic_write_text",
    "normalization_record",
    "restore_normalization",
    "save_agent",
    "save_agent_atomic",
    "verify_manifest",
    "write_manifest",
]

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


def decode_json(value: Any, where: str) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__class__"}:
            name = value["__class__"]
            if name not in _TORCH_CLASSES:
                raise AgentFormatError(f"{where}: class {name!r} is not allowed")
            return _TORCH_CLASSES[name]
        return {k: decode_json(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [decode_json(v, where) for v in value]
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


def space_from_record(rec: dict[str, Any]) -> gym.spaces.Box:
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


def rms_from_record(rec: dict[str, Any]) -> Any:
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
    venv.obs_rms = rms_from_record(record["obs_rms"])
    venv.ret_rms = rms_from_record(record["ret_rms"])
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
    atomic_write_bytes(folder / "policy.safetensors", lambda tmp: save_file(weights, tmp))
    if training_state:
        state_names, variable_names = model._get_torch_save_params()
        from stable_baselines3.common.save_util import recursive_getattr

        state = {
            "optimizers": {
                n: recursive_getattr(model, n).state_dict() for n in state_names if n != "policy"
            },
            "variables": {n: recursive_getattr(model, n).detach().cpu() for n in variable_names},
        }
        atomic_write_bytes(folder / TRAINING_STATE, lambda tmp: torch.save(state, tmp))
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

        atomic_write_bytes(folder / "model.zip", save_model)
        names.append("model.zip")
    write_manifest(folder, names)
    return folder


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
