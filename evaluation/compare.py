"""Every scheme and agent on the same channel traces: ``evaluate.py compare``.

For each scenario, each value of an optional parameter sweep and each seed, every chosen
scheme (:data:`baselines.schemes.SCHEMES`) and trained agent (:func:`agents.load_agent`) runs
one episode of the env on ``reset(seed)``. The env's channel trace depends only on the seed,
never on the actions or on the env options a scheme needs (``env_options``, e.g.
``time_control="action"``), so the runs are paired (common random numbers). Every run also
hashes the true gains it saw (``trace_sha``); the report checks that all policies on a
(scenario, value, seed) saw the same trace.

Output in ``--out DIR``:

* ``results.csv`` / ``results.json``: one row per policy, scenario, parameter value and seed
  (columns :data:`COLUMNS`; the JSON adds per-loop numbers, each run's env kwargs, the
  config and the package versions);
* ``summary.md``: per scenario and parameter value, mean and 95% t-interval over seeds of the
  summed LQR and excess costs, the paired gap to the reference (``JointOptimal``), unstable
  loop-cycles and decision time (:mod:`evaluation.report`);
* PNGs: cost by scheme, cost against the swept parameter, CDF of per-cycle summed excess
  cost, per-loop bandwidth over one trace; ``per_cycle.npz``: the per-cycle data behind them;
* ``config.json``: the resolved configuration, versions and ``config_sha256``, which every
  CSV row carries (the other files embed the config itself; PNGs in their text chunks).

Jobs ``(policy, scenario, value, seed)`` run in parallel on local cores
(``ProcessPoolExecutor``, spawn; ``--workers 1`` runs in-process) or on a Ray cluster
(``--backend ray``; ``pip install -e .[ray]``). All columns but the timing ones
(:data:`TIMING_COLUMNS`) are deterministic: the same seeds give the same table exactly,
whatever the backend or the number of workers.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import hashlib
import json
import multiprocessing
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sc3env.provenance import package_versions

__all__ = [
    "COLUMNS",
    "DEFAULT_SCHEMES",
    "TIMING_COLUMNS",
    "Args",
    "Job",
    "PolicySpec",
    "main",
    "parse_args",
    "run",
    "run_job",
]

DEFAULT_SCHEMES = ("JointOptimal", "PerLoopOptimal", "SumRate", "EqualShare", "Static5G")
REFERENCE = "JointOptimal"

COLUMNS = (
    "policy",
    "kind",
    "privileged",
    "scenario",
    "param",
    "value",
    "seed",
    "n_loops",
    "steps",
    "summed_excess_cost",
    "summed_lqr_cost",
    "summed_lqr_floor",
    "unstable_fraction",
    "p95_cycle_excess_cost",
    "mean_task_bits",
    "mean_reward",
    "decision_time_mean_s",
    "decision_time_p95_s",
    "wall_time_s",
    "trace_sha",
    "config_sha256",
    "sc3env_version",
)
"""Columns of ``results.csv`` (costs: summed over loops, mean over cycles)."""

TIMING_COLUMNS = ("decision_time_mean_s", "decision_time_p95_s", "wall_time_s")
"""Measured wall-clock columns: the only ones that differ between identical runs."""

Backend = Literal["local", "ray"]


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Sweep:
    """One swept env kwarg (a :class:`sc3env.scenario.Scenario` field or ``n_loops``)."""

    param: str
    values: tuple[Any, ...]

    @classmethod
    def parse(cls, text: str) -> Sweep:
        name, sep, rest = text.partition("=")
        if not sep or not name.strip() or not rest.strip():
            raise ValueError(f"--sweep wants PARAM=v1,v2,..., got {text!r}")
        values = tuple(parse_value(v) for v in rest.split(",") if v.strip())
        if len(set(map(repr, values))) != len(values):
            raise ValueError(f"--sweep {name}: repeated values in {rest!r}")
        return cls(name.strip(), values)


@dataclass(frozen=True)
class Args:
    """Options of ``evaluate.py compare``."""

    out: Path = Path("results/compare")
    """Output directory (created)."""
    scenarios: tuple[str, ...] = ("default",)
    """Scenario presets or TOML/YAML files."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Episode seeds: one channel trace each, shared by every policy."""
    schemes: tuple[str, ...] = DEFAULT_SCHEMES
    agents: tuple[Path, ...] = ()
    """Agent folders (or their ``model.zip``)."""
    sweep: Sweep | None = None
    overrides: tuple[tuple[str, Any], ...] = ()
    """Fixed env kwargs for every run (``--set KEY=VALUE``)."""
    cost_mode: str | None = None
    """``stationary`` / ``dynamic`` for every run (None: the scenario's)."""
    steps: int | None = None
    """Cycles per episode (None: the scenario's horizon)."""
    reference: str = REFERENCE
    """Policy the gaps are measured against."""
    workers: int | None = None
    """Parallel jobs (None: the number of CPUs; 1: in-process)."""
    backend: Backend = "local"
    ray_address: str | None = None
    """``ray.init(address=...)``; None starts a local Ray instance."""
    progress: bool = True
    plots: bool = True

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ValueError("give at least one scenario")
        if not self.seeds:
            raise ValueError("give at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"repeated seeds in {self.seeds}")
        if not self.schemes and not self.agents:
            raise ValueError("give at least one scheme or agent")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', got {self.backend!r}")
        from baselines.schemes import SCHEMES

        unknown = [s for s in self.schemes if s not in SCHEMES]
        if unknown:
            raise ValueError(f"unknown scheme(s) {unknown}; choose from {sorted(SCHEMES)}")

    @property
    def n_workers(self) -> int:
        return self.workers if self.workers is not None else (os.cpu_count() or 1)


def parse_value(text: str) -> Any:
    """``"4"`` -> 4, ``"2e5"`` -> 200000.0, ``"true"`` -> True, anything else a string."""
    s = text.strip()
    if re.fullmatch(r"[+-]?\d+", s):
        return int(s)
    if s.lower() in ("true", "false"):
        return s.lower() == "true"
    try:
        return float(s)
    except ValueError:
        return s


def _key_value(text: str) -> tuple[str, Any]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"want KEY=VALUE, got {text!r}")
    return name.strip(), parse_value(value)


