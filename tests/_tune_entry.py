"""A stand-in for ``train:main`` in the Tune trials of ``tests/test_ray_backend.py``: it
writes the files a ``train.py`` run leaves (``results.json``, ``evals.csv``, ``best/``)
at once, with gaps made of the seed and ``gamma``. The trial (gamma 0.9, seed 0) kills its
own worker on its first attempt, (gamma 0.9, seed 1) fails (exit status 1). Each attempt
leaves a file in the folder given as ``--exp-name``. Imported by the Ray workers."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path


def gap(seed: int, gamma: str) -> float:
    return 0.01 * (seed + 1) * (1 if gamma == "0.9" else 2)


def main(argv: list[str]) -> int:
    opts: dict[str, str] = {}
    hyper: dict[str, str] = {}
    for flag, value in zip(argv, [*argv[1:], ""], strict=True):
        if flag == "--hyper":
            key, _, text = value.partition("=")
            hyper[key] = text
        elif flag.startswith("--"):
            opts[flag] = value
    seed, gamma = int(opts["--seed"]), hyper["gamma"]
    out = Path(opts["--out"])
    run_dir = out / opts["--run-name"]
    marks = Path(opts["--exp-name"])  # the test's folder of attempt marks
    marks.mkdir(exist_ok=True)
    attempt = sum(1 for _ in marks.glob(f"{run_dir.name}.*"))
    (marks / f"{run_dir.name}.{attempt}.{os.getpid()}").touch()
    if (gamma, seed) == ("0.9", 0) and attempt == 0:
        os.kill(os.getpid(), signal.SIGKILL)
    run_dir.mkdir(parents=True)
    (run_dir / "partial.txt").write_text("started\n")
    if (gamma, seed) == ("0.9", 1):
        return 1
    g = gap(seed, gamma)
    (run_dir / "evals.csv").write_text(f"timesteps,gap\n50,{2 * g!r}\n100,{g!r}\n")
    (run_dir / "best").mkdir()
    (run_dir / "best" / "manifest.json").write_text("{}\n")
    results = {
        "status": "complete",
        "test": {"best_gap": g + 0.001, "final_gap": g + 0.002},
        "final_eval": {"timesteps": 100},
    }
    (run_dir / "results.json").write_text(json.dumps(results))
    return 0
