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
(``--backend ray --ray-address HOST:PORT``; ``pip install -e .[ray]``; ``docs/ray.md``:
Ray reruns a job whose worker died, each row is kept once). All columns but the timing ones
(:data:`TIMING_COLUMNS`) are deterministic: the same seeds give the same table exactly,
whatever the backend or the number of workers.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import multiprocessing
import multiprocessing.connection
import os
import platform
import re
import signal
import subprocess
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from evaluation.cli import ArgumentParser, UsageError
from evaluation.results import (
    BOUND_POLICY,
    COLUMNS,
    ROLES,
    TIMING_COLUMNS,
    TRACE_NEUTRAL_PARAMS,
    JobResult,
    Outcome,
    ReportSpec,
    Sweep,
    parse_value,
)
from sc3env.provenance import package_versions

__all__ = [
    "BOUND_POLICY",
    "COLUMNS",
    "DEFAULT_SCHEMES",
    "ROLES",
    "TIMING_COLUMNS",
    "TRACE_NEUTRAL_PARAMS",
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


def _key_value(text: str) -> tuple[str, Any]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"want KEY=VALUE, got {text!r}")
    return name.strip(), parse_value(value)


def parse_args(argv: Sequence[str] | None = None) -> Args:
    from sc3env.scenario import COST_MODES

    p = ArgumentParser(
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
    p.add_argument(
        "--cost-mode",
        choices=sorted(COST_MODES),
        default=None,
        help="cost model of every run (default: the scenario's); simulated: quantized plants",
    )
    p.add_argument("--steps", type=int, default=None, help="cycles per episode (default: horizon)")
    p.add_argument("--reference", default=REFERENCE, help="policy the gaps are measured against")
    p.add_argument("--workers", type=int, default=None, help="parallel jobs (default: CPUs)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: local)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument(
        "--clairvoyant",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="dynamic mode: the Clairvoyant schedule, its certified lower bound and each "
        "policy's share of the room between myopic and the bound (default: on in dynamic mode)",
    )
    p.add_argument(
        "--mpc",
        type=int,
        nargs="*",
        default=None,
        metavar="H",
        help="dynamic mode: MPC horizons (perfect lookahead) to add as MPC-H<H> rows "
        f"(default: {' '.join(map(str, DEFAULT_MPC))} with the clairvoyant bound; "
        "--mpc alone: none)",
    )
    ns = p.parse_args(argv)
    if ns.n_seeds is not None:
        if ns.n_seeds < 1:
            p.error(f"--n-seeds must be >= 1, got {ns.n_seeds}")
        if ns.seed0 < 0:
            p.error(f"--seed0 must be >= 0, got {ns.seed0}")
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
            clairvoyant=ns.clairvoyant,
            mpc=None if ns.mpc is None else tuple(ns.mpc),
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
    noncausal: bool = False
    """Reads future channels (the dynamic mode's planning references)."""

    @property
    def role(self) -> str:
        """``oracle`` (privileged) or ``causal`` (reads only the observation)."""
        return "oracle" if self.privileged else "causal"


_MPC_NAME = re.compile(r"MPC-H([1-9]\d*)")


def _scheme_class(name: str) -> Any:
    """The scheme class of a name: ``SCHEMES``, or ``MPC-H<h>`` for any horizon ``h``."""
    from baselines.schemes import SCHEMES

    if name in SCHEMES:
        return SCHEMES[name]
    if _MPC_NAME.fullmatch(name):
        from baselines.sequential import MPC

        return MPC
    raise KeyError(name)


def scheme_spec(name: str) -> PolicySpec:
    from baselines.sequential import MPC, Clairvoyant

    cls = _scheme_class(name)
    return PolicySpec(
        name=name,
        kind="scheme",
        privileged=bool(cls.privileged),
        env_options=tuple(sorted(cls.env_options.items())),
        noncausal=issubclass(cls, MPC | Clairvoyant),
    )


def agent_spec(path: Path, taken: set[str]) -> PolicySpec:
    """Read an agent folder's ``config.json`` (torch is imported only by the workers)."""
    files = ("model.zip", "policy.safetensors", "manifest.json")
    folder = path.parent if path.name in files else path
    if not any((folder / f).exists() for f in files[:2]):
        raise FileNotFoundError(f"agent {folder}: no model.zip or policy.safetensors in {folder}")
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError) as err:
        raise UsageError(f"agent {folder}: cannot read config.json ({err})") from err
    if not isinstance(config, dict) or not isinstance(config.get("env_kwargs", {}), dict):
        raise UsageError(f"agent {folder}: config.json must map env_kwargs to a table")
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
    cost_mode: str = ""
    scenario_name: str = ""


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

        if spec.name not in SCHEMES and _MPC_NAME.fullmatch(spec.name):
            from baselines.sequential import MPC

            h = int(spec.name[len("MPC-H") :])
            return lambda env: MPC(env, seed=job.seed, horizon=h)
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
        "cost_mode": job.cost_mode,
        "scenario_name": job.scenario_name or job.scenario,
        "role": job.policy.role,
        "noncausal": job.policy.noncausal,
        "bound_certified": None,
    }
    policy = recorders[0].policy
    if getattr(policy, "fallbacks", None) is not None:  # MPC: cycles its program failed
        row["mpc_fallbacks"] = int(policy.fallbacks)
    bound = None
    if getattr(policy, "last_bound", None) is not None:  # Clairvoyant
        lb, plan = policy.last_bound, policy.last_plan
        bound = {
            "bound": float(lb.bound),
            "cap_can_pay": bool(lb.cap_can_pay),
            "objective": float(plan.objective) if plan is not None else None,
            "solver_margin": float(lb.solver_margin),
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
        cpu_hz=res.cpu_hz,
        bound=bound,
    )


