"""Ray for real: a head node on 127.0.0.1 started by this module (``ray start --head``),
``evaluate.py compare --backend ray --ray-address`` against it, a worker killed mid-run, and
``train.py --tune-seeds`` trials on it (``docs/ray.md``).

The node is this module's own: its own ports, temp dir and authentication token; teardown
stops its process group only (never ``ray stop``, which would stop every Ray of the user).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")  # in the dev extra: `make test` installs it

import evaluate  # noqa: E402
from evaluation import backends, compare  # noqa: E402
from evaluation.compare import TIMING_COLUMNS, Args, Sweep  # noqa: E402
from evaluation.ray_cluster import pack_folder, unpack_folder  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCHEMES = ("JointOptimal", "Static5G")  # Static5G runs with other env options: same traces
SEEDS = (0, 1)
SWEEP = "bandwidth_hz=1e5,2e5"
STEPS = 5


@dataclass(frozen=True)
class Head:
    address: str
    env: dict[str, str]
    """What a client of this node needs in its environment (the token's path)."""
    temp_dir: Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def head() -> Iterator[Head]:
    # A short path: Ray's Unix sockets live under it (108-byte limit).
    temp_dir = Path(tempfile.mkdtemp(prefix="sc3ray", dir="/tmp"))
    token = temp_dir / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = {"RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0"}
    port = _free_port()
    cmd = [
        str(Path(sys.executable).with_name("ray")),
        "start",
        "--head",
        "--block",
        "--node-ip-address=127.0.0.1",
        f"--port={port}",
        f"--ray-client-server-port={_free_port()}",
        f"--dashboard-port={_free_port()}",
        f"--dashboard-agent-listen-port={_free_port()}",
        "--num-cpus=2",
        "--include-dashboard=false",
        "--object-store-memory=200000000",
        f"--temp-dir={temp_dir}",
        "--disable-usage-stats",
    ]
    log = (temp_dir / "head.log").open("w")
    # Its own session: teardown signals this node's processes and nobody else's.
    proc = subprocess.Popen(
        cmd,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, **env},
        start_new_session=True,
    )
    address = f"127.0.0.1:{port}"
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # this process is a client too (the kill and tune tests)
    try:
        deadline = time.monotonic() + 90
        while "Ray runtime started" not in (temp_dir / "head.log").read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ray start failed:\n{(temp_dir / 'head.log').read_text()}")
            time.sleep(0.25)
        yield Head(address=address, env=env, temp_dir=temp_dir)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        _stop(proc)
        log.close()
        shutil.rmtree(temp_dir, ignore_errors=True)


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to ``ray start --block`` (it stops the node's processes), then SIGKILL to
    whatever of its process group is left."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=40)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    if proc.poll() is None:
        proc.wait(timeout=10)


def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "evaluate.py"), *argv],
        cwd=ROOT,
        env=dict(os.environ),
        capture_output=True,
        text=True,
        timeout=240,
    )


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _key(row: dict) -> tuple:
    return (row["policy"], str(row["seed"]), str(row["value"]))


