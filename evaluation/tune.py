"""Training trials on Ray Tune: ``train.py --tune-seeds 0 1 2 --tune-grid learning_rate=1e-4,3e-4``.

One concept (hence its size): training trials on Ray Tune.

Each trial is one ordinary ``train.py`` run (its own SB3 model, held-out evaluation,
``best/``, ``checkpoints/``, ``config.json``, ``results.json``), one per seed and grid point
(the product: ``param_space`` of ``tune.grid_search`` over the seeds and each grid key), run
as a Ray Tune trial (``ray.tune.Tuner``, a function trainable of ``--tune-cpus`` CPUs) on the
cluster at ``--ray-address`` (none: a private local Ray of this machine's CPUs). The tune
folder ``OUT/<run_name>`` receives:

* ``trials/<trial>/``: each trial's run folder, as ``train.py`` writes it. A trial runs in
  that folder directly when its node sees it (one machine, a shared filesystem); otherwise
  in the node's temp dir, and the finished folder comes back through Ray's object store (to
  a small actor on the driver's node that writes it there);
* ``ray_tune/``: Tune's own experiment (``RunConfig(storage_path=OUT/<run_name>,
  name="ray_tune")``): the experiment state, and per trial ``params.json``,
  ``result.json``/``progress.csv`` (the metrics the trial reported with ``tune.report``)
  and ``checkpoint_000000/`` (a copy of the trial's ``best/`` model, when its node shares
  the filesystem);
* ``tune.json`` (strict JSON) and ``tune.md``: per trial its seed, grid point, status, the
  held-out gaps to ``JointOptimal`` and the command that reruns it alone; ``best``: the
  trial with the lowest *eval-seed* gap of its selected model (``best/``), whose *test-seed*
  gap (seeds never used for any selection) is the number to quote. It is the argmin of the
  rows, checked against ``ResultGrid.get_best_result(metric="eval_gap", mode="min")``.

A trial whose worker dies (a node lost, the process killed) is rerun from the start by Tune
(``FailureConfig(max_failures=TRIAL_MAX_RETRIES)``); a trial that fails (its ``train.py``
returns non-zero, or raises) reports so and is not rerun. Tune is kept quiet and offline:
``verbose=0``, no usage stats, no dashboard, JSON and CSV loggers only (no TensorBoard
logger), nothing under ``~/ray_results``. Ctrl-C: Tune stops the running trials and the
finished ones are reported (``partial``, exit status 130).

The names of this module are not imported by ``train.py`` before a ``--tune-*`` flag is
given; it imports nothing of ``train.py`` (the trial entry point is the string
``train:main``, imported by the workers).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import importlib
import io
import itertools
import json
import logging
import math
import os
import re
import shlex
import shutil
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evaluation.cli import UsageError, one_line
from evaluation.outputs import json_safe
from sc3env.provenance import package_versions

__all__ = [
    "METRIC",
    "TRIAL_MAX_RETRIES",
    "TUNE_FLAGS",
    "Trial",
    "param_space",
    "parse_grid",
    "plan_trials",
    "run_tune",
    "trial_argv",
]

TRIAL_MAX_RETRIES = 2
"""How many times Tune reruns a trial whose worker died, from the start
(``FailureConfig(max_failures=...)``)."""
TUNE_FLAGS = ("tune_seeds", "tune_grid", "tune_cpus", "ray_address")
"""The ``train.py`` fields of the tune itself: never passed on to a trial."""
_PER_TRIAL = ("seed", "out", "run_name", "progress_bar")
"""Fields each trial gets from the tune (its seed and folder; no progress bar)."""
REFERENCE = "JointOptimal"
METRIC = "eval_gap"
"""The metric Tune ranks the trials by (``mode="min"``): the eval-seed gap of the trial's
selected model (``best/``), NaN for a trial that did not complete."""
TUNE_EXPERIMENT = "ray_tune"
"""The Tune experiment's folder in the tune folder (``RunConfig(name=...)``)."""
TUNE_ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",
    "TUNE_DISABLE_AUTO_CALLBACK_LOGGERS": "1",  # no TensorBoard logger: JSON and CSV only
    "RAY_CHDIR_TO_TRIAL_DIR": "0",  # a trial's relative paths mean what they do in train.py
    "RAY_TRAIN_ENABLE_V2_MIGRATION_WARNINGS": "0",
    "RAY_AIR_NEW_OUTPUT": "0",  # with verbose=0: no progress table, no experiment box
}
"""Set while the trials run: Tune quiet and offline."""
_QUIET_LOGGERS = ("ray.tune", "ray.train")
"""Their INFO lines (each checkpoint copied, the state written) are not shown."""


