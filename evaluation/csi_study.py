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
from pathlib import Path
from typing import Any

import numpy as np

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
) -> dict[str, Any]:
    """Run the study and write its CSVs and PNG into ``out_dir``; returns the summary rows.

    ``statistics`` is passed to the causal schemes (``"estimated"`` or ``"known"``);
    ``env_overrides`` (e.g. ``{"horizon": 50}``) to every env; ``channel_models`` are the
    small-scale backends (``"gauss_markov"``, ``"tdl"``), each a row of its own.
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
        for name in schemes:
            cls = SCHEMES[name]
            kw = {} if cls.privileged else {"statistics": statistics}

            def make(env: Any, cls: Any = cls, kw: dict = kw) -> Any:
                return cls(env, **kw)

            for seed in seeds:
                res = run_episode(make, env_kwargs, int(seed))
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
    summary = _summarize(rows, schemes, speeds, delays, channel_models)
    with open(out / "csi_study_summary.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(summary[0]))
        writer.writeheader()
        writer.writerows(summary)
    _plot(
        out / "csi_study.png",
        summary,
        schemes,
        speeds,
        scenario,
        statistics,
        len(seeds),
        channel_models,
    )
    return {"rows": rows, "summary": summary}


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


def main(argv: Sequence[str] | None = None) -> int:
    """``python evaluate.py csi --out DIR [--n-seeds 5] [--horizon 200] ...``."""
    from evaluation.cli import ArgumentParser

    p = ArgumentParser(
        prog="evaluate.py csi",
        description="Value of CSI: summed excess cost vs CSI delay at several speeds.",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--scenario", default="default", help="preset name or scenario file")
    p.add_argument("--seed0", type=int, default=3_000_000, help="first held-out seed")
    p.add_argument("--n-seeds", type=int, default=5, help="number of seeds")
    p.add_argument("--delays", default=",".join(map(str, DEFAULT_DELAYS)), help="CSI delays")
    p.add_argument("--speeds", default=",".join(map(str, DEFAULT_SPEEDS)), help="speeds, m/s")
    p.add_argument("--schemes", nargs="*", default=list(DEFAULT_SCHEMES), help="scheme names")
    p.add_argument("--statistics", default="estimated", choices=("estimated", "known"))
    p.add_argument("--horizon", type=int, default=None, help="cycles per episode")
    p.add_argument(
        "--channel-models",
        default=",".join(DEFAULT_CHANNEL_MODELS),
        help="small-scale backends, a row each: gauss_markov,tdl (tdl: the sionna extra)",
    )
    a = p.parse_args(argv)
    if a.n_seeds < 1 or a.seed0 < 0:
        raise ValueError("--n-seeds must be >= 1 and --seed0 >= 0")
    if a.horizon is not None and a.horizon < 1:
        raise ValueError(f"--horizon must be >= 1, got {a.horizon}")
    run(
        a.out,
        scenario=a.scenario,
        seeds=range(a.seed0, a.seed0 + a.n_seeds),
        delays=[int(d) for d in a.delays.split(",") if d.strip()],
        speeds=[float(v) for v in a.speeds.split(",") if v.strip()],
        schemes=a.schemes,
        statistics=a.statistics,
        env_overrides=None if a.horizon is None else {"horizon": a.horizon},
        channel_models=[m.strip() for m in a.channel_models.split(",") if m.strip()],
    )
    print(f"Value-of-CSI study written to {a.out} (csi_study.csv, csi_study_summary.csv, .png)")
    return 0
