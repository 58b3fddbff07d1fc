"""Convert an old pickle-based agent folder (SB3 ``model.zip`` + ``vecnormalize.pkl``) to the
safe format of :func:`agents.storage.save_agent`, and record reference actions.

``python -m agents.convert FOLDER [--n-check 10000] [--drop-pickles]``

Reading the old folder unpickles it (``load_agent(..., trusted=True)``): run this only on a
folder whose source you trust, once; afterwards ``load_agent(FOLDER)`` reads JSON and
safetensors only. The conversion checks that the new files predict exactly what the old
load predicts on ``--n-check`` observations (states visited by the agent on its env plus
random ones), and keeps ``reference_actions.npz`` (observations and the old load's actions)
so that a test can show the new files reproduce them.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import tyro

from agents.loading import TrainedAgent, _trusted_load, load_agent
from agents.storage import save_agent, write_manifest
from sc3env import ENV_ID

REFERENCE_ACTIONS = "reference_actions.npz"


def probe_observations(agent: TrainedAgent, n: int, seed: int = 0) -> np.ndarray:
    """``n`` observations: half visited by the agent on its env (deterministic, several
    seeds), half uniform in the range the visited ones span (widened by a half)."""
    env = gym.make(ENV_ID, **agent.env_kwargs)
    agent = agent.for_env(env)
    visited: list[np.ndarray] = []
    episode = 0
    while len(visited) < n - n // 2:
        obs, _ = env.reset(seed=seed + episode)
        for _ in range(200):
            visited.append(np.asarray(obs, dtype=np.float32))
            action, _ = agent.predict(obs, deterministic=True)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated or len(visited) >= n - n // 2:
                break
        episode += 1
    env.close()
    seen = np.stack(visited)
    lo, hi = seen.min(0), seen.max(0)
    pad = 0.5 * (hi - lo)
    rng = np.random.default_rng(seed)
    rand = rng.uniform(lo - pad, hi + pad, (n // 2, seen.shape[1])).astype(np.float32)
    return np.concatenate([seen, rand])


def convert(folder: str | Path, *, n_check: int = 10_000, n_keep: int = 512) -> dict:
    """Write the safe files into ``folder`` (its ``model.zip`` is kept, unchanged, for
    ``trusted=True``), check them against the old load, keep ``reference_actions.npz``."""
    folder = Path(folder)
    config = json.loads((folder / "config.json").read_text())
    old = _trusted_load(folder, config)  # the reference: the pickle-based load
    norm_src = None
    if (folder / "vecnormalize.pkl").exists():
        import pickle

        with open(folder / "vecnormalize.pkl", "rb") as fh:
            norm_src = pickle.load(fh)
    save_agent(folder, old.model, config, norm_src, sb3_zip=False, training_state=False)
    names = ["config.json", "agent.json", "policy.safetensors", "model.zip"]
    write_manifest(folder, names)

    new = load_agent(folder)
    obs = probe_observations(old, n_check)
    a_old, _ = old.predict(obs, deterministic=True)
    a_new, _ = new.predict(obs, deterministic=True)
    max_diff = float(np.max(np.abs(a_old - a_new)))
    identical = bool(np.array_equal(a_old, a_new))
    if not identical:
        raise RuntimeError(f"{folder}: converted agent differs (max |diff| {max_diff})")
    keep = np.linspace(0, len(obs) - 1, n_keep).round().astype(int)
    with open(folder / REFERENCE_ACTIONS, "wb") as fh:
        np.savez(fh, observations=obs[keep], actions=a_old[keep])
    return {
        "folder": str(folder),
        "checked": len(obs),
        "identical": identical,
        "max_diff": max_diff,
    }


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``python -m agents.convert`` (parsed by tyro, one flag per field,
    its docstring the help)."""

    folders: tyro.conf.Positional[tuple[Path, ...]]
    """agent folders to convert"""
    n_check: int = 10_000
    """observations on which the converted agent must act identically"""
    drop_pickles: bool = False
    """remove vecnormalize.pkl afterwards"""


def main(argv: list[str] | None = None) -> int:
    ns = tyro.cli(
        CliArgs,
        args=None if argv is None else list(argv),
        prog="python -m agents.convert",
        description=(__doc__ or "").split("\n\n")[0],
    )
    if not ns.folders:
        print("python -m agents.convert: error: give at least one agent folder", file=sys.stderr)
        return 2
    for folder in ns.folders:
        print(json.dumps(convert(folder, n_check=ns.n_check)), flush=True)
        if ns.drop_pickles and (folder / "vecnormalize.pkl").exists():
            (folder / "vecnormalize.pkl").unlink()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