@dataclass(frozen=True)
class Trial:
    """One ``train.py`` run of the tune."""

    index: int
    name: str
    seed: int
    hyper: tuple[tuple[str, str], ...]
    """The grid point: ``--hyper KEY=VALUE`` texts (parsed by ``train.py``, YAML)."""
    argv: tuple[str, ...]
    """``train.py`` arguments without ``--out`` and ``--run-name``."""


def parse_grid(items: Sequence[str], hyper: Sequence[str] = ()) -> list[tuple[str, list[str]]]:
    """``["learning_rate=1e-4,3e-4", "gamma=0,0.5"]`` -> ``[("learning_rate", ["1e-4",
    "3e-4"]), ("gamma", ["0", "0.5"])]`` (values split at commas, kept as text)."""
    fixed = {pair.partition("=")[0].strip() for pair in hyper}
    out: list[tuple[str, list[str]]] = []
    for item in items:
        key, sep, rest = item.partition("=")
        key = key.strip()
        values = [v.strip() for v in rest.split(",")]
        if not sep or not key or not rest.strip() or any(not v for v in values):
            raise UsageError(f"--tune-grid wants KEY=v1,v2,... (no empty value), got {item!r}")
        if len(set(values)) != len(values):
            raise UsageError(f"--tune-grid {key}: repeated values in {rest!r}")
        if key in (k for k, _ in out):
            raise UsageError(f"--tune-grid names {key} twice")
        if key in fixed:
            raise UsageError(f"--tune-grid {key} and --hyper {key} clash: give it once")
        out.append((key, values))
    return out


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def trial_argv(args: Any, given: set[str]) -> list[str]:
    """The ``train.py`` arguments that every trial shares: the fields given on the command
    line (``given``), but the tune's own and the per-trial ones (:data:`TUNE_FLAGS`)."""
    argv: list[str] = []
    for f in dataclasses.fields(args):
        if f.name not in given or f.name in TUNE_FLAGS or f.name in _PER_TRIAL:
            continue
        value = getattr(args, f.name)
        flag = _flag(f.name)
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + flag[2:])
        elif f.name in ("env", "hyper"):
            for item in value:
                argv += [flag, str(item)]
        elif isinstance(value, tuple):
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    return argv


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", text).strip("-")[:60] or "x"


def plan_trials(
    base_argv: Sequence[str], seeds: Sequence[int], grid: Sequence[tuple[str, list[str]]]
) -> list[Trial]:
    """Every (grid point, seed), grid points outermost; names ``t00_seed0_lr=1e-4``."""
    keys = [k for k, _ in grid]
    points = list(itertools.product(*[v for _, v in grid])) if grid else [()]
    trials = []
    for point in points:
        for seed in seeds:
            i = len(trials)
            hyper = tuple(zip(keys, point, strict=True))
            label = "_".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in hyper)
            name = _slug(f"t{i:02d}_seed{seed}" + (f"_{label}" if label else ""))
            argv = [*base_argv, "--seed", str(seed), "--no-progress-bar"]
            for key, value in hyper:
                argv += ["--hyper", f"{key}={value}"]
            trials.append(Trial(i, name, int(seed), hyper, tuple(argv)))
    return trials