def parse_args(argv: Sequence[str] | None = None) -> Args:
    p = argparse.ArgumentParser(
        prog="evaluate.py compare",
        description="Run schemes and trained agents on identical channel traces and report.",
    )
    p.add_argument("--out", type=Path, default=Args.out, help="output directory")
    p.add_argument(
        "--scenario", nargs="+", default=list(Args.scenarios), help="presets or scenario files"
    )
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, nargs="+", help="episode seeds")
    seeds.add_argument("--n-seeds", type=int, help="seeds seed0 .. seed0 + N - 1")
    p.add_argument("--seed0", type=int, default=0, help="first seed with --n-seeds")
    p.add_argument("--schemes", nargs="*", default=list(DEFAULT_SCHEMES), help="scheme names")
    p.add_argument(
        "--agents", type=Path, nargs="*", default=[], help="agent folders or their model.zip"
    )
    p.add_argument("--sweep", type=Sweep.parse, help="PARAM=v1,v2,... (e.g. bandwidth_hz=1e5,2e5)")
    p.add_argument(
        "--set",
        dest="overrides",
        type=_key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="fixed env kwarg for every run (repeatable)",
    )
    p.add_argument("--cost-mode", choices=("stationary", "dynamic"), default=None)
    p.add_argument("--steps", type=int, default=None, help="cycles per episode (default: horizon)")
    p.add_argument("--reference", default=REFERENCE, help="policy the gaps are measured against")
    p.add_argument("--workers", type=int, default=None, help="parallel jobs (default: CPUs)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: local)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    ns = p.parse_args(argv)
    if ns.n_seeds is not None:
        if ns.n_seeds < 1:
            p.error("--n-seeds must be >= 1")
        seed_list = tuple(range(ns.seed0, ns.seed0 + ns.n_seeds))
    elif ns.seeds is not None:
        seed_list = tuple(ns.seeds)
    else:
        seed_list = Args.seeds
    try:
        return Args(
            out=ns.out,
            scenarios=tuple(ns.scenario),
            seeds=seed_list,
            schemes=tuple(ns.schemes),
            agents=tuple(ns.agents),
            sweep=ns.sweep,
            overrides=tuple(ns.overrides),
            cost_mode=ns.cost_mode,
            steps=ns.steps,
            reference=ns.reference,
            workers=ns.workers,
            backend=ns.backend,
            ray_address=ns.ray_address,
            progress=not ns.no_progress,
            plots=not ns.no_plots,
        )
    except ValueError as exc:
        p.error(str(exc))
        raise  # unreachable: p.error exits


# --------------------------------------------------------------------------------------------
# Policies and jobs
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PolicySpec:
    """A scheme (by name) or an agent (by folder), with the env options it needs."""

    name: str
    kind: Literal["scheme", "agent"]
    privileged: bool
    env_options: tuple[tuple[str, Any], ...] = ()
    path: str | None = None
    trained_env_kwargs: tuple[tuple[str, Any], ...] = ()
    """Agents: the env kwargs they were trained on."""


def scheme_spec(name: str) -> PolicySpec:
    from baselines.schemes import SCHEMES

    cls = SCHEMES[name]
    return PolicySpec(
        name=name,
        kind="scheme",
        privileged=bool(cls.privileged),
        env_options=tuple(sorted(cls.env_options.items())),
    )


def agent_spec(path: Path, taken: set[str]) -> PolicySpec:
    """Read an agent folder's ``config.json`` (torch is imported only by the workers)."""
    folder = path.parent if path.name == "model.zip" else path
    if not (folder / "model.zip").exists():
        raise FileNotFoundError(f"no model.zip in {folder}")
    config = json.loads((folder / "config.json").read_text())
    env_kwargs = dict(config.get("env_kwargs", {}))
    generic = folder.name in ("best", "final", "model", "latest") or folder.name.startswith("ckpt")
    base = str(config.get("run_name") or folder.name) if generic else folder.name
    algo = str(config.get("algo", "agent")).upper()
    name = f"{algo}:{base}"
    i = 2
    while name in taken:
        name, i = f"{algo}:{base}-{i}", i + 1
    # Only the interface option follows the agent; the conditions are the comparison's.
    options = {k: env_kwargs[k] for k in ("time_control",) if k in env_kwargs}
    return PolicySpec(
        name=name,
        kind="agent",
        privileged=False,
        env_options=tuple(sorted(options.items())),
        path=str(folder),
        trained_env_kwargs=tuple(sorted(env_kwargs.items())),
    )


@dataclass(frozen=True)
class Job:
    """One episode: a policy on ``reset(seed)`` of the env built from ``env_kwargs``."""

    index: int
    policy: PolicySpec
    scenario: str
    param: str
    value: Any
    seed: int
    env_kwargs: tuple[tuple[str, Any], ...]
    steps: int | None
    config_sha256: str
    sc3env_version: str


@dataclass
class JobResult:
    """A job's row plus the per-cycle arrays behind the plots."""

    index: int
    row: dict[str, Any]
    per_loop: dict[str, list[float]]
    cycle_excess: np.ndarray
    cycle_lqr: np.ndarray
    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    stable: np.ndarray


def env_kwargs_for(args: Args, scenario: str, value: Any, policy: PolicySpec) -> dict[str, Any]:
    """The env kwargs of one run: scenario, fixed overrides, sweep value, the policy's needs."""
    kw: dict[str, Any] = {"scenario": scenario, **dict(args.overrides)}
    if args.cost_mode is not None:
        kw["cost_mode"] = args.cost_mode
    if args.sweep is not None:
        kw[args.sweep.param] = value
    kw.update(dict(policy.env_options))
    return kw


_AGENTS: dict[str, Any] = {}


def _load_agent(path: str) -> Any:
    """Load once per worker process; one torch thread per worker."""
    if path not in _AGENTS:
        import torch

        from agents import load_agent

        torch.set_num_threads(1)
        _AGENTS[path] = load_agent(path)
    return _AGENTS[path]


class _TraceRecorder:
    """Wraps a policy: records the true gains of each cycle before the policy acts."""

    def __init__(self, policy: Any, env: Any) -> None:
        self.policy = policy
        self.core = env.unwrapped
        self.gains: list[np.ndarray] = []

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        self.gains.append(
            np.concatenate([self.core.current_gain_ul, self.core.current_gain_dl]).astype(
                np.float64
            )
        )
        return self.policy.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic
        )

    def sha(self) -> str:
        return hashlib.sha256(np.stack(self.gains).tobytes()).hexdigest()[:16]


