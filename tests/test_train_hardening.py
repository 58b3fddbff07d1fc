"""train.py hardening (issue 17): the README's command on a fresh install, argument and
configuration errors (one line, exit 2, no run folder), the content-keyed scheme cache,
Ctrl-C, --resume without unpickling, --run-name containment, TensorBoard units."""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import signal
import subprocess
import sys
import time
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest

import train
from agents import load_agent
from agents.callbacks import relative_gap, scheme_cache_key, scheme_costs

ROOT = Path(__file__).resolve().parents[1]
FAST = [
    "--algo", "ppo", "--n-envs", "2", "--hyper", "n_steps=64", "--hyper", "batch_size=64",
    "--hyper", "n_epochs=2", "--hyper", "policy_kwargs.net_arch={pi: [32], vf: [32]}",
    "--eval-seeds", "9001", "--test-seeds", "9002", "--eval-steps", "20",
    "--baselines", "JointOptimal", "--no-progress-bar", "--no-tensorboard", "--verbose", "0",
]  # fmt: skip


def _strict_json(text: str) -> object:
    def refuse(name: str) -> None:
        raise AssertionError(f"non-JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def _main(*argv: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = train.main(list(argv))
    return rc, err.getvalue()


def _error(out: Path, *argv: str, name: str = "r") -> str:
    """A one-line error, exit 2, no traceback, no run folder left; the error text."""
    rc, err = _main(*FAST, "--out", str(out), "--run-name", name, *argv)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("train.py: error: "), err
    assert not (out / name).exists()
    return lines[0].removeprefix("train.py: error: ")


# -- item 0: the README's command on a fresh install --------------------------------------
def test_the_default_path_dependencies_are_declared_and_pinned() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {
        d.split(">")[0].split("=")[0].split("[")[0].strip().lower() for d in project["dependencies"]
    }
    pins = {
        line.split("==")[0].strip().lower()
        for line in (ROOT / "constraints.txt").read_text().splitlines()
        if "==" in line
    }
    # SB3's progress bar (train.py's default) needs tqdm and rich; agents load via safetensors.
    for dep in ("tqdm", "rich", "safetensors", "stable-baselines3"):
        assert dep in names, dep
        assert dep.replace("-", "_") in pins or dep in pins, dep


def test_readme_training_command_runs_with_its_defaults(tmp_path: Path) -> None:
    # The README's command (progress bar, TensorBoard, 8 worker envs, every scheme), with a
    # tiny budget and short evaluation episodes.
    cmd = [
        sys.executable, str(ROOT / "train.py"), "--algo", "ppo", "--scenario", "default",
        "--timesteps", "256", "--seed", "0", "--out", "runs", "--eval-steps", "4",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    (run,) = (tmp_path / "runs").glob("MultiLoop-v0__ppo_default_stationary__0__*")
    results = _strict_json((run / "results.json").read_text())
    assert results["status"] == "complete"
    assert set(results["test"]["schemes"]) == {
        "JointOptimal",
        "PerLoopOptimal",
        "SumRate",
        "Static5G",
    }
    assert np.isfinite(results["test"]["final_gap"])
    agent = load_agent(run)
    assert agent.model.num_timesteps == 2048  # one rollout of 8 envs x 256 steps
    # TensorBoard: the env's reward unit, labelled, and consistent with the excess cost.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = (run / "tb").rglob("events.out.tfevents.*")
    acc = EventAccumulator(str(events.parent))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"eval/env_reward_per_cycle", "rollout/env_reward_per_cycle"} <= tags
    assert "eval/mean_reward" not in tags
    reward = acc.Scalars("eval/env_reward_per_cycle")[-1].value
    summed = acc.Scalars("eval/summed_excess_cost")[-1].value
    k = 4  # the default cell's loops
    assert reward == pytest.approx(-summed / k, rel=1e-5)
    assert acc.Scalars("rollout/env_reward_per_cycle")[-1].value < 0


# -- item 1: the scheme-cost cache is keyed by content --------------------------------------
def test_scheme_cache_follows_the_scenario_file_content(tmp_path: Path) -> None:
    scenario = tmp_path / "cell.toml"
    scenario.write_text('preset = "default"\nbandwidth_hz = 200000.0\n')
    ek = {"scenario": str(scenario), "cost_mode": "stationary"}
    cache = tmp_path / "cache"
    wide = scheme_costs(["JointOptimal"], ek, [9001], 5, cache)["JointOptimal"]
    scenario.write_text('preset = "default"\nbandwidth_hz = 100000.0\n')  # same path, new cell
    narrow = scheme_costs(["JointOptimal"], ek, [9001], 5, cache)["JointOptimal"]
    fresh = scheme_costs(["JointOptimal"], ek, [9001], 5, None)["JointOptimal"]
    assert narrow == fresh and narrow > 1.5 * wide
    assert len(list(cache.glob("JointOptimal-*.json"))) == 2
    # The key holds everything that sets the cost: the resolved cell, seeds, steps, code.
    key = json.loads(scheme_cache_key("JointOptimal", ek, [9001], 5))
    assert key["scenario"]["bandwidth_hz"] == 100000.0 and key["seeds"] == [9001]
    assert key["steps"] == 5 and len(key["code"]) == 64


def test_corrupt_or_zero_cache_entries_are_recomputed(tmp_path: Path) -> None:
    ek = {"scenario": "default", "cost_mode": "stationary"}
    cache = tmp_path / "cache"
    true = scheme_costs(["JointOptimal"], ek, [9001], 5, cache)["JointOptimal"]
    (path,) = cache.glob("*.json")
    key = json.loads(path.read_text())["key"]
    for text in ("{not json", json.dumps({"key": key, "cost": 0.0}), json.dumps({"cost": 1})):
        path.write_text(text)
        with pytest.warns(UserWarning, match="recomputing"):
            again = scheme_costs(["JointOptimal"], ek, [9001], 5, cache)["JointOptimal"]
        assert again == true
    with pytest.raises(ValueError, match="positive reference"):
        relative_gap(1.0, 0.0)
    assert relative_gap(3.0, 2.0) == 0.5


# -- items 2, 4 and the error format ------------------------------------------------------
def test_bad_arguments_are_rejected_up_front(tmp_path: Path) -> None:
    assert "--keep-checkpoints must be >= 1" in _error(tmp_path, "--keep-checkpoints", "0")
    assert "--keep-checkpoints" in _error(tmp_path, "--keep-checkpoints", "-3")
    assert "--test-seeds must name at least one seed" in _error(tmp_path, "--test-seeds")
    assert "--eval-steps must be >= 0" in _error(tmp_path, "--eval-steps", "-5")
    assert "unknown scheme" in _error(tmp_path, "--baselines", "JointOptimal", "Nope")
    assert list(tmp_path.iterdir()) == []


def test_run_name_cannot_leave_out(tmp_path: Path) -> None:
    out = tmp_path / "a" / "b"
    for name in ("../../x", "..", "/tmp/x", "a/b"):
        rc, err = _main(*FAST, "--out", str(out), "--run-name", name, "--timesteps", "64")
        assert rc == 2 and "--run-name must be a single folder name" in err
    assert not (tmp_path / "x").exists() and list(tmp_path.rglob("*")) == []


def test_config_errors_name_the_field_and_file(tmp_path: Path) -> None:
    text = _error(tmp_path, "--env", "bandwidth_hz=-1", "--timesteps", "64")
    assert "bandwidth_hz" in text
    bad = tmp_path / "bad.toml"
    bad.write_text('preset = "default"\nbandwidth_hz = -5.0\n')
    text = _error(tmp_path, "--scenario", str(bad), "--timesteps", "64")
    assert str(bad) in text and "bandwidth_hz" in text
    # --debug: the traceback, for a developer.
    with pytest.raises(ValueError, match="bandwidth_hz"):
        train.main([*FAST, "--out", str(tmp_path), "--env", "bandwidth_hz=-1", "--debug"])


def test_structure_that_cannot_handle_the_setup_fails_before_scoring(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import agents.callbacks

    scored: list[object] = []
    monkeypatch.setattr(agents.callbacks, "scheme_costs", lambda *a, **k: scored.append(a))
    text = _error(
        tmp_path, "--env", "cpu_mode=shared", "--structure", "requirement", "--timesteps", "64"
    )
    assert "use --structure none" in text and "cpu_shared=True" in text
    assert scored == []


@pytest.fixture(scope="module")
def first_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short run with a checkpoint at 128 steps (copied by the tests that change it)."""
    out = tmp_path_factory.mktemp("first")
    rc, err = _main(
        *FAST, "--out", str(out), "--run-name", "a", "--timesteps", "128",
        "--checkpoint-freq", "128", "--vec-env", "dummy",
    )  # fmt: skip
    assert rc == 0, err
    return out / "a" / "checkpoints" / "ckpt_0000000128"


def _checkpoint_copy(first_run: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(first_run, tmp_path / "ckpt"))


def test_resume_refuses_flags_it_would_ignore(first_run: Path, tmp_path: Path) -> None:
    ckpt = first_run
    base = ("--timesteps", "256", "--resume", str(ckpt))
    assert "--algo 'sac' would be ignored" in _error(tmp_path, *base, "--algo", "sac")
    assert "--scenario" in _error(tmp_path, *base, "--scenario", "dense")
    assert "--env n_loops" in _error(tmp_path, *base, "--env", "n_loops=2")
    # The checkpoint's own values are fine to repeat.
    rc, err = _main(*FAST, "--out", str(tmp_path), "--run-name", "b", *base, "--algo", "ppo")
    assert rc == 0, err


# -- security: --resume unpickles nothing ----------------------------------------------------
class _Plant:
    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple:
        return (open, (self.path, "w"))


def test_resume_never_runs_a_planted_pickle(first_run: Path, tmp_path: Path) -> None:
    ckpt = _checkpoint_copy(first_run, tmp_path)
    marker = tmp_path / "PWNED"
    for name in ("vecnormalize.pkl", "replay_buffer.pkl"):
        (ckpt / name).write_bytes(pickle.dumps(_Plant(marker)))
    argv = (*FAST, "--out", str(tmp_path), "--timesteps", "256", "--resume", str(ckpt))
    rc, err = _main(*argv, "--run-name", "b", "--vec-env", "dummy")
    assert rc == 0, err
    assert not marker.exists()
    assert load_agent(tmp_path / "b").model.num_timesteps == 256
    # An old pickle-based checkpoint (no manifest) is refused unless trusted explicitly.
    for name in ("manifest.json", "agent.json", "policy.safetensors", "vecnormalize.pkl"):
        (ckpt / name).unlink()
    text = _error(tmp_path, "--timesteps", "256", "--resume", str(ckpt), name="c")
    assert "--trusted-resume" in text and not marker.exists()
    rc, err = _main(*argv, "--run-name", "d", "--vec-env", "dummy", "--trusted-resume")
    assert rc == 0, err


# -- item 6: Ctrl-C -----------------------------------------------------------------------
def test_ctrl_c_to_the_process_group_exits_cleanly_and_keeps_the_model(tmp_path: Path) -> None:
    argv = [
        a for a in FAST if a != "--verbose" and a != "0"
    ]  # verbose 1: the first eval line says training has started
    cmd = [
        sys.executable, str(ROOT / "train.py"), *argv, "--verbose", "1", "--timesteps",
        "10000000", "--eval-freq", "0", "--checkpoint-freq", "0", "--out", str(tmp_path),
        "--run-name", "r", "--vec-env", "subproc",
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("[eval] t=0"):
            break
    time.sleep(2.0)  # inside learn(), workers stepping
    os.killpg(proc.pid, signal.SIGINT)  # like Ctrl-C in a terminal: every process
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    for bad in ("Traceback", "EOFError", "BrokenPipeError"):
        assert bad not in err, err
    with pytest.raises(ProcessLookupError):  # no worker left behind
        for _ in range(50):
            os.killpg(proc.pid, 0)
            time.sleep(0.1)
    run = tmp_path / "r"
    config = json.loads((run / "config.json").read_text())
    assert config["status"] == "interrupted" and config["interrupted_in"] == "training"
    assert _strict_json((run / "results.json").read_text())["status"] == "interrupted"
    (ckpt,) = (run / "checkpoints").iterdir()
    assert json.loads((ckpt / "config.json").read_text())["status"] == "interrupted"
    agent = load_agent(run)
    assert agent.model.num_timesteps == load_agent(ckpt).model.num_timesteps > 0


def test_ctrl_c_in_the_test_phase_keeps_a_labelled_final_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import agents.callbacks

    real = agents.callbacks.evaluate_policy_cost

    def interrupted_on_test_seeds(make_policy, env_kwargs, seeds, n_steps):
        if list(seeds) == [9002]:
            raise KeyboardInterrupt
        return real(make_policy, env_kwargs, seeds, n_steps)

    monkeypatch.setattr(agents.callbacks, "evaluate_policy_cost", interrupted_on_test_seeds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc, err = _main(
            *FAST, "--out", str(tmp_path), "--run-name", "r", "--timesteps", "128",
            "--vec-env", "dummy",
        )  # fmt: skip
    assert rc == 130 and "interrupted (test phase)" in err
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    assert config["status"] == "interrupted" and config["interrupted_in"] == "test phase"
    assert load_agent(tmp_path / "r").model.num_timesteps == 128


def test_results_json_never_holds_nan() -> None:
    text = train._json({"gap": float("nan"), "x": [1.0, float("inf")], "ok": 2.5})
    assert _strict_json(text) == {"gap": None, "x": [1.0, None], "ok": 2.5}
