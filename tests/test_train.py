"""train.py end to end: short runs through ``train.main`` (a few hundred steps each)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import train
from agents import load_agent

FAST = [
    "--algo",
    "ppo",
    "--n-envs",
    "2",
    "--hyper",
    "n_steps=64",
    "--hyper",
    "batch_size=64",
    "--hyper",
    "n_epochs=2",
    "--hyper",
    "policy_kwargs.net_arch={pi: [32], vf: [32]}",
    "--eval-seeds",
    "9001",
    "--test-seeds",
    "9002",
    "--eval-steps",
    "20",
    "--baselines",
    "JointOptimal",
    "--no-progress-bar",
    "--no-tensorboard",
    "--verbose",
    "0",
]


def _run(out: Path, name: str, *extra: str) -> Path:
    argv = [*FAST, "--out", str(out), "--run-name", name, *extra]
    assert train.main(argv) == 0
    return out / name


def _fails(out: Path, name: str, *extra: str) -> str:
    """Run train.main expecting a one-line error (exit 2); return the error text."""
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = train.main([*FAST, "--out", str(out), "--run-name", name, *extra])
    lines = [line for line in err.getvalue().splitlines() if line.startswith("train.py: error:")]
    assert rc == 2 and len(lines) == 1, err.getvalue()
    assert "Traceback" not in err.getvalue()
    assert not (out / name).exists()  # a failed run leaves no folder behind
    return lines[0].removeprefix("train.py: error: ")


def _params(folder: Path) -> dict[str, torch.Tensor]:
    return load_agent(folder).model.policy.state_dict()


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # One parent folder: the schemes' costs are cached there across the tests.
    return tmp_path_factory.mktemp("runs")


def test_args_reach_env_and_hyperparameters() -> None:
    args = train.parse_args(["--env", "n_loops=2", "--env", "horizon=50", "--hyper", "gamma=0.5"])
    assert train.parse_pairs(args.env, "env") == {"n_loops": 2, "horizon": 50}
    assert train.parse_pairs(args.hyper, "hyper") == {"gamma": 0.5}
    with pytest.raises(ValueError):
        train.parse_args(["--algo", "dqn"])
    with pytest.raises(ValueError):
        train.parse_args(["--env", "no_equals_sign"])


def test_short_run_saves_reloads_and_predicts_identically(out: Path) -> None:
    run = _run(out, "short", "--timesteps", "256", "--seed", "3", "--vec-env", "dummy")
    for name in (
        "policy.safetensors", "agent.json", "manifest.json", "config.json", "evals.csv",
        "results.json",
    ):  # fmt: skip
        assert (run / name).exists(), name
    assert (run / "learning_curve.png").stat().st_size > 0
    config = json.loads((run / "config.json").read_text())
    assert config["seed"] == 3 and config["num_timesteps"] == 256
    assert config["env_kwargs"] == {"scenario": "default", "cost_mode": "stationary"}
    assert config["hyperparams"]["n_steps"] == 64 and "torch" in config["versions"]
    assert "train.py" in config["command"]
    with open(run / "evals.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(float(r["timesteps"])) for r in rows] == [0, 256]

    # The reloaded agent scores exactly what the in-memory model scored before saving.
    agent = load_agent(run)
    from agents.callbacks import evaluate_policy_cost

    cost = evaluate_policy_cost(lambda env: agent, config["env_kwargs"], [9002], 20).cost
    assert cost == config["results"]["test"]["final_cost"]
    obs = np.random.default_rng(0).uniform(-1, 1, (16, 36)).astype(np.float32)
    a1, _ = agent.predict(obs, deterministic=True)
    a2, _ = load_agent(run).predict(obs, deterministic=True)
    assert a1.shape == (16, 8)
    np.testing.assert_array_equal(a1, a2)


def test_same_seed_same_result(out: Path) -> None:
    # Worker processes (SubprocVecEnv) on CPU: still bitwise reproducible.
    runs = [_run(out, f"same{i}", "--timesteps", "256", "--seed", "5") for i in range(2)]
    p0, p1 = (_params(r) for r in runs)
    assert p0.keys() == p1.keys()
    for key in p0:
        torch.testing.assert_close(p0[key], p1[key], rtol=0, atol=0)
    e0, e1 = ((r / "evals.csv").read_text() for r in runs)
    cost = [[row.split(",")[2] for row in e.splitlines()] for e in (e0, e1)]
    assert cost[0] == cost[1]
    other = _params(_run(out, "other", "--timesteps", "256", "--seed", "6"))
    assert any(not torch.equal(p0[k], other[k]) for k in p0)


def test_train_env_widens_the_training_envs_only(out: Path) -> None:
    """``--train-env``: the training envs take it (the weights are those of training with
    ``--env``: the evaluation never touches the training), the evaluation and the agent's
    recorded env keep the target's; a change of the task or of the spaces is refused."""
    wide = _run(
        out, "wide", "--timesteps", "256", "--seed", "8", "--train-env", "shadowing_std_db=11"
    )
    as_env = _run(
        out, "wide_env", "--timesteps", "256", "--seed", "8", "--env", "shadowing_std_db=11"
    )
    narrow = _run(out, "narrow", "--timesteps", "256", "--seed", "8")
    config, c_env, c_narrow = (
        json.loads((r / "config.json").read_text()) for r in (wide, as_env, narrow)
    )
    assert config["env_kwargs"] == {"scenario": "default", "cost_mode": "stationary"}
    assert config["train_env_kwargs"] == {"shadowing_std_db": 11}
    assert c_narrow["train_env_kwargs"] == {}
    assert load_agent(wide).env_kwargs == config["env_kwargs"]
    p_wide, p_env, p_narrow = (_params(r) for r in (wide, as_env, narrow))
    for key in p_wide:
        torch.testing.assert_close(p_wide[key], p_env[key], rtol=0, atol=0)
    assert any(not torch.equal(p_wide[k], p_narrow[k]) for k in p_wide)
    # Scored on the target env: the schemes' costs are the narrow run's, not the wide env's.
    assert config["baselines_eval"] == c_narrow["baselines_eval"] != c_env["baselines_eval"]
    assert "observation_space" in _fails(out, "b1", "--timesteps", "64", "--train-env", "n_loops=2")
    assert "scenario" in _fails(out, "b2", "--timesteps", "64", "--train-env", "scenario=dense")
    text = _fails(
        out, "b3", "--timesteps", "64", "--structure", "requirement",
        "--train-env", "bandwidth_hz=300e3",
    )  # fmt: skip
    assert "requirement map" in text