# -- the Tune trainable ----------------------------------------------------------------------
@dataclass(frozen=True)
class _Plan:
    """What every trial of a tune shares (sent to the trials with ``tune.with_parameters``)."""

    entry: str
    trials_dir: str
    marker: str
    keys: tuple[str, ...]
    trials: tuple[Trial, ...]
    inbox: Any = None
    """The :class:`_Inbox` actor on the driver's node (a cluster), or None (a local Ray)."""

    def trial(self, config: dict[str, Any]) -> Trial:
        """The trial of a Tune ``config`` (``{"seed": S, "hyper": {KEY: VALUE}}``)."""
        hyper = config.get("hyper") or {}
        want = (int(config["seed"]), tuple((k, str(hyper[k])) for k in self.keys))
        for t in self.trials:
            if (t.seed, t.hyper) == want:
                return t
        raise KeyError(f"no trial for the Tune config {config!r}")


def param_space(seeds: Sequence[int], grid: Sequence[tuple[str, list[str]]]) -> dict[str, Any]:
    """Tune's ``param_space``: a grid search over the seeds and over each grid key."""
    from ray import tune

    space: dict[str, Any] = {"seed": tune.grid_search([int(s) for s in seeds])}
    if grid:
        space["hyper"] = {k: tune.grid_search(list(v)) for k, v in grid}
    return space


class _Inbox:
    """An actor on the driver's node: writes the folder of a trial that ran on a node
    without the tune's folder (no shared filesystem) into ``trials/``."""

    def __init__(self, trials_dir: str) -> None:
        self.trials_dir = Path(trials_dir)

    def put(self, name: str, data: bytes) -> str:
        from evaluation.ray_cluster import unpack_folder

        dest = self.trials_dir / name
        shutil.rmtree(dest, ignore_errors=True)
        return str(unpack_folder(data, dest))


def _read_evals(path: Path) -> list[dict[str, float]]:
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return [
            {k: float(v) for k, v in row.items() if v not in ("", None)}
            for row in csv.DictReader(fh)
        ]


