"""How much planning can gain in the dynamic cost mode: myopic, MPC, clairvoyant, agents.

:func:`run` plays, on the same seeds (so on the same channel traces), the myopic
:class:`~baselines.schemes.JointOptimal`, :class:`~baselines.sequential.MPC` with perfect
lookahead for each horizon ``H``, the :class:`~baselines.sequential.Clairvoyant` schedule
(replayed in the env) and any trained agents, and computes on every trace the certified
lower bound of :func:`~baselines.sequential.lagrangian_bound`. MPC and the clairvoyant rows
are privileged and non-causal (they read the future channel): references, not policies.

Reported per policy: the mean over seeds of the summed excess cost per cycle with a 95%
t-interval, the paired gap to the myopic optimum (mean over seeds of
``100 (c - c_myopic) / c_myopic`` with its t-interval) and the share of the room between
the myopic cost and the bound that the policy takes, ``(c_myopic - c) / (c_myopic - bound)``
(pooled over seeds, with the paired delta-method half-width ``share_ci`` of
:func:`evaluation.report.share_of_room`, NaN where the room's own interval reaches 0; the
same share as ``evaluate.py compare`` reports in the dynamic mode). Files:
``results.csv`` (one row per policy and seed), ``results.json`` (rows, summary,
configuration; strict JSON: NaN as null), ``summary.md`` and ``sequential.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
from scipy import stats

from baselines.schemes import JointOptimal
from baselines.sequential import MPC, Clairvoyant
from evaluation.report import dumps_json, share_of_room
from evaluation.rollout import run_episode

__all__ = ["BOUND", "CLAIRVOYANT", "MYOPIC", "mpc_name", "run", "summarize"]

MYOPIC = "JointOptimal (myopic)"
CLAIRVOYANT = "Clairvoyant (replayed)"
BOUND = "Clairvoyant bound"


def mpc_name(horizon: int) -> str:
    return f"MPC H={horizon}"


def _t_interval(x: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(x, dtype=float)
    if a.size < 2:
        return float(a.mean()), math.nan
    half = stats.t.ppf(0.975, a.size - 1) * a.std(ddof=1) / math.sqrt(a.size)
    return float(a.mean()), float(half)


def summarize(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-policy statistics of :func:`run`'s rows (paired with the myopic rows by seed)."""
    by: dict[str, dict[int, float]] = {}
    for r in rows:
        by.setdefault(r["policy"], {})[int(r["seed"])] = float(r["cost"])
    if MYOPIC not in by or BOUND not in by:
        raise ValueError("rows must hold the myopic and the bound rows")
    ref, bound = by[MYOPIC], by[BOUND]
    out = []
    for name, costs in by.items():
        seeds = sorted(costs)
        c = np.array([costs[s] for s in seeds])
        m = np.array([ref[s] for s in seeds])
        b = np.array([bound[s] for s in seeds])
        mean, half = _t_interval(c)
        gap, gap_half = _t_interval(100.0 * (c - m) / m)
        share, share_half = share_of_room(c, m, b)
        out.append(
            {
                "policy": name,
                "n_seeds": len(seeds),
                "cost": mean,
                "cost_ci": half,
                "gap_to_myopic_pct": gap,
                "gap_ci_pct": gap_half,
                "share_of_room": share,
                "share_ci": share_half,
            }
        )
    return out


def _fmt(x: float, digits: int = 4) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}g}"