def _args(out: Path, **kw) -> Args:
    base = {
        "out": out,
        "seeds": SEEDS,
        "schemes": SCHEMES,
        "sweep": Sweep.parse(SWEEP),
        "steps": STEPS,
        "workers": 1,
        "progress": False,
        "plots": False,
    }
    return Args(**(base | kw))


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same comparison on the local backend, in-process: the reference table."""
    out = tmp_path_factory.mktemp("local")
    compare.run(_args(out))
    return out


def test_ray_cli_table_is_bitwise_the_local_one(head: Head, tmp_path: Path) -> None:
    common = [
        "compare", "--schemes", *SCHEMES, "--seeds", *map(str, SEEDS), "--sweep", SWEEP,
        "--steps", str(STEPS), "--no-progress", "--no-plots",
    ]  # fmt: skip
    out, local = tmp_path / "ray", tmp_path / "local"
    res = _cli(*common, "--backend", "ray", "--ray-address", head.address, "--out", str(out))
    assert res.returncode == 0, res.stderr[-3000:]
    res = _cli(*common, "--workers", "1", "--out", str(local))
    assert res.returncode == 0, res.stderr[-3000:]
    ray_rows, local_rows = _rows(out / "results.csv"), _rows(local / "results.csv")
    assert len(ray_rows) == len(SCHEMES) * len(SEEDS) * 2
    assert ray_rows == local_rows  # every non-timing column, as written (bitwise floats)
    assert float(ray_rows[0]["summed_excess_cost"]) > 0
    a, b = np.load(out / "per_cycle.npz"), np.load(local / "per_cycle.npz")
    for name in ("summed_excess_cost", "summed_lqr_cost", "config_sha256"):
        np.testing.assert_array_equal(a[name], b[name])
    config = json.loads((out / "config.json").read_text())
    assert config["runtime"]["backend"] == "ray"
    assert config["runtime"]["ray_address"] == head.address
    assert config["runs_finished"] == config["runs_planned"] == len(ray_rows)
    assert not config["partial"]
    assert not re.search(r"\bnan\b", (out / "summary.md").read_text(), re.IGNORECASE)

    # A wrong address is one line and exit 2 (at once, not after Ray's minutes of
    # retries), before any file is written.
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = evaluate.main(
            [
                *common,
                "--backend",
                "ray",
                "--ray-address",
                "127.0.0.1:1",
                "--out",
                str(tmp_path / "x"),
            ]
        )
    lines = err.getvalue().splitlines()
    assert rc == 2 and len(lines) == 1, err.getvalue()
    assert lines[0].startswith("evaluate.py compare: error: --ray-address 127.0.0.1:1: no Ray head")
    assert not (tmp_path / "x" / "results.csv").exists()


def _flaky(marks: Path, kill: frozenset[int], always: bool = False):
    """``backends._ray_run_job``, but the jobs in ``kill`` SIGKILL their own worker on their
    first attempt (every attempt with ``always``). Each attempt leaves a file in ``marks``.
    A nested function: Ray ships it by value to the workers."""
    real = backends._ray_run_job

    def run(job, agent_files=None):
        attempt = sum(1 for _ in marks.glob(f"{job.index}.*"))
        (marks / f"{job.index}.{attempt}.{os.getpid()}").touch()
        if job.index in kill and (always or attempt == 0):
            os.kill(os.getpid(), signal.SIGKILL)
        return real(job, agent_files)

    return run


def test_killed_worker_is_retried_and_counted_once(
    head: Head, local: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    marks = tmp_path / "marks"
    marks.mkdir()
    kill = frozenset({1, 6})  # a Static5G job at the first value, a JointOptimal one at the second
    monkeypatch.setattr(backends, "_ray_run_job", _flaky(marks, kill))
    outcome = compare.run(_args(tmp_path / "out", backend="ray", ray_address=head.address))
    assert not ray.is_initialized()  # the connection is closed after the run
    attempts = Counter(int(p.name.split(".")[0]) for p in marks.iterdir())
    n = len(SCHEMES) * len(SEEDS) * 2
    assert attempts == {i: 2 if i in kill else 1 for i in range(n)}  # the kills did happen
    config = outcome.config
    assert config["runs_finished"] == config["runs_planned"] == n and not config["partial"]
    keys = Counter(_key(r) for r in outcome.rows)
    assert len(keys) == n and set(keys.values()) == {1}  # nothing lost, nothing twice
    assert _rows(tmp_path / "out" / "results.csv") == _rows(local / "results.csv")

    # A job whose worker dies on every attempt fails the run after Ray's retries.
    monkeypatch.setattr(backends, "RAY_MAX_RETRIES", 1)
    monkeypatch.setattr(backends, "_ray_run_job", _flaky(marks, frozenset({0}), always=True))
    shutil.rmtree(marks)
    marks.mkdir()
    one = {"schemes": ("JointOptimal",), "seeds": (0,), "sweep": None}
    with pytest.raises(RuntimeError, match=r"job failed: JointOptimal .* seed 0"):
        compare.run(_args(tmp_path / "fail", backend="ray", ray_address=head.address, **one))
    assert sum(1 for p in marks.glob("0.*")) == 2  # the first try and one retry
    assert not (tmp_path / "fail" / "results.csv").exists()


def test_folders_travel_as_bytes(tmp_path: Path) -> None:
    src = tmp_path / "src"
    (src / "sub").mkdir(parents=True)
    (src / "a.json").write_text('{"a": 1}')
    (src / "sub" / "w.bin").write_bytes(bytes(range(256)))
    top = pack_folder(src, top_level_only=True)
    assert pack_folder(src, top_level_only=True) == top  # deterministic
    dest = unpack_folder(pack_folder(src), tmp_path / "dest")
    assert (dest / "a.json").read_text() == '{"a": 1}'
    assert (dest / "sub" / "w.bin").read_bytes() == bytes(range(256))
    only = unpack_folder(top, tmp_path / "top")
    assert sorted(p.name for p in only.iterdir()) == ["a.json"]


TRAIN_FAST = [
    "--algo", "ppo", "--n-envs", "1", "--vec-env", "dummy",
    "--hyper", "n_steps=64", "--hyper", "batch_size=64", "--hyper", "n_epochs=1",
    "--hyper", "policy_kwargs.net_arch={pi: [16], vf: [16]}",
    "--eval-seeds", "9001", "--test-seeds", "9002", "--eval-steps", "10",
    "--eval-freq", "1024", "--checkpoint-freq", "1024", "--baselines", "JointOptimal",
    "--no-tensorboard", "--verbose", "0",
]  # fmt: skip


def _train_fails(*argv: str) -> str:
    import train

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = train.main(list(argv))
    lines = err.getvalue().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("train.py: error: "), lines
    return lines[0]


def test_tune_plans_the_grid_and_refuses_bad_flags(tmp_path: Path) -> None:
    from evaluation.tune import parse_grid, plan_trials

    grid = parse_grid(["learning_rate=1e-4,3e-4", "gamma=0,0.5"])
    trials = plan_trials(["--algo", "ppo"], [0, 1], grid)
    assert len(trials) == 8 and len({t.name for t in trials}) == 8
    assert trials[0].name == "t00_seed0_learning_rate=1e-4_gamma=0"
    assert trials[3].seed == 1 and dict(trials[3].hyper) == {
        "learning_rate": "1e-4",
        "gamma": "0.5",
    }
    assert trials[3].argv[-4:] == ("--hyper", "learning_rate=1e-4", "--hyper", "gamma=0.5")
    out = ["--out", str(tmp_path)]
    assert "--tune-grid wants KEY=v1,v2" in _train_fails(*out, "--tune-grid", "learning_rate")
    assert "clash" in _train_fails(*out, "--tune-grid", "gamma=0,1", "--hyper", "gamma=0")
    assert "--seed and --tune-seeds" in _train_fails(*out, "--tune-seeds", "0", "--seed", "1")
    assert "apply to --tune-seeds" in _train_fails(*out, "--ray-address", "127.0.0.1:1")
    assert "--algo must be one of" in _train_fails(*out, "--tune-seeds", "0", "--algo", "dqn")
    wrong = _train_fails(*out, "--tune-seeds", "0", "--ray-address", "127.0.0.1:1")
    assert "--ray-address 127.0.0.1:1: no Ray head node answers" in wrong
    assert not any(tmp_path.iterdir())  # nothing written
    assert "RAY_CHDIR_TO_TRIAL_DIR" not in os.environ  # Tune's settings are put back


def test_tune_seeds_run_as_ray_trials_and_report_the_best(head: Head, tmp_path: Path) -> None:
    import train

    argv = [
        *TRAIN_FAST, "--timesteps", "2048", "--out", str(tmp_path), "--run-name", "tune",
        "--tune-seeds", "0", "1", "--ray-address", head.address,
    ]  # fmt: skip
    assert train.main(argv) == 0
    assert not ray.is_initialized()
    tune_dir = tmp_path / "tune"
    report = json.loads((tune_dir / "tune.json").read_text())
    assert [t["trial"] for t in report["trials"]] == ["t00_seed0", "t01_seed1"]
    gaps = {}
    for row, seed in zip(report["trials"], (0, 1), strict=True):
        folder = tune_dir / "trials" / row["trial"]
        assert Path(row["folder"]) == folder and row["status"] == "complete"
        config = json.loads((folder / "config.json").read_text())
        assert config["seed"] == seed and config["status"] == "complete"
        assert config["num_timesteps"] == 2048 and config["args"]["tune_seeds"] == []
        assert (folder / "best" / "manifest.json").exists()
        assert sorted(p.name for p in (folder / "checkpoints").iterdir()) == [
            "ckpt_0000001024", "ckpt_0000002048",
        ]  # fmt: skip
        with (folder / "evals.csv").open(newline="") as fh:
            evals = [float(r["gap"]) for r in csv.DictReader(fh)]
        assert [row["eval_gap_best"], row["eval_gap_final"]] == [min(evals), evals[-1]]
        results = json.loads((folder / "results.json").read_text())
        assert row["test_gap_best"] == results["test"]["best_gap"]
        assert row["test_gap_final"] == results["test"]["final_gap"]
        gaps[row["trial"]] = row["eval_gap_best"]
    best = min(gaps, key=gaps.__getitem__)
    assert report["best"] == best and report["best_eval_gap"] == gaps[best]
    assert report["ray_address"] == head.address and not report["partial"]
    assert "--tune-seeds 0 1" in report["command"]
    assert [t["num_timesteps"] for t in report["trials"]] == [2048, 2048]
    md = (tune_dir / "tune.md").read_text()
    assert f"`{best}` **(best)**" in md and not re.search(r"\bnan\b", md, re.IGNORECASE)
    assert not list((tune_dir / "trials").glob(".tune-*"))  # the marker is gone
    _check_tune_experiment(tune_dir, report)
    assert all(r["checkpoint"] for r in report["trials"])  # one machine: shared


def _check_tune_experiment(tune_dir: Path, report: dict) -> None:
    """The trials went through Ray Tune: its experiment under the tune folder, each
    trial's reported metrics (``result.json``) those of its ``tune.json`` row, and a
    checkpoint (a copy of ``best/``) for each trial that has one."""
    exp = tune_dir / "ray_tune"
    assert Path(report["tune_experiment"]) == exp
    assert report["tune_trials"] == len(report["trials"])
    assert list(exp.glob("experiment_state-*.json"))
    for row in report["trials"]:
        lines = (exp / row["trial"] / "result.json").read_text().splitlines()
        assert len(lines) == 1  # one tune.report per trial
        reported = json.loads(lines[0])
        assert reported["status"] == row["status"] and reported["rc"] == row["rc"]
        if row["status"] == "complete":
            assert reported["eval_gap"] == row["eval_gap_best"]
            assert reported["test_gap"] == row["test_gap_best"]
        if reported["shared_filesystem"] and row["status"] == "complete":
            assert Path(row["checkpoint"]) == exp / row["trial"] / "checkpoint_000000"
            assert (Path(row["checkpoint"]) / "manifest.json").exists()


def test_tune_retries_a_killed_trial_and_reports_a_failed_one(
    head: Head, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A grid of four stand-in trials (``tests/_tune_entry.py``, no SB3): one kills its
    worker on its first attempt (Tune reruns it), one fails (reported, not rerun). The
    trials do not see the tune's marker, as on a node without a shared filesystem: they run
    in their temp dir and their folders come back through the driver's inbox actor."""
    import train
    from evaluation import tune
    from evaluation.tune import run_tune

    real = tune._tune_environment

    @contextlib.contextmanager
    def without_marker():
        for marker in (tmp_path / "grid" / "trials").glob(".tune-*"):
            marker.unlink()
        with real():
            yield

    monkeypatch.setattr(tune, "_tune_environment", without_marker)
    argv = [
        "--verbose", "0", "--out", str(tmp_path), "--run-name", "grid",
        "--exp-name", str(tmp_path / "marks"),
        "--tune-seeds", "0", "1", "--tune-grid", "gamma=0.9,0.99", "--ray-address", head.address,
    ]  # fmt: skip
    args = train.parse_args(argv)
    temp = Path(tempfile.gettempdir())
    before = set(temp.glob("sc3env-trial-*"))
    rc = run_tune(
        args, argv, train.explicit_flags(argv), train.parse_args, "tests._tune_entry:main"
    )
    assert rc == 1  # some trial failed
    report = json.loads((tmp_path / "grid" / "tune.json").read_text())
    names = ["t00_seed0_gamma=0.9", "t01_seed1_gamma=0.9", "t02_seed0_gamma=0.99",
             "t03_seed1_gamma=0.99"]  # fmt: skip
    rows = {r["trial"]: r for r in report["trials"]}
    assert list(rows) == names
    assert [r["status"] for r in rows.values()] == ["complete", "failed", "complete", "complete"]
    assert rows[names[1]]["rc"] == 1 and rows[names[1]]["error"] == "exit status 1"
    assert rows[names[2]]["hyper"] == {"gamma": "0.99"} and rows[names[2]]["seed"] == 0
    attempts = Counter(p.name.rsplit(".", 2)[0] for p in (tmp_path / "marks").iterdir())
    assert attempts == {names[0]: 2, names[1]: 1, names[2]: 1, names[3]: 1}
    # The best: the argmin of the eval gaps (and Tune's get_best_result agreed with it).
    assert report["best"] == names[0] and report["best_eval_gap"] == 0.01
    assert report["best_test_gap"] == 0.011 and not report["partial"]
    assert rows[names[3]]["eval_gap_best"] == rows[names[3]]["eval_gap_final"] == 0.04
    for name, row in rows.items():  # each folder came back, the failed one too
        folder = tmp_path / "grid" / "trials" / name
        assert Path(row["folder"]) == folder and (folder / "partial.txt").exists()
        assert (folder / "results.json").exists() == (row["status"] == "complete")
        assert row["checkpoint"] is None  # no shared filesystem: no Tune checkpoint
    assert set(temp.glob("sc3env-trial-*")) <= before  # the trials' temp dirs are gone
    _check_tune_experiment(tmp_path / "grid", report)