def test_resume_continues_the_timestep_count(out: Path) -> None:
    first = _run(
        out, "first", "--timesteps", "256", "--seed", "7", "--vec-env", "dummy",
        "--checkpoint-freq", "128",
    )  # fmt: skip
    ckpts = sorted(p.name for p in (first / "checkpoints").iterdir())
    assert ckpts == ["ckpt_0000000128", "ckpt_0000000256"]
    ckpt = first / "checkpoints" / "ckpt_0000000128"
    norm_before = load_agent(ckpt).obs_rms.count
    resumed = _run(
        out, "resumed", "--timesteps", "512", "--resume", str(ckpt), "--vec-env", "dummy"
    )
    config = json.loads((resumed / "config.json").read_text())
    assert config["num_timesteps"] == 512
    assert config["results"]["timesteps_this_run"] == 384
    assert config["resumed_from"] == str(ckpt) and config["seed"] == 7
    # VecNormalize statistics continue from the checkpoint's.
    assert load_agent(resumed).obs_rms.count == pytest.approx(norm_before + 384 + 2, abs=4)
    with open(resumed / "evals.csv", newline="") as fh:
        steps = [int(float(r["timesteps"])) for r in csv.DictReader(fh)]
    assert steps[0] == 0 and steps[-1] == 512 and 128 in steps


def test_structure_flag_reaches_config_agent_and_resume(out: Path) -> None:
    with pytest.raises(ValueError, match="--structure"):
        train.parse_args(["--structure", "bogus"])
    typo = ("--timesteps", "64", "--hyper", "structure_kwargs={floor: 2}")
    assert "unknown structure_kwargs" in _fails(out, "typo", *typo)
    from agents.callbacks import evaluate_policy_cost
    from agents.structured import RequirementMap

    plain = _run(out, "plain", "--timesteps", "128", "--structure", "none", "--vec-env", "dummy")
    assert load_agent(plain).structure is None
    assert load_agent(plain).model.policy.observation_space.shape == (36,)
    run = _run(
        out, "structured", "--timesteps", "128", "--seed", "4", "--structure", "requirement",
        "--vec-env", "dummy", "--checkpoint-freq", "128",
    )  # fmt: skip
    config = json.loads((run / "config.json").read_text())
    assert config["hyperparams"]["structure"] == "requirement"
    from agents.structured import STRUCTURE_DEFAULTS

    assert config["hyperparams"]["structure_kwargs"] == STRUCTURE_DEFAULTS  # resolved
    agent = load_agent(run)
    assert isinstance(agent.structure, RequirementMap)
    assert agent.model.policy.observation_space.shape == (36 + 9,)
    assert agent.observation_shape == (36,)
    cost = evaluate_policy_cost(lambda env: agent, config["env_kwargs"], [9002], 20).cost
    assert cost == config["results"]["test"]["final_cost"]
    ckpt = run / "checkpoints" / "ckpt_0000000128"
    assert "structure cannot change" in _fails(
        out, "bad", "--timesteps", "256", "--resume", str(ckpt), "--structure", "none"
    )
    resumed = _run(out, "res2", "--timesteps", "256", "--resume", str(ckpt), "--vec-env", "dummy")
    assert load_agent(resumed).structure is not None


def test_resume_keeps_the_runs_scoring_settings() -> None:
    """A resumed run is written beside and scored like the run it continues unless the
    command line names another setting (before, the defaults silently replaced them)."""
    prev = {
        "args": {
            "out": "elsewhere",
            "baselines": ["JointOptimal", "EqualShare"],
            "eval_seeds": [11],
            "test_seeds": [5, 6],
            "eval_steps": 3,
            "eval_freq": 7,
            "checkpoint_freq": 0,
        }
    }
    argv = ["--resume", "somewhere", "--timesteps", "10"]
    new = train.inherit_run_settings(train.parse_args(argv), train.explicit_flags(argv), prev)
    assert str(new.out) == "elsewhere" and tuple(new.baselines) == ("JointOptimal", "EqualShare")
    assert tuple(new.eval_seeds) == (11,) and tuple(new.test_seeds) == (5, 6)
    assert (new.eval_steps, new.eval_freq, new.checkpoint_freq) == (3, 7, 0)
    argv = [*argv, "--test-seeds", "8", "9"]
    new = train.inherit_run_settings(train.parse_args(argv), train.explicit_flags(argv), prev)
    assert tuple(new.test_seeds) == (8, 9) and tuple(new.eval_seeds) == (11,)
    fresh = train.parse_args(["--timesteps", "10"])
    assert train.inherit_run_settings(fresh, set(), {}) is fresh