def _summary_md(
    scenario: str,
    seeds: Sequence[int],
    stats_rows: list[dict[str, Any]],
    rows: Sequence[dict[str, Any]],
    config: dict[str, Any],
) -> str:
    lines = [
        f"# Planning in the dynamic cost mode: `{scenario}`",
        "",
        f"{len(seeds)} seeds ({seeds[0]}..{seeds[-1]}), the same channel traces for every row; "
        "cost = summed excess cost per cycle (mean over cycles and seeds, 95% t-interval); "
        "gap = paired per-seed gap to the myopic JointOptimal; share = part of the room "
        "between the myopic cost and the clairvoyant bound that the row takes.",
        "",
        "MPC and the clairvoyant rows are privileged and **non-causal** (perfect knowledge of "
        "the future channel): references, not deployable policies. The bound holds for every "
        "policy on each trace, the env's state cap included.",
        "",
        "| policy | cost | gap to myopic | share of room |",
        "| --- | --: | --: | --: |",
    ]
    for s in stats_rows:
        lines.append(
            f"| {s['policy']} | {_fmt(s['cost'])} ± {_fmt(s['cost_ci'], 2)} | "
            f"{s['gap_to_myopic_pct']:+.2f}% ± {_fmt(s['gap_ci_pct'], 2)} | "
            f"{_fmt(s['share_of_room'], 3)}"
            + (f" ± {_fmt(s['share_ci'], 2)}" if math.isfinite(s["share_ci"]) else "")
            + " |"
        )
    gaps = [r for r in rows if r["policy"] == CLAIRVOYANT]
    if gaps:
        worst = max(r["bound_gap_rel"] for r in gaps)
        capped = sum(bool(r["cap_can_pay"]) for r in gaps)
        lines += [
            "",
            f"Replayed clairvoyant schedule vs the bound: largest relative gap {worst:.2e}; "
            f"traces where reaching the cap could pay (bound then looser): {capped} of "
            f"{len(gaps)}.",
        ]
    lines += ["", "Configuration:", "", "```json", json.dumps(config, indent=1), "```", ""]
    return "\n".join(lines)