# --------------------------------------------------------------------------------------------
# Backends
# --------------------------------------------------------------------------------------------
def _worker_init() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"


_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel SIGKILL this worker when the parent dies (Linux ``prctl``), so a
    SIGKILL of compare leaves no orphans; the loop in :func:`_worker_main` also checks
    ``os.getppid()`` (other systems, and a parent that died before the ``prctl``)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(0)


def _worker_main(conn: Any, parent_pid: int) -> None:
    """A local worker: run the jobs the parent sends on ``conn`` until it sends ``None``.

    Ctrl-C goes to the whole process group: workers ignore it and the parent, which keeps
    the finished results, terminates them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_init()
    _die_with_parent(parent_pid)
    while True:
        if not conn.poll(1.0):
            if os.getppid() != parent_pid:
                return
            continue
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        try:
            conn.send(("ok", run_job(job)))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))


def _job_failed(job: Job, what: str) -> RuntimeError:
    return RuntimeError(
        f"job failed: {job.policy.name} on {job.scenario} {job.param}={job.value!r} "
        f"seed {job.seed}: {what}"
    )


def _run_local(jobs: Sequence[Job], workers: int, bar: Any) -> tuple[list[JobResult], bool]:
    """Run the jobs; returns the finished results and whether Ctrl-C cut the run short."""
    out: list[JobResult] = []
    if workers == 1 or len(jobs) == 1:
        try:
            for job in jobs:
                out.append(run_job(job))
                bar.update()
        except KeyboardInterrupt:
            return out, True
        return out, False
    ctx = multiprocessing.get_context("spawn")
    procs: list[Any] = []
    conns: list[Any] = []
    # Workers start with SIGINT blocked (the mask survives exec): a Ctrl-C during their
    # start-up neither kills them with a traceback nor is lost for the parent (it stays
    # pending here until unblocked).
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        for _ in range(min(workers, len(jobs))):
            parent_conn, child_conn = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child_conn, os.getpid()), daemon=True)
            proc.start()
            child_conn.close()
            procs.append(proc)
            conns.append(parent_conn)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
    queue = deque(jobs)
    busy: dict[Any, Job] = {}
    interrupted = False
    try:
        for conn in conns:
            if queue:
                busy[conn] = queue.popleft()
                conn.send(busy[conn])
        sentinels = {p.sentinel: conn for p, conn in zip(procs, conns, strict=True)}
        while busy:
            ready = multiprocessing.connection.wait([*busy, *sentinels])
            for item in ready:
                if item in sentinels:  # a worker exited: fatal if it died on a job
                    conn = sentinels.pop(item)
                    if conn in busy and not conn.poll():
                        raise _job_failed(busy[conn], "the worker process died")
                    continue
                if item not in busy:
                    continue
                job = busy.pop(item)
                try:
                    msg = item.recv()
                except (EOFError, OSError):
                    raise _job_failed(job, "the worker process died") from None
                if msg[0] != "ok":
                    raise _job_failed(job, f"{msg[1]}\n{msg[2]}")
                out.append(msg[1])
                bar.update()
                if queue:
                    busy[item] = queue.popleft()
                    item.send(busy[item])
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if busy or interrupted:  # Ctrl-C or a failed job: stop the others now
            for proc in procs:
                proc.terminate()
        else:
            for conn in conns:
                with contextlib.suppress(OSError):
                    conn.send(None)
        for proc in procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in conns:
            conn.close()
    return out, interrupted


RAY_MAX_RETRIES = 3
"""How many times Ray reruns a job whose worker died (a node lost, the process killed, out
of memory) before the comparison fails; a job that raises is not rerun (it would again)."""


def _ray_run_job(job: Job, agent_files: bytes | None = None) -> JobResult:
    """A Ray task: :func:`run_job`, an agent read from the folder shipped with the job (the
    nodes of a cluster need not share a filesystem)."""
    if agent_files is not None and job.policy.path is not None:
        from evaluation.ray_cluster import materialized

        local = materialized(agent_files, Path(job.policy.path).name)
        job = dataclasses.replace(job, policy=dataclasses.replace(job.policy, path=str(local)))
    return run_job(job)


def _run_ray(jobs: Sequence[Job], args: Args, bar: Any) -> tuple[list[JobResult], bool]:
    """The jobs as Ray tasks (one CPU each; Ray reruns one whose worker died, up to
    :data:`RAY_MAX_RETRIES` times); each job's result is kept once, whatever the retries."""
    from evaluation.ray_cluster import connected, pack_folder

    num_cpus = args.n_workers if args.ray_address is None else None
    with connected(args.ray_address, num_cpus) as ray:
        remote = ray.remote(num_cpus=1, max_retries=RAY_MAX_RETRIES, retry_exceptions=False)(
            _ray_run_job
        )
        agents = {
            job.policy.path: ray.put(pack_folder(Path(job.policy.path), top_level_only=True))
            for job in jobs
            if job.policy.kind == "agent" and job.policy.path is not None
        }
        pending = {remote.remote(job, agents.get(job.policy.path)): job for job in jobs}
        out: list[JobResult] = []
        seen: set[int] = set()
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as exc:
                        raise _job_failed(job, str(exc)) from exc
                    if result.index != job.index or result.index in seen:
                        raise _job_failed(job, f"Ray returned job {result.index} twice")
                    seen.add(result.index)
                    out.append(result)
                    bar.update()
        except KeyboardInterrupt:
            return out, True
        finally:
            for ref in pending:  # Ctrl-C or a failed job: stop the others now
                ray.cancel(ref, force=True)
    return out, False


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
            results, interrupted = _run_ray(jobs, args, bar)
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
