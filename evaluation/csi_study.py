"""Value of CSI: summed excess cost against the CSI delay at several user speeds.

For each speed and delay, the oracle (``JointOptimal``, which ignores the CSI settings: an
upper bound on what CSI can buy) and each causal scheme (``docs/csi.md``) run on the same
seeds, so on the same channel traces (the traces do not depend on the CSI settings), and
the gaps are paired. ``channel_models`` repeats the study per small-scale backend
(``"gauss_markov"``, ``"tdl"``: ``docs/channels.md``), one row per backend, on the same
seeds (so the same large-scale gains). :func:`run` writes ``csi_study.csv`` (one row per
backend, scheme, speed, delay and seed), ``csi_study_summary.csv`` (means, 95%
t-intervals, paired gaps to the oracle) and ``csi_study.png`` (one panel per backend and
speed).
"""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from evaluation.rollout import run_episode

__all__ = ["DEFAULT_CHANNEL_MODELS", "DEFAULT_DELAYS", "DEFAULT_SCHEMES", "DEFAULT_SPEEDS", "run"]

DEFAULT_DELAYS = (0, 1, 2, 4)
DEFAULT_SPEEDS = (1.5, 5.0, 15.0)
DEFAULT_SCHEMES = ("JointOptimal", "CertaintyEquivalent", "Predictive", "Stochastic")
DEFAULT_CHANNEL_MODELS = ("gauss_markov",)
ROW_FIELDS = (
    "channel_model",
    "scheme",
    "speed_m_per_s",
    "csi_delay",
    "seed",
    "summed_excess_cost",
)


def _interval(x: np.ndarray) -> tuple[float, float, float]:
    from scipy import stats

    m = float(np.mean(x))
    if x.size < 2:
        return m, m, m
    h = float(stats.t.ppf(0.975, x.size - 1) * np.std(x, ddof=1) / math.sqrt(x.size))
    return m, m - h, m + h