def _plot(path: Path, scenario: str, stats_rows: list[dict[str, Any]]) -> None:
    from evaluation.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 0.5 * len(stats_rows) + 1.5))
    names = [s["policy"] for s in stats_rows]
    gaps = [s["gap_to_myopic_pct"] for s in stats_rows]
    err = [0.0 if not math.isfinite(s["gap_ci_pct"]) else s["gap_ci_pct"] for s in stats_rows]
    y = np.arange(len(names))
    ax.barh(y, gaps, xerr=err, color="tab:blue", alpha=0.8, capsize=3)
    ax.set_yticks(y, names)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.invert_yaxis()
    ax.set_xlabel("paired gap to the myopic JointOptimal (%)")
    ax.set_title(f"{scenario}, dynamic cost: what planning gains", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(
    out_dir: str | Path,
    scenario: str = "default",
    seeds: Sequence[int] = tuple(range(3_000_000, 3_000_005)),
    *,
    horizons: Sequence[int] = (2, 5),
    agents: Sequence[str | Path] = (),
    n_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    log: Callable[[str], None] | None = print,
) -> list[dict[str, Any]]:
    """Write the planning table of ``scenario`` (dynamic cost mode) to ``out_dir``.

    ``agents``: trained-agent folders (:func:`agents.load_agent`). ``n_steps``: the episode
    length (default: the scenario's horizon; the clairvoyant plans exactly that many
    cycles). Returns the per-policy statistics of :func:`summarize`.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    if any(isinstance(h, bool) or int(h) != h or h < 1 for h in horizons):
        raise ValueError(f"horizons must be integers >= 1, got {list(horizons)}")
    kwargs = {"scenario": scenario, **(env_kwargs or {}), "cost_mode": "dynamic"}
    if n_steps is not None:
        if int(n_steps) < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps!r}")
        kwargs["horizon"] = int(n_steps)
    loaded = []
    for path in agents:
        from agents import load_agent

        loaded.append((f"agent {Path(path).name}", load_agent(path)))

    policies: list[tuple[str, Callable[[Any], Any]]] = [(MYOPIC, JointOptimal)]
    for h in horizons:
        policies.append((mpc_name(int(h)), lambda env, h=int(h): MPC(env, horizon=h)))
    for name, agent in loaded:
        policies.append((name, lambda env, a=agent: a.for_env(env) if hasattr(a, "for_env") else a))

    rows: list[dict[str, Any]] = []
    for seed in seeds:
        for name, factory in policies:
            made: list[Any] = []

            def track(env: Any, factory: Callable[[Any], Any] = factory, made: list = made) -> Any:
                made.append(factory(env))
                return made[-1]

            t0 = time.perf_counter()
            res = run_episode(track, kwargs, seed)
            rows.append(
                {
                    "policy": name,
                    "seed": seed,
                    "cost": res.summed_excess_cost,
                    "wall_s": time.perf_counter() - t0,
                    # MPC: cycles whose program failed numerically (see MPC.fallbacks).
                    "fallbacks": getattr(made[0], "fallbacks", None),
                }
            )
        holder: dict[str, Clairvoyant] = {}

        def clairvoyant(env: Any, holder: dict[str, Clairvoyant] = holder) -> Clairvoyant:
            holder["p"] = Clairvoyant(env)
            return holder["p"]

        t0 = time.perf_counter()
        res = run_episode(clairvoyant, kwargs, seed)
        plan, bound = holder["p"].last_plan, holder["p"].last_bound
        assert plan is not None and bound is not None
        cost = res.summed_excess_cost
        rows.append(
            {
                "policy": CLAIRVOYANT,
                "seed": seed,
                "cost": cost,
                "wall_s": time.perf_counter() - t0,
                "objective": plan.objective,
                "bound": bound.bound,
                "bound_gap_rel": (cost - bound.bound) / max(cost, 1e-300),
                "cap_can_pay": bound.cap_can_pay,
            }
        )
        rows.append({"policy": BOUND, "seed": seed, "cost": bound.bound, "wall_s": 0.0})
        if log is not None:
            got = {r["policy"]: r["cost"] for r in rows if r["seed"] == seed}
            log(f"seed {seed}: " + ", ".join(f"{k} {v:.5g}" for k, v in got.items()))

    summary = summarize(rows)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = {
        "scenario": scenario,
        "env_kwargs": kwargs,
        "seeds": seeds,
        "horizons": [int(h) for h in horizons],
        "agents": [str(a) for a in agents],
    }
    columns = [
        "policy",
        "seed",
        "cost",
        "objective",
        "bound",
        "bound_gap_rel",
        "cap_can_pay",
        "wall_s",
        "fallbacks",
    ]
    with (out / "results.csv").open("w") as fh:
        fh.write(",".join(columns) + "\n")
        for r in rows:
            fh.write(",".join("" if r.get(c) is None else str(r.get(c)) for c in columns) + "\n")
    (out / "results.json").write_text(
        dumps_json({"config": config, "summary": summary, "rows": rows}, indent=1)
    )
    (out / "summary.md").write_text(_summary_md(scenario, seeds, summary, rows, config))
    _plot(out / "sequential.png", scenario, summary)
    return summary


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``evaluate.py sequential`` (one flag per field, its docstring the
    help)."""

    out: str
    """output folder"""
    scenario: str = "vehicular"
    """preset name or scenario file"""
    seed0: int = 3_000_000
    """first held-out seed"""
    n_seeds: int = 5
    """number of seeds"""
    horizons: str = "2,5"
    """MPC horizons, comma separated"""
    agents: tuple[str, ...] = ()
    """trained-agent folders"""
    n_steps: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: horizon)")
    ] = None
    """cycles per episode"""


def main(argv: Sequence[str] | None = None) -> int:
    """``python evaluate.py sequential --out DIR [--scenario vehicular] ...``."""
    from evaluation.cli import parse, seed_range

    a = parse(
        CliArgs,
        argv,
        prog="evaluate.py sequential",
        description="Dynamic mode: myopic JointOptimal, MPC and the clairvoyant bound.",
    )
    seeds = seed_range(a.n_seeds, a.seed0)
    horizons = [int(h) for h in a.horizons.split(",") if h.strip()]
    run(
        a.out,
        a.scenario,
        seeds,
        horizons=horizons,
        agents=list(a.agents),
        n_steps=a.n_steps,
    )
    print(f"Planning table written to {a.out} (summary.md, results.csv, sequential.png)")
    return 0