def _policy_factory(job: Job) -> Callable[[Any], Any]:
    spec = job.policy
    if spec.kind == "scheme":
        from baselines.schemes import SCHEMES

        cls = SCHEMES[spec.name]
        return lambda env: cls(env, seed=job.seed)
    agent = _load_agent(str(spec.path))

    def make(env: Any) -> Any:
        want = agent.observation_shape
        if env.observation_space.shape != want:
            raise ValueError(
                f"{spec.name}: observation shape {env.observation_space.shape} of "
                f"{job.scenario} {job.param}={job.value!r} differs from the agent's {want}"
            )
        # A structured agent sizes its requirement floors for the cell it runs in.
        return agent.for_env(env)

    return make


def run_job(job: Job) -> JobResult:
    """Run one job (in a worker process, a Ray task or in-process)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from evaluation.rollout import run_episode

    make = _policy_factory(job)
    recorders: list[_TraceRecorder] = []

    def make_recorded(env: Any) -> _TraceRecorder:
        rec = _TraceRecorder(make(env), env)
        recorders.append(rec)
        return rec

    t0 = time.perf_counter()
    res = run_episode(make_recorded, dict(job.env_kwargs), job.seed, n_steps=job.steps)
    wall = time.perf_counter() - t0
    cycle_excess = res.excess_cost.sum(axis=1)
    cycle_lqr = res.lqr_cost.sum(axis=1)
    row = {
        "policy": job.policy.name,
        "kind": job.policy.kind,
        "privileged": job.policy.privileged,
        "scenario": job.scenario,
        "param": job.param,
        "value": job.value,
        "seed": job.seed,
        "n_loops": int(res.n_loops),
        "steps": int(res.excess_cost.shape[0]),
        "summed_excess_cost": res.summed_excess_cost,
        "summed_lqr_cost": res.summed_lqr_cost,
        "summed_lqr_floor": float((res.lqr_cost - res.excess_cost).sum(axis=1).mean()),
        "unstable_fraction": res.unstable_fraction,
        "p95_cycle_excess_cost": float(np.quantile(cycle_excess, 0.95)),
        "mean_task_bits": float(res.task_bits.mean()),
        "mean_reward": float(res.reward.mean()),
        "decision_time_mean_s": float(res.decision_time_s.mean()),
        "decision_time_p95_s": float(np.quantile(res.decision_time_s, 0.95)),
        "wall_time_s": wall,
        "trace_sha": recorders[0].sha(),
        "config_sha256": job.config_sha256,
        "sc3env_version": job.sc3env_version,
    }
    band = res.bandwidth_ul_hz + res.bandwidth_dl_hz
    per_loop = {
        "excess_cost": res.excess_cost.mean(axis=0).tolist(),
        "lqr_cost": res.lqr_cost.mean(axis=0).tolist(),
        "unstable_fraction": (1.0 - res.stable.mean(axis=0)).tolist(),
        "bandwidth_share": (band.mean(axis=0) / band.sum(axis=1).mean()).tolist(),
    }
    return JobResult(
        index=job.index,
        row=row,
        per_loop=per_loop,
        cycle_excess=cycle_excess,
        cycle_lqr=cycle_lqr,
        bandwidth_ul_hz=res.bandwidth_ul_hz,
        bandwidth_dl_hz=res.bandwidth_dl_hz,
        stable=res.stable.astype(bool),
    )


# --------------------------------------------------------------------------------------------
# Backends
# --------------------------------------------------------------------------------------------
def _worker_init() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"


def _run_local(jobs: Sequence[Job], workers: int, bar: Any) -> list[JobResult]:
    if workers == 1 or len(jobs) == 1:
        out = []
        for job in jobs:
            out.append(run_job(job))
            bar.update()
        return out
    ctx = multiprocessing.get_context("spawn")
    out = []
    with cf.ProcessPoolExecutor(
        max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init
    ) as pool:
        futures = {pool.submit(run_job, job): job for job in jobs}
        try:
            for fut in cf.as_completed(futures):
                try:
                    out.append(fut.result())
                except Exception as exc:
                    job = futures[fut]
                    raise RuntimeError(
                        f"job failed: {job.policy.name} on {job.scenario} "
                        f"{job.param}={job.value!r} seed {job.seed}: {exc}"
                    ) from exc
                bar.update()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return out


def _run_ray(jobs: Sequence[Job], args: Args, bar: Any) -> list[JobResult]:
    try:
        import ray
    except ImportError:
        raise SystemExit(
            "error: --backend ray needs Ray: pip install -e '.[ray]' (or pip install ray)"
        ) from None
    root = Path(__file__).resolve().parents[1]
    init: dict[str, Any] = {"ignore_reinit_error": True, "include_dashboard": False}
    if args.ray_address is None:
        init["num_cpus"] = args.n_workers
        # Local workers import this checkout (evaluation/ is not an installed package).
        path = os.pathsep.join(p for p in (str(root), os.environ.get("PYTHONPATH")) if p)
        init["runtime_env"] = {"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}}
    else:
        init["address"] = args.ray_address
        init["runtime_env"] = {
            "working_dir": str(root),
            "excludes": [".venv/", ".git/", "results/", "*.egg-info/", "__pycache__/"],
            "env_vars": {"OMP_NUM_THREADS": "1"},
        }
    ray.init(**init)
    remote = ray.remote(num_cpus=1)(run_job)
    pending = {remote.remote(job): job for job in jobs}
    out = []
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            job = pending.pop(ref)
            try:
                out.append(ray.get(ref))
            except Exception as exc:
                raise RuntimeError(
                    f"job failed: {job.policy.name} on {job.scenario} "
                    f"{job.param}={job.value!r} seed {job.seed}: {exc}"
                ) from exc
            bar.update()
    return out


# --------------------------------------------------------------------------------------------
# Provenance
# --------------------------------------------------------------------------------------------
def _git_state() -> dict[str, Any]:
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": head, "dirty": bool(dirty)}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def build_config(args: Args, policies: Sequence[PolicySpec], values: Sequence[Any]) -> dict:
    """What determines the results (hashed into ``config_sha256``)."""
    from sc3env.scenario import Scenario

    scenarios = {}
    for name in args.scenarios:
        for value in values:
            # As the env builds it (``sc3env.env._scenario_from_kwargs``), policy options aside.
            kw = env_kwargs_for(args, name, value, PolicySpec("", "scheme", False))
            sc = Scenario.load(kw.pop("scenario"), **kw)
            key = name if args.sweep is None else f"{name} {args.sweep.param}={value!r}"
            scenarios[key] = sc.to_dict()
    result_args = {
        k: v
        for k, v in _jsonable(args).items()
        if k not in ("out", "workers", "backend", "ray_address", "progress", "plots")
    }
    return {
        "args": result_args,
        "policies": _jsonable(list(policies)),
        "scenarios": _jsonable(scenarios),
        "versions": package_versions(),
    }


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    """What :func:`run` produced."""

    rows: list[dict[str, Any]]
    results: list[JobResult]
    config: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def make_jobs(
    args: Args, policies: Sequence[PolicySpec], config_sha: str, version: str
) -> list[Job]:
    values = args.sweep.values if args.sweep is not None else ("",)
    param = args.sweep.param if args.sweep is not None else ""
    jobs = []
    for scenario in args.scenarios:
        for value in values:
            for seed in args.seeds:
                for policy in policies:
                    kw = env_kwargs_for(args, scenario, value, policy)
                    jobs.append(
                        Job(
                            index=len(jobs),
                            policy=policy,
                            scenario=scenario,
                            param=param,
                            value=value,
                            seed=seed,
                            env_kwargs=tuple(sorted(kw.items())),
                            steps=args.steps,
                            config_sha256=config_sha,
                            sc3env_version=version,
                        )
                    )
    return jobs


def _check_agents(args: Args, policies: Sequence[PolicySpec], notes: list[str]) -> None:
    """Agents must match the spaces of every run; note where they run off their training."""
    import gymnasium as gym

    import sc3env  # noqa: F401
    from evaluation.rollout import ENV_ID

    values = args.sweep.values if args.sweep is not None else ("",)
    for spec in policies:
        if spec.kind != "agent":
            continue
        trained = dict(spec.trained_env_kwargs)
        ref = gym.make(ENV_ID, **trained)
        want = (ref.observation_space.shape, ref.action_space.shape)
        ref.close()
        for scenario in args.scenarios:
            for value in values:
                env = gym.make(ENV_ID, **env_kwargs_for(args, scenario, value, spec))
                have = (env.observation_space.shape, env.action_space.shape)
                env.close()
                if have != want:
                    raise SystemExit(
                        f"error: {spec.name} (trained on {trained}) has observation/action "
                        f"shapes {want}, but {scenario} {args.sweep.param if args.sweep else ''}"
                        f"={value!r} gives {have}; drop the agent or that scenario/value"
                    )
        notes.append(f"`{spec.name}` ({spec.path}) was trained on env kwargs `{trained}`.")


def run(args: Args) -> Outcome:
    """Run every job and write every output file into ``args.out``."""
    from tqdm.auto import tqdm

    from evaluation import report

    taken: set[str] = set(args.schemes)
    policies = [scheme_spec(s) for s in args.schemes]
    for path in args.agents:
        spec = agent_spec(path, taken)
        taken.add(spec.name)
        policies.append(spec)
    notes: list[str] = []
    _check_agents(args, policies, notes)
    if args.sweep is not None and args.sweep.param == "cpu_hz":
        notes.append(
            "`cpu_hz` is the shared CPU pool: it changes nothing unless `cpu_mode=shared` "
            "(sweep `loop_cpu_hz` for the loops' own CPUs)."
        )
    values = args.sweep.values if args.sweep is not None else ("",)
    config = build_config(args, policies, values)
    sha = config_hash(config)
    version = config["versions"]["sc3env"]
    jobs = make_jobs(args, policies, sha, version)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    desc = f"compare ({args.backend}, {args.n_workers} workers)"
    with tqdm(total=len(jobs), desc=desc, unit="run", disable=not args.progress) as bar:
        if args.backend == "ray":
            results = _run_ray(jobs, args, bar)
        else:
            results = _run_local(jobs, args.n_workers, bar)
    elapsed = time.perf_counter() - t0
    results.sort(key=lambda r: r.index)
    rows = [r.row for r in results]
    full_config = {
        **config,
        "config_sha256": sha,
        "git": _git_state(),
        "command": "python evaluate.py compare " + " ".join(sys.argv[2:])
        if len(sys.argv) > 1 and sys.argv[1] == "compare"
        else None,
        "runtime": {
            "backend": args.backend,
            "workers": args.n_workers,
            "ray_address": args.ray_address,
            "elapsed_s": elapsed,
            "host_cpus": os.cpu_count(),
            "platform": platform.platform(),
        },
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    outcome = Outcome(rows=rows, results=results, config=full_config, notes=notes)
    outcome.files = report.write_all(args, outcome)
    return outcome


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    outcome = run(args)
    print(f"wrote the comparison ({len(outcome.rows)} runs) to {args.out}")
    print(f"report: {args.out / 'summary.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