def _nan(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else math.nan


def _metrics(run_dir: Path, rc: int, error: str) -> dict[str, Any]:
    """What a trial reports to Tune (``tune.report``), read from its run folder: the
    held-out gaps (NaN where missing), the timesteps, its exit status."""
    results: dict[str, Any] = {}
    if (run_dir / "results.json").exists():
        results = json.loads((run_dir / "results.json").read_text())
    gaps = [_nan(r.get("gap")) for r in _read_evals(run_dir / "evals.csv")]
    gaps = [g for g in gaps if math.isfinite(g)]
    test = results.get("test") or {}
    complete = rc == 0 and results.get("status") == "complete"
    steps = (results.get("final_eval") or {}).get("timesteps")
    best = min(gaps) if gaps else math.nan
    return {
        "status": "complete" if complete else "failed",
        "eval_gap": best if complete else math.nan,  # the selection metric
        "eval_gap_best": best,
        "eval_gap_final": gaps[-1] if gaps else math.nan,
        "test_gap": _nan(test.get("best_gap")),
        "test_gap_final": _nan(test.get("final_gap")),
        "num_timesteps": int(steps) if isinstance(steps, int | float) else -1,
        "rc": rc,
        "error": error if error or rc == 0 else f"exit status {rc}",
    }


def _run_trial(plan: _Plan, trial: Trial) -> tuple[dict[str, Any], Path | None]:
    """Run one trial: ``train.py``'s ``main`` on the trial's arguments, in ``trials/`` if
    this node sees the tune's marker there, else in a temp dir whose folder goes to the
    driver's :class:`_Inbox`. Returns the metrics and the folder (None: not on this node).
    A rerun (the worker died) starts the trial afresh."""
    shared = (Path(plan.trials_dir) / plan.marker).exists()
    work = Path(plan.trials_dir)
    if not shared:  # one per trial: a rerun on this node replaces what a killed one left
        tag = plan.marker.removeprefix(".tune-")
        work = Path(tempfile.gettempdir()) / f"sc3env-trial-{tag}-{trial.index}"
    run_dir = work / trial.name
    if run_dir.exists():  # what a killed attempt left
        shutil.rmtree(run_dir)
    work.mkdir(parents=True, exist_ok=True)
    module, _, func = plan.entry.partition(":")
    err = io.StringIO()
    t0 = time.perf_counter()
    try:
        main: Callable[[list[str]], int] = getattr(importlib.import_module(module), func)
        with contextlib.redirect_stderr(err):
            rc = int(main([*trial.argv, "--out", str(work), "--run-name", trial.name]) or 0)
        errors = [ln for ln in err.getvalue().splitlines() if ": error:" in ln]
        error = errors[-1] if errors else ""
    except Exception as exc:  # a bug, not a lost worker: reported, not rerun
        rc, error = 1, one_line(exc)[:500]
    sys.stderr.write(err.getvalue())
    metrics = _metrics(run_dir, rc, error) | {
        "wall_s": round(time.perf_counter() - t0, 1),
        "host": os.uname().nodename,
        "shared_filesystem": shared,
    }
    if shared:
        return metrics, run_dir
    if run_dir.exists():
        import ray

        from evaluation.ray_cluster import pack_folder

        if plan.inbox is None:
            metrics.update(status="failed", eval_gap=math.nan, rc=metrics["rc"] or 1)
            metrics["error"] = f"this node does not see {plan.trials_dir}: folder left in {work}"
            return metrics, None
        ray.get(plan.inbox.put.remote(trial.name, pack_folder(run_dir)))
    shutil.rmtree(work, ignore_errors=True)
    return metrics, None


def _trainable(config: dict[str, Any], plan: _Plan) -> None:
    """The Tune function trainable: one trial, one ``tune.report`` (with the trial's
    ``best/`` as its checkpoint where this node shares the tune's filesystem)."""
    from ray import tune

    for name in _QUIET_LOGGERS:  # in this Tune worker process
        logging.getLogger(name).setLevel(logging.WARNING)

    metrics, run_dir = _run_trial(plan, plan.trial(config))
    best = run_dir / "best" if run_dir is not None else None
    checkpoint = tune.Checkpoint.from_directory(best) if best and best.is_dir() else None
    tune.report(metrics, checkpoint=checkpoint)


# -- the driver ------------------------------------------------------------------------------
def _gap(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def _summary(trial: Trial, got: dict[str, Any] | None, folder: Path) -> dict[str, Any]:
    """One row of ``tune.json``, from the metrics the trial reported to Tune."""
    row: dict[str, Any] = {
        "trial": trial.name,
        "seed": trial.seed,
        "hyper": dict(trial.hyper),
        "folder": str(folder),
        "command": shlex.join(
            [
                "python",
                "train.py",
                *trial.argv,
                "--out",
                str(folder.parent),
                "--run-name",
                trial.name,
            ]
        ),
    }
    if got is None:
        return row | {"status": "not run"}
    return row | {
        "status": got.get("status", "failed"),
        "rc": int(got.get("rc", 1)),
        "error": got.get("error", ""),
        "eval_gap_best": _gap(got.get("eval_gap_best")),
        "eval_gap_final": _gap(got.get("eval_gap_final")),
        "test_gap_best": _gap(got.get("test_gap")),
        "test_gap_final": _gap(got.get("test_gap_final")),
        "num_timesteps": _count(got.get("num_timesteps")),
        "wall_s": got.get("wall_s"),
        "host": got.get("host"),
        "checkpoint": got.get("checkpoint"),
    }


def _count(value: Any) -> int | None:
    ok = isinstance(value, int | float) and math.isfinite(value) and value >= 0
    return int(value) if ok else None


def _pct(value: Any) -> str:
    return "-" if value is None else f"{100 * value:+.2f}%"


def _markdown(report: dict[str, Any]) -> str:
    lines = [
        f"# Tune {report['name']}",
        "",
        f"{len(report['trials'])} trials (seeds x grid), each a `train.py` run in `trials/`. "
        "Gaps to JointOptimal on held-out seeds: *eval* (the model each trial selected, "
        "`best/`, and its final one) and *test* (never used for any selection).",
        "",
        "| trial | seed | grid point | status | eval gap (best) | eval gap (final) "
        "| test gap (best) | test gap (final) |",
        "| --- | --: | --- | --- | --: | --: | --: | --: |",
    ]
    for t in report["trials"]:
        point = ", ".join(f"{k}={v}" for k, v in t["hyper"].items()) or "-"
        mark = " **(best)**" if t["trial"] == report["best"] else ""
        lines.append(
            f"| `{t['trial']}`{mark} | {t['seed']} | {point} | {t['status']} "
            f"| {_pct(t.get('eval_gap_best'))} | {_pct(t.get('eval_gap_final'))} "
            f"| {_pct(t.get('test_gap_best'))} | {_pct(t.get('test_gap_final'))} |"
        )
    lines.append("")
    if report["best"] is None:
        lines.append("No trial completed: no best trial.")
    else:
        best = next(t for t in report["trials"] if t["trial"] == report["best"])
        lines.append(
            f"Best trial (lowest eval gap of its selected model): `{best['trial']}`, eval gap "
            f"{_pct(best['eval_gap_best'])}, test gap {_pct(best['test_gap_best'])} "
            f"(folder `{best['folder']}`)."
        )
    failed = [t for t in report["trials"] if t["status"] != "complete"]
    for t in failed:
        lines.append(f"- `{t['trial']}` {t['status']}: {t.get('error') or '-'}")
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def _tune_environment() -> Iterator[None]:
    """:data:`TUNE_ENV` in ``os.environ`` for the block (Tune reads them there, and passes
    ``RAY_CHDIR_TO_TRIAL_DIR`` on to the trials) and the INFO lines of
    :data:`_QUIET_LOGGERS` off, then all as they were."""
    saved = {k: os.environ.get(k) for k in TUNE_ENV}
    os.environ.update(TUNE_ENV)
    loggers = {name: logging.getLogger(name) for name in _QUIET_LOGGERS}
    levels = {name: log.level for name, log in loggers.items()}
    for log in loggers.values():
        log.setLevel(logging.WARNING)
    try:
        yield
    finally:
        for name, log in loggers.items():
            log.setLevel(levels[name])
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _fit(
    plan: _Plan, seeds: Sequence[int], grid: Any, storage: Path, cpus: int
) -> tuple[Any, bool]:
    """``Tuner.fit()`` of the trials; returns the ``ResultGrid`` (None after a second
    Ctrl-C, which Tune passes on) and whether it was interrupted."""
    from ray import tune
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback

    def name(t: Any) -> str:
        return plan.trial(t.config).name

    tuner = tune.Tuner(
        tune.with_resources(tune.with_parameters(_trainable, plan=plan), {"cpu": cpus}),
        param_space=param_space(seeds, grid),
        tune_config=tune.TuneConfig(  # a worker runs one trial after another (no restart)
            reuse_actors=True, trial_name_creator=name, trial_dirname_creator=name
        ),
        run_config=tune.RunConfig(
            name=TUNE_EXPERIMENT,
            storage_path=str(storage),
            failure_config=tune.FailureConfig(max_failures=TRIAL_MAX_RETRIES),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=None),
            callbacks=[JsonLoggerCallback(), CSVLoggerCallback()],
            verbose=0,
        ),
    )
    try:
        return tuner.fit(), False
    except KeyboardInterrupt:  # a second Ctrl-C: Tune stopped without its results
        return None, True


def _collected(plan: _Plan, results: Any) -> tuple[dict[int, dict[str, Any]], bool]:
    """Each trial's reported metrics from the ``ResultGrid`` (a trial that Tune gave up on:
    its error), and whether some trial never finished (Tune's Ctrl-C)."""
    by_name = {t.name: t for t in plan.trials}
    got: dict[int, dict[str, Any]] = {}
    unfinished = False
    for result in results:
        trial = by_name[Path(result.path).name]
        metrics = result.metrics or {}
        if "rc" in metrics:
            checkpoint = result.checkpoint.path if result.checkpoint is not None else None
            got[trial.index] = dict(metrics) | {"checkpoint": checkpoint}
        elif result.error is not None:  # retries spent (its worker died each time)
            got[trial.index] = {"status": "failed", "rc": 1, "error": one_line(result.error)}
            got[trial.index]["error"] = got[trial.index]["error"][:500]
        else:
            unfinished = True
    return got, unfinished


def _from_folders(plan: _Plan) -> dict[int, dict[str, Any]]:
    """After a second Ctrl-C (no ``ResultGrid``): the trials whose folder says complete."""
    got = {}
    for trial in plan.trials:
        run_dir = Path(plan.trials_dir) / trial.name
        metrics = _metrics(run_dir, 0, "")
        if metrics["status"] == "complete":
            got[trial.index] = metrics
    return got


def _check_best(results: Any, best: dict[str, Any]) -> None:
    """Tune's own best trial (``get_best_result``) must have the report's best eval gap."""
    tuned = results.get_best_result(metric=METRIC, mode="min", filter_nan_and_inf=True)
    gap = _gap(tuned.metrics.get(METRIC))
    if gap != best["eval_gap_best"]:
        raise RuntimeError(
            f"Tune's best trial {Path(tuned.path).name} ({METRIC} {gap}) is not the report's "
            f"{best['trial']} ({best['eval_gap_best']})"
        )


def run_tune(
    args: Any,
    argv: Sequence[str],
    given: set[str],
    parse: Callable[[list[str]], Any],
    entry: str = "train:main",
) -> int:
    """The ``--tune-*`` path of ``train.py`` (``args`` parsed from ``argv``, whose fields
    ``given`` were on the command line; ``parse`` checks a trial's arguments): plan, run the
    trials with Ray Tune, report (module docstring).
    Returns the exit status: 0 every trial complete, 1 some failed, 2 a configuration
    error (every trial failed with one, or a bad ``--tune-*`` flag), 130 interrupted."""
    from evaluation.ray_cluster import connected

    if args.resume:
        raise UsageError("--tune-seeds/--tune-grid start new runs: drop --resume")
    if "seed" in given and args.tune_seeds:
        raise UsageError("--seed and --tune-seeds clash: give the seeds with --tune-seeds")
    if args.tune_cpus < 1:
        raise UsageError(f"--tune-cpus must be >= 1, got {args.tune_cpus}")
    address = args.ray_address or None
    local_cpus = os.cpu_count() or 1
    if address is None and args.tune_cpus > local_cpus:
        raise UsageError(
            f"--tune-cpus {args.tune_cpus}: this machine has {local_cpus} CPUs (the local Ray)"
        )
    seeds = list(args.tune_seeds) or [args.seed]
    if len(set(seeds)) != len(seeds) or any(s < 0 for s in seeds):
        raise UsageError(f"--tune-seeds must be distinct seeds >= 0, got {seeds}")
    grid = parse_grid(args.tune_grid, args.hyper)
    trials = plan_trials(trial_argv(args, given), seeds, grid)
    for trial in trials:  # every trial's arguments checked before any work
        parse(list(trial.argv))

    started = time.time()
    exp = args.exp_name or f"{args.algo}_{Path(args.scenario).stem}_{args.cost_mode}"
    name = args.run_name or f"MultiLoop-v0__{exp}__tune__{int(started)}"
    tune_dir = Path(args.out) / name
    if (tune_dir / "tune.json").exists():
        raise UsageError(f"{tune_dir} already holds a tune (tune.json): choose another --run-name")
    trials_dir = tune_dir / "trials"
    created = not tune_dir.exists()
    trials_dir.mkdir(parents=True, exist_ok=True)
    marker = f".tune-{uuid.uuid4().hex}"
    (trials_dir / marker).write_text(name)

    plan = _Plan(entry, str(trials_dir.resolve()), marker, tuple(k for k, _ in grid), tuple(trials))
    results = None
    got: dict[int, dict[str, Any]] = {}
    interrupted = False
    try:
        with _tune_environment(), connected(address, None if address else local_cpus) as ray:
            if address is not None:  # a node without our folder sends the trial's back
                from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

                here = ray.get_runtime_context().get_node_id()
                inbox = ray.remote(num_cpus=0)(_Inbox).options(
                    scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False)
                )
                plan = dataclasses.replace(plan, inbox=inbox.remote(plan.trials_dir))
            results, interrupted = _fit(plan, seeds, grid, tune_dir.resolve(), args.tune_cpus)
            if results is not None:
                got, unfinished = _collected(plan, results)
                interrupted = interrupted or unfinished
            else:
                got = _from_folders(plan)
    except UsageError:  # Ray not reached (a wrong --ray-address): no folder left
        if created:
            shutil.rmtree(tune_dir, ignore_errors=True)
        raise
    finally:
        (trials_dir / marker).unlink(missing_ok=True)
    if args.verbose:
        for trial in trials:
            result = got.get(trial.index)
            status = "not run" if result is None else result["status"]
            if result is not None and result.get("error"):
                status += f" ({result['error']})"
            print(f"[tune {name}] {trial.name}: {status}", flush=True)

    rows = [_summary(t, got.get(t.index), trials_dir / t.name) for t in trials]
    if not any(r["status"] == "complete" for r in rows) and not interrupted:
        errors = [r.get("error", "") for r in rows if r.get("rc") == 2]
        if len(errors) == len(rows):  # a configuration error, the same for every trial
            if created:
                shutil.rmtree(tune_dir, ignore_errors=True)
            raise UsageError(
                f"every trial failed: {errors[0].partition('error: ')[2] or errors[0]}"
            )
    ranked = [r for r in rows if r["status"] == "complete" and r["eval_gap_best"] is not None]
    best = min(ranked, key=lambda r: r["eval_gap_best"]) if ranked else None
    if best is not None and results is not None:
        _check_best(results, best)
    report = {
        "name": name,
        "reference": REFERENCE,
        "selection": "lowest eval_gap_best (eval seeds; the model in the trial's best/)",
        "best": best["trial"] if best else None,
        "best_eval_gap": best["eval_gap_best"] if best else None,
        "best_test_gap": best["test_gap_best"] if best else None,
        "seeds": seeds,
        "grid": {k: v for k, v in grid},
        "trials": rows,
        "partial": interrupted,
        "ray_address": address,
        "tune_cpus": args.tune_cpus,
        "tune_experiment": str(tune_dir.resolve() / TUNE_EXPERIMENT),
        "tune_trials": None if results is None else len(results),
        "command": shlex.join(["python", "train.py", *argv]),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "wall_s": round(time.time() - started, 1),
        "versions": package_versions(),
    }
    text = json.dumps(json_safe(report), indent=2, allow_nan=False)
    (tune_dir / "tune.json").write_text(text + "\n")
    (tune_dir / "tune.md").write_text(_markdown(report))
    if args.verbose:
        print(f"[tune {name}] report: {tune_dir / 'tune.md'}", flush=True)
    if interrupted:
        return 130
    return 0 if all(r["status"] == "complete" for r in rows) else 1
