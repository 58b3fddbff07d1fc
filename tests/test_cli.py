"""The scripts' command lines (typed dataclasses parsed by tyro through
:func:`evaluation.cli.parse`): every ``--help`` works and lists the flags the docs use, a bad
value is one line and exit 2, and the flags named on a command line are known."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import train
from evaluation.cli import given_fields

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "100"}

HELP_FLAGS = {
    "train.py": (
        "--algo", "--scenario", "--cost-mode", "--env", "--hyper", "--hyperparams-file",
        "--structure", "--timesteps", "--seed", "--out", "--run-name", "--exp-name",
        "--n-envs", "--vec-env", "--eval-freq", "--eval-seeds", "--test-seeds", "--eval-steps",
        "--baselines", "--checkpoint-freq", "--keep-checkpoints", "--resume",
        "--trusted-resume", "--no-progress-bar", "--no-tensorboard", "--verbose", "--debug",
        "--tune-seeds", "--tune-grid", "--tune-cpus", "--ray-address",
    ),
    "compare": (
        "--out", "--scenario", "--seeds", "--n-seeds", "--seed0", "--schemes", "--agents",
        "--sweep", "--set", "--cost-mode", "--steps", "--reference", "--workers", "--backend",
        "--ray-address", "--no-progress", "--no-plots", "--clairvoyant", "--no-clairvoyant",
        "--mpc",
    ),
    "paper": ("--out", "--fig2-points", "--fig4-points", "--d0-bits", "--coarse", "--no-progress"),
    "bound": (
        "--out", "--seed", "--replicas", "--cycles", "--warmup", "--trace-cycles",
        "--trace-replicas", "--quick", "--no-progress",
    ),
    "csi": (
        "--out", "--scenario", "--seed0", "--n-seeds", "--delays", "--speeds", "--schemes",
        "--statistics", "--agents", "--horizon", "--channel-models",
    ),
    "sequential": (
        "--out", "--scenario", "--seed0", "--n-seeds", "--horizons", "--agents", "--n-steps",
    ),
    "shared-policy": (
        "--out", "--agent", "--ks", "--seed0", "--n-seeds", "--bandwidths", "--sweep-k",
        "--n-steps",
    ),
    "agents.shared": (
        "--out", "--timesteps", "--seed", "--cells", "--torch-threads", "--credit",
        "--served-rule",
    ),
    "agents.convert": ("--n-check", "--drop-pickles"),
}  # fmt: skip


def _help(name: str, capsys: pytest.CaptureFixture[str]) -> str:
    """The ``--help`` text of a script (in process: train.main returns 0, the others exit 0)."""
    import importlib

    import evaluate

    if name == "train.py":
        assert train.main(["--help"]) == 0
        return capsys.readouterr().out
    sub = evaluate.SUBCOMMANDS.get(name)
    module = importlib.import_module(sub.module if sub is not None else name)
    with pytest.raises(SystemExit) as exc:
        module.main(["--help"])
    assert exc.value.code in (0, None)
    return capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(HELP_FLAGS))
def test_help_works_and_lists_the_flags(name: str, capsys, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    text = _help(name, capsys)
    assert "usage:" in text
    missing = [flag for flag in HELP_FLAGS[name] if flag not in text]
    assert not missing, (missing, text)


def test_every_subcommand_is_covered() -> None:
    import evaluate

    assert set(evaluate.SUBCOMMANDS) <= set(HELP_FLAGS)


@pytest.mark.parametrize(
    ("argv", "prog", "needle"),
    [
        (["train.py", "--seed", "abc"], "train.py", "--seed"),
        (["train.py", "--no-such-flag"], "train.py", "--no-such-flag"),
        (["evaluate.py", "compare", "--n-seeds", "abc"], "evaluate.py compare", "--n-seeds"),
        (["evaluate.py", "compare", "--seeds", "1", "--n-seeds", "2"], "evaluate.py compare",
         "--n-seeds"),
        (["evaluate.py", "csi", "--out", "x", "--n-seeds", "abc"], "evaluate.py csi",
         "--n-seeds"),
        (["evaluate.py", "bound", "--seed", "1"], "evaluate.py bound", "--out"),
    ],
)  # fmt: skip
def test_a_bad_value_is_one_line_and_exit_2(argv, prog, needle, tmp_path) -> None:
    res = subprocess.run(
        [sys.executable, *argv], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"{prog}: error: ") and lines[0].endswith("(see --help)")
    assert needle in lines[0] and "╭" not in lines[0] and "│" not in lines[0]
    assert res.stdout == ""


def test_explicit_flags_know_every_form() -> None:
    argv = ["--seed=3", "--no-progress-bar", "--env", "a=1", "--tune-seeds", "0", "1", "--algo"]
    assert train.explicit_flags(argv) == {"seed", "progress_bar", "env", "tune_seeds", "algo"}
    assert train.explicit_flags(["--timesteps", "5"]) == {"timesteps"}
    # A flag given at its default value is still given (the --resume checks need it).
    assert "seed" in train.explicit_flags(["--seed", "0"])


def test_renamed_fields_are_found_by_their_flag() -> None:
    from evaluation.compare import CliArgs

    given = given_fields(CliArgs, ["--set", "rho=0.1", "--scenario", "a", "b", "--no-plots"])
    assert given == {"overrides", "scenario", "plots"}


def test_train_args_parse_like_before() -> None:
    args = train.parse_args(
        ["--eval-seeds", "7", "8", "--tune-grid", "gamma=0,0.5", "lr=1,2", "--hyper", "a=1",
         "--hyper", "b=2", "--no-tensorboard", "--test-seeds", "9"]
    )  # fmt: skip
    assert args.eval_seeds == (7, 8) and args.test_seeds == (9,)
    assert args.tune_grid == ("gamma=0,0.5", "lr=1,2") and args.hyper == ("a=1", "b=2")
    assert args.tensorboard is False and args.progress_bar is True
    assert train.parse_args([]) == train.Args()
