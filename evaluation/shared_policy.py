"""Score the shipped parameter-shared policy against JointOptimal and PerLoopOptimal.

``run(out_dir, ...)``: on held-out seeds (never used in training), every policy on the same
channel traces (``reset(seed)``; common random numbers), at several K (resized ``default``
cells, 50 kHz per loop) and over a bandwidth sweep at one K, without retraining. Writes
``results.csv`` (one row per cell, policy and seed), ``results.json`` (rows, table, config),
``summary.md`` (the table with 95% intervals and paired gaps) and ``shared_policy.png``.

CLI: ``python -m evaluation.shared_policy --out results/shared_policy``.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from agents.shared import load_shared_agent
from baselines.schemes import JointOptimal, PerLoopOptimal
from evaluation.report import dumps_json, paired_gap, positive_ci
from evaluation.rollout import run_episode
from sc3env.provenance import git_commit, package_versions

__all__ = [
    "DEFAULT_AGENT",
    "DEFAULT_KS",
    "DEFAULT_SEEDS",
    "POLICIES",
    "main",
    "plot_learning_curve",
    "run",
]

DEFAULT_AGENT = Path(__file__).resolve().parent.parent / "agents" / "trained" / "ppo_shared_k248"
DEFAULT_KS = (4, 12, 16, 32)
DEFAULT_SEEDS = tuple(range(3_000_000, 3_000_020))
DEFAULT_SWEEP = (100e3, 200e3, 400e3)
POLICIES = ("JointOptimal", "SharedPPO", "PerLoopOptimal")
REFERENCE = "JointOptimal"


def _cells(ks: Sequence[int], sweep_k: int, bandwidths: Sequence[float]) -> list[dict[str, Any]]:
    cells = [{"group": "K", "n_loops": int(k), "bandwidth_hz": None} for k in ks]
    cells += [
        {"group": "bandwidth", "n_loops": int(sweep_k), "bandwidth_hz": float(b)}
        for b in bandwidths
    ]
    return cells


def _env_kwargs(cell: dict[str, Any], scenario: str) -> dict[str, Any]:
    kw: dict[str, Any] = {"scenario": scenario, "n_loops": cell["n_loops"]}
    if cell["bandwidth_hz"] is not None:
        kw["bandwidth_hz"] = cell["bandwidth_hz"]
    return kw


def run(
    out_dir: str | Path,
    *,
    agent_dir: str | Path = DEFAULT_AGENT,
    ks: Sequence[int] = DEFAULT_KS,
    seeds: Sequence[int] = DEFAULT_SEEDS,
    sweep_k: int = 4,
    bandwidths: Sequence[float] = DEFAULT_SWEEP,
    scenario: str = "default",
    n_steps: int | None = None,
) -> dict[str, Any]:
    """Score the shared policy at every K of ``ks`` and at ``sweep_k`` over ``bandwidths``
    (Hz), on ``seeds``; returns what ``results.json`` holds."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    if not ks and not bandwidths:
        raise ValueError("give at least one K or one bandwidth")
    if any(int(k) < 1 for k in ks) or any(not float(b) > 0 for b in bandwidths):
        raise ValueError(f"K must be >= 1 and bandwidths > 0, got {list(ks)}, {list(bandwidths)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    agent = load_shared_agent(agent_dir)
    factories = {
        "JointOptimal": JointOptimal,
        "PerLoopOptimal": PerLoopOptimal,
        "SharedPPO": agent.for_env,
    }
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    done: dict[tuple[int, float, str, int], dict[str, Any]] = {}  # a cell in both sweeps runs once
    for cell in _cells(ks, sweep_k, bandwidths):
        kw = _env_kwargs(cell, scenario)
        bw = _bandwidth(kw)
        for name in POLICIES:
            for seed in seeds:
                key = (cell["n_loops"], bw, name, seed)
                if key not in done:
                    res = run_episode(factories[name], kw, seed, n_steps=n_steps)
                    cost = res.summed_excess_cost
                    if not math.isfinite(cost):
                        raise ValueError(f"{name} gave a non-finite cost on seed {seed} ({kw})")
                    done[key] = {
                        "summed_excess_cost": cost,
                        "unstable_fraction": res.unstable_fraction,
                        "decision_ms": 1e3 * float(np.mean(res.decision_time_s)),
                    }
                rows.append(
                    {
                        "group": cell["group"],
                        "n_loops": cell["n_loops"],
                        "bandwidth_hz": bw,
                        "policy": name,
                        "seed": seed,
                        **done[key],
                    }
                )
    table = _table(rows)
    result = {
        "agent": str(agent_dir),
        "agent_config": {k: v for k, v in agent.config.items() if k != "learning_curve"},
        "scenario": scenario,
        "seeds": seeds,
        "n_steps": n_steps,
        "table": table,
        "rows": rows,
        "wall_s": round(time.perf_counter() - t0, 1),
        "versions": package_versions(),
        "git_commit": git_commit(),
    }
    _write_csv(out / "results.csv", rows)
    (out / "results.json").write_text(dumps_json(result) + "\n")
    (out / "summary.md").write_text(_summary(result))
    _plot(out / "shared_policy.png", table)
    return result


def _bandwidth(kw: dict[str, Any]) -> float:
    from sc3env.scenario import Scenario

    return float(
        Scenario.load(
            kw["scenario"], **{k: v for k, v in kw.items() if k != "scenario"}
        ).bandwidth_hz
    )


def _table(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per cell: each policy's mean [95% CI] and its paired gap to JointOptimal."""
    keys = sorted({(r["group"], r["n_loops"], r["bandwidth_hz"]) for r in rows}, key=_order)
    out = []
    for group, k, b in keys:
        sel = [r for r in rows if (r["group"], r["n_loops"], r["bandwidth_hz"]) == (group, k, b)]
        by = {
            p: sorted((r for r in sel if r["policy"] == p), key=lambda r: r["seed"])
            for p in POLICIES
        }
        ref = np.array([r["summed_excess_cost"] for r in by[REFERENCE]])
        entry: dict[str, Any] = {"group": group, "n_loops": k, "bandwidth_hz": b}
        for p in POLICIES:
            c = np.array([r["summed_excess_cost"] for r in by[p]])
            if [r["seed"] for r in by[p]] != [r["seed"] for r in by[REFERENCE]]:
                raise ValueError(f"{p}: seeds differ from {REFERENCE}'s (not paired)")
            m, lo, hi = positive_ci(c)
            g, h = paired_gap(c, ref)
            entry[p] = {
                "mean": m,
                "ci": [lo, hi],
                "gap_pct_of_means": 100.0 * (c.mean() / ref.mean() - 1.0),
                "gap_pct_paired": g,
                "gap_pct_paired_halfwidth": h,
                "wins_vs_reference": int(np.sum(c < ref)),
            }
        out.append(entry)
    return out


def _order(key: tuple[str, int, float]) -> tuple[int, float, float]:
    return (0 if key[0] == "K" else 1, key[1], key[2])


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    cols = list(rows[0])
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)


def _fmt(x: float) -> str:
    return f"{x:.3g}" if math.isfinite(x) else "n/a"


def _summary(result: dict[str, Any]) -> str:
    seeds = result["seeds"]
    cfg = result["agent_config"]
    lines = [
        "# Parameter-shared PPO vs JointOptimal (held-out seeds, paired)",
        "",
        f"Agent `{Path(result['agent']).name}`: one policy for every loop, trained on "
        f"resized `{cfg.get('scenario', 'default')}` cells of K in "
        f"{sorted({c[0] for c in cfg.get('cells', [])})} ({cfg.get('timesteps', '?')} loop-steps), "
        "scored here without retraining. "
        f"Seeds {seeds[0]}..{seeds[-1]} ({len(seeds)}; never used in training), the same channel "
        "traces for every policy, "
        f"{result['n_steps'] or 'the horizon of'} cycles per episode. "
        "Cost: summed excess LQR cost (sum over loops, mean over "
        "cycles, mean over episodes), with a 95% interval. Gap: paired per-seed "
        "`100 (c - c_opt) / c_opt`, mean +- 95% t half-width; `of means`: the ratio of the "
        "means. `wins`: episodes where the policy beats JointOptimal (an oracle on the true "
        "channel, exact per cycle).",
        "",
        "| cell | K | B (kHz) | JointOptimal | SharedPPO | gap SharedPPO | (of means) | "
        "PerLoopOptimal | gap PerLoopOptimal | wins |",
        "|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    for e in result["table"]:
        j, s, p = e["JointOptimal"], e["SharedPPO"], e["PerLoopOptimal"]
        label = "K sweep" if e["group"] == "K" else "bandwidth sweep"

        def ci(d: dict[str, Any]) -> str:
            return f"{_fmt(d['mean'])} [{_fmt(d['ci'][0])}, {_fmt(d['ci'][1])}]"

        def gap(d: dict[str, Any]) -> str:
            return f"{d['gap_pct_paired']:+.2f}% +- {d['gap_pct_paired_halfwidth']:.2f}"

        lines.append(
            f"| {label} | {e['n_loops']} | {e['bandwidth_hz'] / 1e3:g} | {ci(j)} | {ci(s)} | "
            f"{gap(s)} | {s['gap_pct_of_means']:+.2f}% | {ci(p)} | {gap(p)} | "
            f"{s['wins_vs_reference']}/{len(seeds)} |"
        )
    lines += ["", f"Wall time {result['wall_s']} s; commit `{result['git_commit']}`.", ""]
    return "\n".join(lines)


def _plot(path: Path, table: Sequence[dict[str, Any]]) -> None:
    from evaluation.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    for ax, group, xkey, xlabel in (
        (axes[0], "K", "n_loops", "K (loops; 50 kHz per loop)"),
        (axes[1], "bandwidth", "bandwidth_hz", "cell bandwidth (kHz), K = {k}"),
    ):
        sel = [e for e in table if e["group"] == group]
        if not sel:
            ax.set_visible(False)
            continue
        xlabel = xlabel.format(k=sel[0]["n_loops"])
        x = np.array([e[xkey] for e in sel], dtype=float)
        if xkey == "bandwidth_hz":
            x = x / 1e3
        for p, marker in (("SharedPPO", "o"), ("PerLoopOptimal", "s")):
            g = np.array([e[p]["gap_pct_paired"] for e in sel])
            h = np.array([e[p]["gap_pct_paired_halfwidth"] for e in sel])
            ax.errorbar(x, g, yerr=h, marker=marker, capsize=3, label=p)
        ax.axhline(5.0, color="gray", ls="--", lw=0.8, label="5% goal")
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_xscale("log", base=2)
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(bottom=-0.5)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("gap to JointOptimal (%)")
    axes[0].legend(loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_learning_curve(agent_dir: str | Path, path: str | Path | None = None) -> Path:
    """The training curve of a shared agent (``shared_policy.json``'s ``learning_curve``: mean env
    reward per cell-episode finished in each rollout) as a PNG (default: in the folder)."""
    folder = Path(agent_dir)
    cfg = load_shared_agent(folder).config
    curve = np.asarray(cfg.get("learning_curve") or [], dtype=float)
    if curve.size == 0:
        raise ValueError(f"{folder}: shared_policy.json has no learning_curve")
    from evaluation.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 3.4))
    ax.plot(curve[:, 0], -curve[:, 1], marker=".")
    ax.set_yscale("log")
    ax.set_xlabel("loop-steps")
    ax.set_ylabel("mean excess per loop (training cells)")
    ax.set_title(f"{folder.name}: K in {sorted({c[0] for c in cfg.get('cells', [])})}")
    fig.tight_layout()
    out = Path(path) if path is not None else folder / "learning_curve.png"
    fig.savefig(out)
    plt.close(fig)
    return out


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``evaluate.py shared-policy`` (one flag per field, its docstring
    the help)."""

    out: str
    """output folder"""
    agent: str = str(DEFAULT_AGENT)
    """the shared agent's folder"""
    ks: str = ",".join(map(str, DEFAULT_KS))
    """numbers of loops K to score, comma separated"""
    seed0: int = DEFAULT_SEEDS[0]
    """first held-out seed"""
    n_seeds: int = len(DEFAULT_SEEDS)
    """number of seeds"""
    bandwidths: str = ",".join(f"{b:g}" for b in DEFAULT_SWEEP)
    """bandwidths of the sweep, Hz, comma separated"""
    sweep_k: int = 4
    """K of the bandwidth sweep"""
    n_steps: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: horizon)")
    ] = None
    """cycles per episode"""


def main(argv: Sequence[str] | None = None) -> None:
    from evaluation.cli import parse, seed_range

    args = parse(
        CliArgs,
        argv,
        prog="evaluate.py shared-policy",
        description="Score the shared policy against JointOptimal.",
    )
    ks = [int(x) for x in args.ks.split(",") if x]
    bws = [float(x) for x in args.bandwidths.split(",") if x]
    res = run(
        args.out,
        agent_dir=args.agent,
        ks=ks,
        seeds=seed_range(args.n_seeds, args.seed0),
        sweep_k=args.sweep_k,
        bandwidths=bws,
        n_steps=args.n_steps,
    )
    print(Path(args.out) / "summary.md")
    for e in res["table"]:
        s = e["SharedPPO"]
        print(
            f"{e['group']} K={e['n_loops']} B={e['bandwidth_hz'] / 1e3:g}kHz "
            f"gap={s['gap_pct_paired']:+.2f}%+-{s['gap_pct_paired_halfwidth']:.2f} "
            f"PLO={e['PerLoopOptimal']['gap_pct_paired']:+.1f}%"
        )


if __name__ == "__main__":
    main()
