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

This module is the driver (one concept: the plan of jobs, provenance, running the plan and
handing its results to the report). The rooms around it: :mod:`evaluation.compare_options`
(the options and the command line), :mod:`evaluation.jobs`
(policies and one job), :mod:`evaluation.backends` (the process pool and Ray),
:mod:`evaluation.results` (the table's columns and result types, what the report reads) and
:mod:`evaluation.report` (the report, written from results only).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.backends import RAY_MAX_RETRIES, _run_local, _run_ray
from evaluation.cli import UsageError
from evaluation.compare_options import (
    DEFAULT_MPC,
    DEFAULT_SCHEMES,
    Args,
    CliArgs,
    parse_args,
)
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
    CELL_COLUMNS,
    COLUMNS,
    MYOPIC,
    ROLES,
    TIMING_COLUMNS,
    TRACE_NEUTRAL_PARAMS,
    JobResult,
    Outcome,
    Sweep,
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
        wider = (
            f" (its training envs with `{dict(spec.train_env_kwargs)}` over them)"
            if spec.train_env_kwargs
            else ""
        )
        notes.append(f"`{spec.name}` ({spec.path}) was trained on env kwargs `{trained}`{wider}.")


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
                *CELL_COLUMNS,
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
