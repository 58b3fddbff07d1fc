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

Jobs ``(policy, scenario, value, seed)`` run in parallel on local cores (worker processes,
spawn; ``--workers 1`` runs in-process) or on a Ray cluster (``--backend ray --ray-address
HOST:PORT``; ``pip install -e .[ray]``; ``docs/ray.md``: Ray reruns a job whose worker died,
each row is kept once). All columns but the timing ones (:data:`TIMING_COLUMNS`) are
deterministic: the same seeds give the same table exactly, whatever the backend or the
number of workers.

This module is the driver (one concept: options, the plan of jobs, provenance, running the
plan and handing its results to the report). The rooms around it: :mod:`evaluation.jobs`
(policies and one job), :mod:`evaluation.backends` (the process pool and Ray),
:mod:`evaluation.results` (the table's columns and result types, what the report reads) and
:mod:`evaluation.report` (the report, written from results only).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from evaluation.backends import RAY_MAX_RETRIES, _run_local, _run_ray
from evaluation.cli import UsageError, seed_range
from evaluation.jobs import (
    Job,
    PolicySpec,
    _load_agent,
    agent_spec,
    run_job,
    scheme_spec,
)
from evaluation.results import (
    BOUND_POLICY,
    COLUMNS,
    MYOPIC,
    ROLES,
    TIMING_COLUMNS,
    TRACE_NEUTRAL_PARAMS,
    JobResult,
    Outcome,
    ReportSpec,
    Sweep,
    parse_value,
)
from sc3env.provenance import git_state, package_versions

__all__ = [
    "BOUND_POLICY",
    "COLUMNS",
    "DEFAULT_SCHEMES",
    "MYOPIC",
    "RAY_MAX_RETRIES",
    "ROLES",
    "TIMING_COLUMNS",
    "TRACE_NEUTRAL_PARAMS",
    "Args",
    "CliArgs",
    "Job",
    "JobResult",
    "Outcome",
    "PolicySpec",
    "Sweep",
    "main",
    "parse_args",
    "run",
    "run_job",
]

DEFAULT_SCHEMES = ("JointOptimal", "PerLoopOptimal", "SumRate", "EqualShare", "Static5G")
REFERENCE = "JointOptimal"
DEFAULT_MPC = (2,)
"""MPC horizons added in the dynamic mode when ``--mpc`` is not given (and the clairvoyant
bound is on): ``MPC-H2`` (about 3x a JointOptimal run; ``MPC-H5`` costs about 7x, ask for it
with ``--mpc 2 5``)."""

Backend = Literal["local", "ray"]


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------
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
    clairvoyant: bool | None = None
    """Dynamic mode: run ``Clairvoyant`` on every trace and report its certified lower bound
    and each policy's share of the room between the myopic optimum and it. None (default):
    on for every dynamic-mode value the sequential schemes support; True: required (an
    error where none is supported); False: off."""
    mpc: tuple[int, ...] | None = None
    """Dynamic mode: MPC horizons to add as ``MPC-H<h>`` rows (perfect lookahead). None
    (default): :data:`DEFAULT_MPC` where the clairvoyant bound is on; ``()``: none."""

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ValueError("give at least one scenario")
        if not self.seeds:
            raise ValueError("give at least one seed")
        bad = [s for s in self.seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
        if bad:
            raise ValueError(f"seeds must be integers >= 0, got {bad}")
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
        from sc3env.scenario import COST_MODES

        if self.cost_mode is not None and self.cost_mode not in COST_MODES:
            raise ValueError(
                f"cost_mode must be one of {sorted(COST_MODES)}, got {self.cost_mode!r}"
            )
        keys = [k for k, _ in self.overrides]
        if len(set(keys)) != len(keys):
            raise ValueError(f"--set gives a key twice: {keys}")
        if self.sweep is not None and self.sweep.param in keys:
            raise ValueError(f"--sweep {self.sweep.param} and --set {self.sweep.param} clash")
        if self.sweep is not None and not self.sweep.values:
            raise ValueError(f"--sweep {self.sweep.param}: give at least one value")
        if self.cost_mode is not None and (
            "cost_mode" in keys or (self.sweep is not None and self.sweep.param == "cost_mode")
        ):
            raise ValueError("give the cost mode once: --cost-mode or --set/--sweep cost_mode")
        for key, value in self.overrides:
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"--set {key}={value!r}: must be finite")
        from baselines.schemes import SCHEMES

        unknown = [s for s in self.schemes if s not in SCHEMES]
        if unknown:
            raise ValueError(f"unknown scheme(s) {unknown}; choose from {sorted(SCHEMES)}")
        bad_h = [
            h for h in self.mpc or () if isinstance(h, bool) or not isinstance(h, int) or h < 1
        ]
        if bad_h:
            raise ValueError(f"--mpc horizons must be integers >= 1, got {bad_h}")
        if self.mpc is not None and len(set(self.mpc)) != len(self.mpc):
            raise ValueError(f"--mpc: repeated horizons in {self.mpc}")

    def report_spec(self) -> ReportSpec:
        """What the report needs of these options."""
        return ReportSpec(
            out=Path(self.out),
            scenarios=tuple(self.scenarios),
            seeds=tuple(self.seeds),
            reference=self.reference,
            sweep=self.sweep,
            plots=self.plots,
        )

    @property
    def n_workers(self) -> int:
        return self.workers if self.workers is not None else (os.cpu_count() or 1)


_SEEDS = tyro.conf.create_mutex_group(required=False, title="seeds (one of)")


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``evaluate.py compare`` (one flag per field, its docstring the
    help): :meth:`to_args` turns it into the :class:`Args` that :func:`run` takes."""

    out: Path = Args.out
    """output directory (created)"""
    scenario: Annotated[tuple[str, ...], tyro.conf.arg(metavar="NAME [NAME ...]")] = Args.scenarios
    """scenario presets or TOML/YAML files"""
    seeds: Annotated[
        tuple[int, ...] | None,
        _SEEDS,
        tyro.conf.arg(metavar="S [S ...]", help_behavior_hint="(default: 0 1 2 3 4)"),
    ] = None
    """episode seeds, one channel trace each, shared by every policy"""
    n_seeds: Annotated[int | None, _SEEDS, tyro.conf.arg(metavar="N", help_behavior_hint="")] = None
    """seeds seed0 .. seed0 + N - 1"""
    seed0: int = 0
    """first seed with --n-seeds"""
    schemes: Annotated[tuple[str, ...], tyro.conf.arg(metavar="[NAME ...]")] = DEFAULT_SCHEMES
    """scheme names"""
    agents: Annotated[tuple[Path, ...], tyro.conf.arg(metavar="[FOLDER ...]")] = ()
    """agent folders or their model.zip"""
    sweep: Annotated[
        str | None, tyro.conf.arg(metavar="PARAM=v1,v2,...", help_behavior_hint="")
    ] = None
    """one swept env kwarg, e.g. bandwidth_hz=1e5,2e5"""
    overrides: Annotated[
        tuple[str, ...],
        tyro.conf.UseAppendAction,
        tyro.conf.arg(name="set", metavar="KEY=VALUE"),
    ] = ()
    """fixed env kwarg for every run"""
    cost_mode: Annotated[
        str | None, tyro.conf.arg(metavar="MODE", help_behavior_hint="(default: the scenario's)")
    ] = None
    """cost model of every run: stationary, dynamic or simulated (quantized plants)"""
    steps: Annotated[
        int | None, tyro.conf.arg(metavar="N", help_behavior_hint="(default: the horizon)")
    ] = None
    """cycles per episode"""
    reference: str = REFERENCE
    """policy the gaps are measured against"""
    workers: Annotated[
        int | None, tyro.conf.arg(metavar="N", help_behavior_hint="(default: the CPUs)")
    ] = None
    """parallel jobs (1: in-process)"""
    backend: Backend = "local"
    """where the jobs run: local processes or a Ray cluster"""
    ray_address: Annotated[
        str | None, tyro.conf.arg(metavar="HOST:PORT", help_behavior_hint="(default: local)")
    ] = None
    """Ray cluster address (a local Ray instance if not given)"""
    progress: bool = True
    """show a progress bar"""
    plots: bool = True
    """write the PNGs"""
    clairvoyant: Annotated[
        bool | None,
        tyro.conf.DisallowNone,
        tyro.conf.arg(help_behavior_hint="(default: on in dynamic mode)"),
    ] = None
    """dynamic mode: the Clairvoyant schedule, its certified lower bound and each policy's
    share of the room between myopic and the bound"""
    mpc: Annotated[
        tuple[int, ...] | None,
        tyro.conf.arg(metavar="[H ...]", help_behavior_hint="(default: 2 with the bound)"),
    ] = None
    """dynamic mode: MPC horizons (perfect lookahead) to add as MPC-H<H> rows (--mpc alone:
    none)"""

    def to_args(self) -> Args:
        """The checked :class:`Args` (``ValueError`` naming the flag)."""
        from sc3env.scenario import COST_MODES

        if self.n_seeds is not None:
            seeds = tuple(seed_range(self.n_seeds, self.seed0))
        elif self.seeds is not None:
            if not self.seeds:
                raise ValueError("argument --seeds: expected at least one argument")
            seeds = self.seeds
        else:
            seeds = Args.seeds
        if self.cost_mode is not None and self.cost_mode not in COST_MODES:
            raise ValueError(
                f"argument --cost-mode: invalid choice: {self.cost_mode!r} "
                f"(choose from {', '.join(sorted(COST_MODES))})"
            )
        return Args(
            out=self.out,
            scenarios=self.scenario,
            seeds=seeds,
            schemes=self.schemes,
            agents=self.agents,
            sweep=None if self.sweep is None else Sweep.parse(self.sweep),
            overrides=tuple(_key_value(text) for text in self.overrides),
            cost_mode=self.cost_mode,
            steps=self.steps,
            reference=self.reference,
            workers=self.workers,
            backend=self.backend,
            ray_address=self.ray_address,
            progress=self.progress,
            plots=self.plots,
            clairvoyant=self.clairvoyant,
            mpc=self.mpc,
        )


def _key_value(text: str) -> tuple[str, Any]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"argument --set: want KEY=VALUE, got {text!r}")
    return name.strip(), parse_value(value)


PROG = "evaluate.py compare"
DESCRIPTION = "Run schemes and trained agents on identical channel traces and report."


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line (:class:`CliArgs`); a bad argument prints one
    line and exits 2."""
    from evaluation.cli import fail, parse

    cli = parse(CliArgs, argv, prog=PROG, description=DESCRIPTION)
    try:
        return cli.to_args()
    except ValueError as exc:
        fail(PROG, exc)


# --------------------------------------------------------------------------------------------
# Policies and jobs
# --------------------------------------------------------------------------------------------
def env_kwargs_for(args: Args, scenario: str, value: Any, policy: PolicySpec) -> dict[str, Any]:
    """The env kwargs of one run: scenario, fixed overrides, sweep value, the policy's needs."""
    kw: dict[str, Any] = {"scenario": scenario, **dict(args.overrides)}
    if args.cost_mode is not None:
        kw["cost_mode"] = args.cost_mode
    if args.sweep is not None:
        kw[args.sweep.param] = value
    kw.update(dict(policy.env_options))
    if policy.noncausal and args.steps is not None:
        # A plan over the whole horizon would not bound a run cut at ``steps``: plan that many
        # cycles (the channel trace does not depend on the horizon).
        kw["horizon"] = args.steps
    return kw


# --------------------------------------------------------------------------------------------
# Provenance
# --------------------------------------------------------------------------------------------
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
def scenario_meta(args: Args) -> dict[tuple[str, str], dict[str, Any]]:
    """Per (scenario as given, repr(value)): the scenario's ``name`` (made unique across the
    given scenarios), ``cost_mode`` and ``cpu_shared``, as the env resolves them."""
    from sc3env.scenario import Scenario

    values = args.sweep.values if args.sweep is not None else ("",)
    out: dict[tuple[str, str], dict[str, Any]] = {}
    taken: set[str] = set()
    for spec in args.scenarios:
        label = None
        for value in values:
            kw = env_kwargs_for(args, spec, value, PolicySpec("", "scheme", False))
            sc = Scenario.load(kw.pop("scenario"), **kw)
            if label is None:
                label, i = sc.name, 2
                while label in taken:
                    label, i = f"{sc.name}-{i}", i + 1
                taken.add(label)
            out[(spec, repr(value))] = {
                "name": label,
                "cost_mode": sc.cost_mode,
                "cpu_shared": bool(sc.cpu_shared),
                "time_control": sc.time_control,
            }
    return out


def _plans_here(m: dict[str, Any]) -> bool:
    """Whether the sequential schemes (Clairvoyant, MPC) run on a (scenario, value) of
    :func:`scenario_meta`: dynamic cost mode, per-loop CPUs, closed-form times."""
    return (
        m["cost_mode"] == "dynamic"
        and not m["cpu_shared"]
        and m.get("time_control", "closed_form") == "closed_form"
    )


def make_jobs(
    args: Args,
    policies: Sequence[PolicySpec],
    config_sha: str,
    version: str,
    meta: dict[tuple[str, str], dict[str, Any]] | None = None,
) -> list[Job]:
    meta = scenario_meta(args) if meta is None else meta
    values = args.sweep.values if args.sweep is not None else ("",)
    param = args.sweep.param if args.sweep is not None else ""
    jobs = []
    for scenario in args.scenarios:
        for value in values:
            here = _plans_here(meta[(scenario, repr(value))])
            for seed in args.seeds:
                for policy in policies:
                    if policy.noncausal and not here:
                        continue  # the planning references run in the dynamic mode only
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
                            cost_mode=meta[(scenario, repr(value))]["cost_mode"],
                            scenario_name=meta[(scenario, repr(value))]["name"],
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
        try:  # load once here (safe loader: no unpickling), so a bad folder is one line
            _load_agent(str(spec.path))
        except (ValueError, OSError, KeyError) as err:
            raise UsageError(f"agent {spec.path}: cannot load it: {err}") from err
        ref = gym.make(ENV_ID, **trained)
        want = (ref.observation_space.shape, ref.action_space.shape)
        ref.close()
        for scenario in args.scenarios:
            for value in values:
                env = gym.make(ENV_ID, **env_kwargs_for(args, scenario, value, spec))
                have = (env.observation_space.shape, env.action_space.shape)
                env.close()
                if have != want:
                    where = f" {args.sweep.param}={value!r}" if args.sweep else ""
                    raise UsageError(
                        f"agent {spec.path}: {spec.name} (trained on {trained}) has "
                        f"observation/action shapes {want}, but {scenario}{where} gives "
                        f"{have}; drop the agent or that scenario/value"
                    )
        notes.append(f"`{spec.name}` ({spec.path}) was trained on env kwargs `{trained}`.")


@dataclass
class Plan:
    """A validated comparison, ready to run: every configuration error is raised while
    building it (:func:`prepare`), before any job starts or any file is written."""

    args: Args
    policies: list[PolicySpec]
    config: dict[str, Any]
    sha: str
    jobs: list[Job]
    meta: dict[tuple[str, str], dict[str, Any]]
    notes: list[str]
    bound: bool = False
    """Whether the report carries the clairvoyant bound rows (dynamic mode)."""


def _planning(
    args: Args, meta: dict[tuple[str, str], dict[str, Any]], notes: list[str]
) -> tuple[bool, tuple[str, ...]]:
    """Resolve ``--clairvoyant`` and ``--mpc``: whether the bound is reported, and the
    planning schemes to add (``Clairvoyant``, ``MPC-H<h>``) beside ``args.schemes``."""
    cells = [k for k, m in meta.items() if _plans_here(m)]
    need = "cost_mode=dynamic, per-loop CPUs and time_control=closed_form"
    explicit = [s for s in args.schemes if scheme_spec(s).noncausal]
    if not cells and (args.clairvoyant or args.mpc or explicit):
        what = "--clairvoyant" if args.clairvoyant else "--mpc" if args.mpc else explicit[0]
        raise UsageError(
            f"{what}: the sequential schemes (Clairvoyant, MPC) need {need}, and no compared "
            "scenario/value has them"
        )
    bound = bool(cells) and (args.clairvoyant if args.clairvoyant is not None else True)
    if cells and len(cells) < len(meta) and (bound or args.mpc or explicit):
        where = f" {args.sweep.param}=" if args.sweep is not None else ""
        skipped = [
            spec + (where + v if where else "") for spec, v in meta if (spec, v) not in cells
        ]
        notes.append(
            f"The planning references (Clairvoyant, its bound, MPC) need {need}: they "
            "are not run on " + ", ".join(f"`{x}`" for x in skipped) + "."
        )
    horizons = args.mpc if args.mpc is not None else (DEFAULT_MPC if bound else ())
    extra = ["Clairvoyant"] if bound else []
    extra += [f"MPC-H{h}" for h in horizons]
    return bound, tuple(dict.fromkeys(e for e in extra if e not in args.schemes))


def prepare(args: Args) -> Plan:
    """Resolve and check everything (scenarios, sweep values, overrides, agents)."""
    taken: set[str] = set(args.schemes)
    policies = [scheme_spec(s) for s in args.schemes]
    for path in args.agents:
        spec = agent_spec(path, taken)
        taken.add(spec.name)
        policies.append(spec)
    notes: list[str] = []
    values = args.sweep.values if args.sweep is not None else ("",)
    config = build_config(args, policies, values)  # builds every Scenario: raises here
    meta = scenario_meta(args)
    bound, planning = _planning(args, meta, notes)
    if planning:  # after the named schemes, before the agents
        n = len(args.schemes)
        policies[n:n] = [scheme_spec(s) for s in planning]
        config["policies"] = _jsonable(list(policies))
    config["clairvoyant_bound"] = bound
    _check_agents(args, policies, notes)
    if args.sweep is not None and args.sweep.param == "cpu_hz":
        notes.append(
            "`cpu_hz` is the shared CPU pool: it changes nothing unless `cpu_mode=shared` "
            "(sweep `loop_cpu_hz` for the loops' own CPUs)."
        )
    if args.reference not in {p.name for p in policies}:
        notes.append(f"The reference `{args.reference}` is not among the policies: no gaps.")
    sha = config_hash(config)
    jobs = make_jobs(args, policies, sha, config["versions"]["sc3env"], meta)
    return Plan(args, policies, config, sha, jobs, meta, notes, bound)


def run(args: Args) -> Outcome:
    """Run every job and write every output file into ``args.out`` (as a unit).

    Ctrl-C stops the workers at once; the finished runs are written as a report marked
    partial (``outcome.config["partial"]``) unless none had finished, then it re-raises
    ``KeyboardInterrupt`` with nothing written."""
    from tqdm.auto import tqdm

    from evaluation import report

    plan = prepare(args)
    jobs = plan.jobs
    t0 = time.perf_counter()
    desc = f"compare ({args.backend}, {args.n_workers} workers)"
    with tqdm(total=len(jobs), desc=desc, unit="run", disable=not args.progress) as bar:
        if args.backend == "ray":
            results, interrupted = _run_ray(jobs, args.ray_address, args.n_workers, bar)
        else:
            results, interrupted = _run_local(jobs, args.n_workers, bar)
    if interrupted and not results:
        raise KeyboardInterrupt
    elapsed = time.perf_counter() - t0
    results.sort(key=lambda r: r.index)
    rows = [r.row for r in results]
    if plan.bound:
        rows += bound_rows(results)
    full_config = {
        **plan.config,
        "config_sha256": plan.sha,
        "git": git_state(),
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
        "partial": bool(interrupted),
        "runs_planned": len(jobs),
        "runs_finished": len(results),
        "scenario_meta": [
            {"scenario": spec, "value": value, **m} for (spec, value), m in plan.meta.items()
        ],
    }
    outcome = Outcome(rows=rows, results=results, config=full_config, notes=plan.notes)
    outcome.meta = plan.meta
    outcome.files = report.write_all(args.report_spec(), outcome)
    return outcome


def bound_rows(results: Sequence[JobResult]) -> list[dict[str, Any]]:
    """One row of kind ``bound`` (policy :data:`BOUND_POLICY`) per ``Clairvoyant`` run: the
    certified lower bound on that trace, which no policy's summed excess cost there is below.
    Not a run: the columns that have no meaning for it are None (empty in the CSV, null in
    the JSON); its LQR cost is the bound plus the run's floor. ``bound`` (a column of the
    JSON only) holds the certificate: ``cap_can_pay`` (then the bound may be loose), the
    plan's objective, the replayed cost and their relative gap to the bound."""
    out = []
    for r in results:
        if r.bound is None:
            continue
        run_row, b = r.row, r.bound
        replayed = float(run_row["summed_excess_cost"])
        value = float(b["bound"])
        row = {c: None for c in COLUMNS} | {
            k: run_row[k]
            for k in (
                "scenario",
                "param",
                "value",
                "seed",
                "n_loops",
                "steps",
                "summed_lqr_floor",
                "trace_sha",
                "config_sha256",
                "sc3env_version",
                "cost_mode",
                "scenario_name",
            )
        }
        row |= {
            "policy": BOUND_POLICY,
            "kind": "bound",
            "privileged": True,
            "role": "oracle",
            "noncausal": True,
            "summed_excess_cost": value,
            "summed_lqr_cost": value + float(run_row["summed_lqr_floor"]),
            "bound_certified": not b["cap_can_pay"],
            "bound": {
                **b,
                "replayed_excess_cost": replayed,
                "replayed_gap_rel": (replayed - value) / max(abs(replayed), 1e-300),
                "certified": not b["cap_can_pay"],
            },
        }
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    from evaluation.cli import EXIT_INTERRUPTED

    args = parse_args(argv)
    outcome = run(args)
    if outcome.config.get("partial"):
        print(
            f"interrupted: wrote the {len(outcome.results)} finished of "
            f"{outcome.config['runs_planned']} runs, marked partial, to {args.out}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    print(f"wrote the comparison ({len(outcome.results)} runs) to {args.out}")
    print(f"report: {args.out / 'summary.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