def run(
    out_dir: str | Path,
    *,
    scenario: str = "default",
    seeds: Sequence[int] = tuple(range(3_000_000, 3_000_005)),
    delays: Sequence[int] = DEFAULT_DELAYS,
    speeds: Sequence[float] = DEFAULT_SPEEDS,
    schemes: Sequence[str] = DEFAULT_SCHEMES,
    statistics: str = "estimated",
    env_overrides: dict[str, Any] | None = None,
    channel_models: Sequence[str] = DEFAULT_CHANNEL_MODELS,
    agents: Sequence[str | Path] = (),
) -> dict[str, Any]:
    """Run the study and write its CSVs and PNG into ``out_dir``; returns the summary rows.

    ``statistics`` is passed to the causal schemes (``"estimated"`` or ``"known"``);
    ``env_overrides`` (e.g. ``{"horizon": 50}``) to every env; ``channel_models`` are the
    small-scale backends (``"gauss_markov"``, ``"tdl"``), each a row of its own.
    ``agents``: trained-agent folders, each a row named by its folder (run with the
    observation options it was trained with, e.g. ``csi_history``: they never change the
    channel, so the rows stay paired with the schemes').
    """
    from baselines.schemes import SCHEMES
    from sc3env.channel import CHANNEL_MODELS

    unknown = [s for s in schemes if s not in SCHEMES]
    if unknown:
        raise ValueError(f"unknown scheme(s) {unknown}; choose from {sorted(SCHEMES)}")
    if not seeds:
        raise ValueError("seeds must not be empty")
    bad = [m for m in channel_models if m not in CHANNEL_MODELS]
    if bad or not channel_models or len(set(channel_models)) != len(channel_models):
        raise ValueError(
            f"channel_models must be distinct values of {list(CHANNEL_MODELS)}, "
            f"got {list(channel_models)}"
        )
    for d in delays:
        if isinstance(d, bool) or not isinstance(d, int | np.integer) or not 0 <= d <= 16:
            raise ValueError(f"delays must be integers in [0, 16], got {d!r}")
    policies: list[tuple[str, Any, dict[str, Any]]] = []
    for name in schemes:
        cls = SCHEMES[name]
        kw = {} if cls.privileged else {"statistics": statistics}
        policies.append((name, lambda env, cls=cls, kw=kw: cls(env, **kw), {}))
    for folder in agents:
        policies.append(_agent_policy(Path(folder)))
    names = [p[0] for p in policies]
    if len(set(names)) != len(names):
        raise ValueError(f"policy names must be distinct, got {names}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for model, speed, delay in itertools.product(channel_models, speeds, delays):
        # one block per (backend, speed, delay)
        env_kwargs = {
            "scenario": scenario,
            "speed_m_per_s": float(speed),
            "csi_delay": int(delay),
            **(env_overrides or {}),
            "channel_model": model,
        }
        for name, make, options in policies:
            for seed in seeds:
                res = run_episode(make, {**env_kwargs, **options}, int(seed))
                rows.append(
                    {
                        "channel_model": model,
                        "scheme": name,
                        "speed_m_per_s": float(speed),
                        "csi_delay": int(delay),
                        "seed": int(seed),
                        "summed_excess_cost": res.summed_excess_cost,
                    }
                )
    with open(out / "csi_study.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=ROW_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    summary = _summarize(rows, names, speeds, delays, channel_models)
    with open(out / "csi_study_summary.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(summary[0]))
        writer.writeheader()
        writer.writerows(summary)
    _plot(
        out / "csi_study.png",
        summary,
        names,
        speeds,
        scenario,
        statistics,
        len(seeds),
        channel_models,
    )
    return {"rows": rows, "summary": summary}


OBSERVATION_OPTIONS = ("csi_history", "csi_age_feature")
"""Env options an agent brings along: they shape its observation, never the channel."""


def _agent_policy(folder: Path) -> tuple[str, Any, dict[str, Any]]:
    """``(name, make_policy, env options)`` of a trained-agent folder."""
    import json

    from agents import load_agent

    config = json.loads((folder / "config.json").read_text())
    trained = dict(config.get("env_kwargs", {}))
    options = {k: trained[k] for k in OBSERVATION_OPTIONS if k in trained}
    agent = load_agent(folder)
    return f"agent:{folder.name}", lambda env: agent.for_env(env), options


def _summarize(
    rows: list[dict], schemes, speeds, delays, models=DEFAULT_CHANNEL_MODELS
) -> list[dict[str, Any]]:
    def costs(name: str, speed: float, delay: int) -> np.ndarray:
        sel = [
            r
            for r in rows
            if r["scheme"] == name
            and r["speed_m_per_s"] == speed
            and r["csi_delay"] == delay
            and r["channel_model"] == model
        ]
        sel.sort(key=lambda r: r["seed"])
        return np.array([r["summed_excess_cost"] for r in sel])

    out = []
    for model, speed, delay in itertools.product(models, speeds, delays):
        # one block per (backend, speed, delay); gaps paired within it
        ref = costs("JointOptimal", speed, delay) if "JointOptimal" in schemes else None
        for name in schemes:
            x = costs(name, speed, delay)
            m, lo, hi = _interval(x)
            row = {
                "channel_model": model,
                "scheme": name,
                "speed_m_per_s": speed,
                "csi_delay": delay,
                "mean": m,
                "ci_low": lo,
                "ci_high": hi,
            }
            if ref is not None:
                g, glo, ghi = _interval(100.0 * (x - ref) / ref.mean())
                row.update(gap_pct=g, gap_ci_low=glo, gap_ci_high=ghi)
            out.append(row)
    return out


def _plot(
    path: Path,
    summary,
    schemes,
    speeds,
    scenario,
    statistics,
    n_seeds,
    models=DEFAULT_CHANNEL_MODELS,
) -> None:
    from evaluation.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(
        len(models), len(speeds), figsize=(4.2 * len(speeds), 3.6 * len(models)), squeeze=False
    )
    for (i, model), (j, speed) in itertools.product(enumerate(models), enumerate(speeds)):
        ax = axes[i][j]
        for name in schemes:
            pts = [
                r
                for r in summary
                if r["scheme"] == name
                and r["speed_m_per_s"] == speed
                and r["channel_model"] == model
            ]
            d = [r["csi_delay"] for r in pts]
            m = np.array([r["mean"] for r in pts])
            lo = np.array([r["ci_low"] for r in pts])
            hi = np.array([r["ci_high"] for r in pts])
            label = name + (" (oracle)" if name == "JointOptimal" else "")
            ax.plot(d, m, marker="o", label=label)
            ax.fill_between(d, lo, hi, alpha=0.15)
        ax.set_title(f"{speed:g} m/s" + (f", {model}" if len(models) > 1 else ""))
        ax.set_xlabel("CSI delay (cycles)")
        ax.set_yscale("log")
    for row in axes:
        row[0].set_ylabel("summed excess cost")
    axes[0][-1].legend()
    fig.suptitle(
        f"value of CSI: {scenario}, {n_seeds} seeds, causal statistics {statistics}", fontsize=10
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``evaluate.py csi`` (one flag per field, its docstring the help)."""

    out: str
    """output folder"""
    scenario: str = "default"
    """preset name or scenario file"""
    seed0: int = 3_000_000
    """first held-out seed"""
    n_seeds: int = 5
    """number of seeds"""
    delays: str = ",".join(map(str, DEFAULT_DELAYS))
    """CSI delays, comma separated"""
    speeds: str = ",".join(map(str, DEFAULT_SPEEDS))
    """speeds, m/s, comma separated"""
    schemes: tuple[str, ...] = tuple(DEFAULT_SCHEMES)
    """scheme names"""
    statistics: Literal["estimated", "known"] = "estimated"
    """causal channel statistics: estimated from the trace, or known"""
    agents: tuple[str, ...] = ()
    """trained-agent folders (a row each)"""
    horizon: Annotated[int | None, tyro.conf.arg(metavar="INT")] = None
    """cycles per episode"""
    channel_models: str = ",".join(DEFAULT_CHANNEL_MODELS)
    """small-scale backends, a row each: gauss_markov,tdl (tdl: the sionna extra)"""


def main(argv: Sequence[str] | None = None) -> int:
    """``python evaluate.py csi --out DIR [--n-seeds 5] [--horizon 200] ...``."""
    from evaluation.cli import parse, seed_range

    a = parse(
        CliArgs,
        argv,
        prog="evaluate.py csi",
        description="Value of CSI: summed excess cost vs CSI delay at several speeds.",
    )
    seeds = seed_range(a.n_seeds, a.seed0)
    if a.horizon is not None and a.horizon < 1:
        raise ValueError(f"--horizon must be >= 1, got {a.horizon}")
    run(
        a.out,
        scenario=a.scenario,
        seeds=seeds,
        delays=[int(d) for d in a.delays.split(",") if d.strip()],
        speeds=[float(v) for v in a.speeds.split(",") if v.strip()],
        schemes=list(a.schemes),
        statistics=a.statistics,
        env_overrides=None if a.horizon is None else {"horizon": a.horizon},
        channel_models=[m.strip() for m in a.channel_models.split(",") if m.strip()],
        agents=list(a.agents),
    )
    print(f"Value-of-CSI study written to {a.out} (csi_study.csv, csi_study_summary.csv, .png)")
    return 0
