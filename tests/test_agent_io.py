"""The saved-agent format: loads without unpickling, refuses mixed or incomplete folders,
never runs code planted in an agent folder (load_agent, evaluate.py compare, train.py)."""

from __future__ import annotations

import base64
import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import agents.storage as storage
import sc3env.files as files
from agents import load_agent, make_model, make_vec_env, save_agent
from agents.loading import load_training_state, read_agent_record
from agents.storage import AgentFormatError, save_agent_atomic, write_manifest

ROOT = Path(__file__).resolve().parents[1]
EK = {"scenario": "default"}
NORM = {"norm_obs": True, "norm_reward": True}


class _Plant:
    """Unpickling this creates ``path``: the stand-in for code an attacker runs."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple:
        return (open, (self.path, "w"))


def crafted_pickle(marker: Path) -> bytes:
    return pickle.dumps(_Plant(marker))


def crafted_model_zip(path: Path, marker: Path) -> None:
    """An SB3-looking model.zip whose cloudpickled ``data`` entry creates ``marker``."""
    payload = base64.b64encode(crafted_pickle(marker)).decode()
    data = {"policy_class": {":type:": "<class 'type'>", ":serialized:": payload}}
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data", json.dumps(data))
        zf.writestr("_stable_baselines3_version", "2.9.2")


def _trained(algo: str = "ppo", steps: int = 32, seed: int = 0) -> tuple:
    hyper = {
        "ppo": {"n_steps": 16, "batch_size": 16, "n_epochs": 1},
        "sac": {"learning_starts": 8, "buffer_size": 64, "batch_size": 8},
    }[algo]
    hyper["policy_kwargs"] = {"net_arch": [16], "activation_fn": "relu"}
    venv = make_vec_env(EK, n_envs=1, seed=seed, normalize=NORM)
    model = make_model(algo, venv, hyper, seed=seed)
    model.learn(steps)
    config = {
        "algo": algo,
        "env_kwargs": EK,
        "hyperparams": {**hyper, "normalize": NORM},
        "run_name": "t",
        "seed": seed,
    }
    return model, venv, config


def _obs(n: int = 64) -> np.ndarray:
    return np.random.default_rng(1).uniform(-2, 2, (n, 36)).astype(np.float32)


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    model, venv, config = _trained()
    folder = save_agent(tmp_path_factory.mktemp("agent") / "a", model, config, venv)
    # What the in-memory model does on normalized observations: the reference.
    normed = np.clip(
        (_obs() - venv.obs_rms.mean) / np.sqrt(venv.obs_rms.var + venv.epsilon), -10, 10
    )
    expected, _ = model.predict(normed.astype(np.float32), deterministic=True)
    return folder, expected


def _copy(folder: Path, dest: Path) -> Path:
    import shutil

    return Path(shutil.copytree(folder, dest))


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_safe_load_predicts_like_the_model_and_the_trusted_path(algo: str, tmp_path: Path) -> None:
    model, venv, config = _trained(algo)
    folder = save_agent(tmp_path / algo, model, config, venv)
    safe = load_agent(folder)
    trusted = load_agent(folder, trusted=True)
    a_safe, _ = safe.predict(_obs(), deterministic=True)
    a_trusted, _ = trusted.predict(_obs(), deterministic=True)
    np.testing.assert_array_equal(a_safe, a_trusted)
    for key, value in model.policy.state_dict().items():
        assert torch.equal(safe.model.policy.state_dict()[key], value), key
    np.testing.assert_array_equal(safe.obs_rms.mean, venv.obs_rms.mean)
    np.testing.assert_array_equal(safe.obs_rms.var, venv.obs_rms.var)
    assert safe.model.policy_kwargs["activation_fn"] is torch.nn.ReLU
    # The optimizer states come back too (for --resume), with weights_only loading.
    from stable_baselines3.common.save_util import recursive_getattr

    load_training_state(safe.model, folder)
    names = [n for n in model._get_torch_save_params()[0] if n != "policy"]
    assert names
    for name in names:
        opt = recursive_getattr(safe.model, name).state_dict()["state"]
        ref = recursive_getattr(model, name).state_dict()["state"]
        assert opt.keys() == ref.keys() and len(ref) > 0, name
        for i in ref:
            torch.testing.assert_close(opt[i]["exp_avg"], ref[i]["exp_avg"], rtol=0, atol=0)
    for name in model._get_torch_save_params()[1]:  # SAC's log_ent_coef
        assert torch.equal(recursive_getattr(safe.model, name), recursive_getattr(model, name))


def test_default_load_unpickles_nothing(saved, tmp_path: Path, monkeypatch) -> None:
    folder, expected = saved
    calls: list[str] = []
    real_load, real_unpickler = pickle.load, pickle.Unpickler

    def spy_load(*a, **k):
        calls.append("pickle.load")
        return real_load(*a, **k)

    class SpyUnpickler(real_unpickler):
        def __init__(self, *a, **k):
            calls.append("Unpickler")
            super().__init__(*a, **k)

    monkeypatch.setattr(pickle, "load", spy_load)
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: calls.append("loads"))
    monkeypatch.setattr(pickle, "Unpickler", SpyUnpickler)
    monkeypatch.setattr(torch, "load", lambda *a, **k: calls.append("torch.load"))
    agent = load_agent(folder)
    actions, _ = agent.predict(_obs(), deterministic=True)
    np.testing.assert_allclose(actions, expected, atol=1e-6)
    assert calls == []


def test_planted_pickles_never_run_on_load(saved, tmp_path: Path) -> None:
    folder = _copy(saved[0], tmp_path / "a")
    marker = tmp_path / "PWNED"
    for name in ("vecnormalize.pkl", "replay_buffer.pkl"):
        (folder / name).write_bytes(crafted_pickle(marker))
    load_agent(folder).predict(_obs(4))
    assert not marker.exists()
    # The trap is real: the trusted (pickle) path runs it.
    with pytest.raises(AgentFormatError, match="not a VecNormalize"):
        load_agent(folder, trusted=True)
    assert marker.exists()


def test_planted_model_zip_never_runs(saved, tmp_path: Path) -> None:
    folder = _copy(saved[0], tmp_path / "a")
    marker = tmp_path / "PWNED"
    crafted_model_zip(folder / "model.zip", marker)
    load_agent(folder).predict(_obs(4))
    assert not marker.exists()
    # trusted=True checks the manifest first: the swapped model.zip is refused unread.
    with pytest.raises(AgentFormatError, match=r"model\.zip: does not match"):
        load_agent(folder, trusted=True)
    assert not marker.exists()
    # The crafted file is a working trap (SB3's loader runs it).
    from stable_baselines3 import PPO

    with pytest.raises(Exception):  # noqa: B017  (whatever SB3 raises after the payload)
        PPO.load(folder / "model.zip")
    assert marker.exists()


def test_planted_training_state_is_refused(saved, tmp_path: Path) -> None:
    folder = _copy(saved[0], tmp_path / "a")
    marker = tmp_path / "PWNED"
    torch.save({"optimizers": _Plant(marker)}, folder / "training_state.pt")
    # Even with a manifest that matches (the attacker rewrote it), weights_only refuses it.
    write_manifest(folder, ["config.json", "agent.json", "policy.safetensors", "training_state.pt"])
    record = read_agent_record(folder, resume=True)
    agent = load_agent(folder)
    with pytest.raises(AgentFormatError, match=r"training_state\.pt: refused"):
        load_training_state(agent.model, folder)
    assert not marker.exists() and record["format"] == storage.AGENT_FORMAT


def test_missing_normalization_statistics_raise_naming_the_file(saved, tmp_path: Path) -> None:
    folder = _copy(saved[0], tmp_path / "a")
    record = json.loads((folder / "agent.json").read_text())
    record["normalization"] = None
    (folder / "agent.json").write_text(json.dumps(record))
    write_manifest(folder, ["config.json", "agent.json", "policy.safetensors"])
    with pytest.raises(AgentFormatError, match=r"agent\.json: no observation statistics"):
        load_agent(folder)
    # The old layout: model.zip without vecnormalize.pkl, config says normalized.
    old = tmp_path / "old"
    old.mkdir()
    for name in ("model.zip", "config.json"):
        (old / name).write_bytes((saved[0] / name).read_bytes())
    with pytest.raises(FileNotFoundError, match=r"vecnormalize\.pkl: missing"):
        load_agent(old, trusted=True)
    # ...and without trusted=True it is refused with a hint, not loaded.
    with pytest.raises(AgentFormatError, match="trusted=True"):
        load_agent(old)


def test_an_interrupted_save_is_never_loaded(saved, tmp_path: Path, monkeypatch) -> None:
    folder = _copy(saved[0], tmp_path / "a")
    model, venv, config = _trained(seed=5, steps=48)
    real = files.atomic_write_bytes

    def dies_at_config(path: Path, write):
        if path.name == "config.json":
            raise KeyboardInterrupt  # the kill, after the new weights were written
        return real(path, write)

    # Text files go through sc3env.files.atomic_write_text, which calls this by its module name.
    monkeypatch.setattr(files, "atomic_write_bytes", dies_at_config)
    with pytest.raises(KeyboardInterrupt):
        save_agent(folder, model, config, venv)
    # The folder now mixes two saves: refused, naming the file that does not match.
    with pytest.raises(AgentFormatError, match=r"does not match manifest\.json"):
        load_agent(folder)
    # The atomic variant leaves the previous agent whole (and no temporary folder).
    best = _copy(saved[0], tmp_path / "best")
    with pytest.raises(KeyboardInterrupt):
        save_agent_atomic(best, model, config, venv)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "best"]
    actions, _ = load_agent(best).predict(_obs(), deterministic=True)
    np.testing.assert_allclose(actions, saved[1], atol=1e-6)
    save_agent_atomic(best, model, config, venv)  # and a complete one replaces it
    assert load_agent(best).model.num_timesteps == model.num_timesteps


def test_compare_never_runs_a_planted_pickle(saved, tmp_path: Path) -> None:
    folder = _copy(saved[0], tmp_path / "agent")
    marker = tmp_path / "PWNED"
    (folder / "vecnormalize.pkl").write_bytes(crafted_pickle(marker))
    out = tmp_path / "out"
    cmd = [
        sys.executable, "evaluate.py", "compare", "--scenario", "default", "--seeds", "5",
        "--steps", "3", "--schemes", "JointOptimal", "--agents", str(folder), "--workers", "1",
        "--no-progress", "--no-plots", "--out", str(out),
    ]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "PPO:" in (out / "results.csv").read_text()
    assert not marker.exists()
