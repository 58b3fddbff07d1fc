"""The jobs of a comparison: which policy (a scheme by name, an agent by folder) runs on
which env and seed, and running one job (in a worker process, a Ray task or in-process) into
its :class:`~evaluation.results.JobResult`. Every job of a seed sees the same channel trace
(it depends on the seed only); :class:`_TraceRecorder` records it for the check."""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from evaluation.cli import UsageError
from evaluation.results import JobResult

__all__ = ["Job", "PolicySpec", "agent_spec", "run_job", "scheme_spec"]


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
    train_env_kwargs: tuple[tuple[str, Any], ...] = ()
    """Agents: the training envs' kwargs over those (``train.py --train-env``)."""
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
        train_env_kwargs=tuple(sorted(dict(config.get("train_env_kwargs") or {}).items())),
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
