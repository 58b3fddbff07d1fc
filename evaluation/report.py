"""Files of ``evaluate.py compare``: tables, paired statistics, the markdown report, plots.

Statistics are over seeds (one channel trace each, shared by all policies): the mean of each
run's summed cost with a 95% interval computed in log space (:func:`positive_ci`: it stays
positive, as the cost does, where a plain t-interval would reach below zero with few seeds);
the gap to the reference is paired, the mean over seeds of ``100 (c_s - c_ref,s) / c_ref,s``
with its own t-interval. Fewer than :data:`MIN_SEEDS` seeds are warned about.

The files are written as a unit (:mod:`evaluation.outputs`): into a staging folder that then
replaces ``--out``, so a kill never leaves new tables beside an old summary or stale PNGs.
"""

from __future__ import annotations

import csv
import fnmatch
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import stats

from evaluation.outputs import staged
from evaluation.plotting import pyplot as _plt

if TYPE_CHECKING:
    from evaluation.compare import Args, JobResult, Outcome

__all__ = [
    "MIN_SEEDS",
    "OWNED_FILES",
    "PolicyStats",
    "dumps_json",
    "mean_ci",
    "paired_gap",
    "positive_ci",
    "summarize",
    "write_all",
]

ALLOCATION_PANELS = 4
"""Policies shown in the allocation plot (reference, agents, then schemes in order)."""
MIN_SEEDS = 5
"""Below this many seeds the report warns that its intervals are rough."""
OWNED_FILES = (
    "results.csv",
    "results.json",
    "summary.md",
    "config.json",
    "per_cycle.npz",
    "cost_by_scheme_*.png",
    "cost_vs_*.png",
    "cdf_cost_*.png",
    "allocation_*.png",
)
"""Name patterns of the files a comparison writes (others in ``--out`` are left alone)."""


def _owned(name: str) -> bool:
    return any(fnmatch.fnmatchcase(name, pat) for pat in OWNED_FILES)


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------
def mean_ci(x: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the Student-t interval (NaN half-width for one sample)."""
    a = np.asarray(x, dtype=float)
    m = float(a.mean())
    if a.size < 2:
        return m, math.nan
    sd = float(a.std(ddof=1))
    return m, float(stats.t.ppf(0.5 + level / 2, a.size - 1) * sd / math.sqrt(a.size))


def positive_ci(x: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """Mean and 95% interval ``(m, lo, hi)`` of a mean of nonnegative numbers, in log space.

    The delta method gives ``log m`` the standard error ``se / m`` (``se`` the standard
    error of the mean), so the interval is ``m exp(-+ t se / m)``: positive, asymmetric,
    and the plain t-interval to first order when ``se << m``. NaN bounds for one sample;
    ``(0, 0, 0)`` when every value is 0."""
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return math.nan, math.nan, math.nan
    if np.any(a < 0):
        raise ValueError("positive_ci wants nonnegative values")
    m = float(a.mean())
    if a.size < 2:
        return m, math.nan, math.nan
    if m == 0:
        return 0.0, 0.0, 0.0
    se = float(a.std(ddof=1)) / math.sqrt(a.size)
    factor = math.exp(float(stats.t.ppf(0.5 + level / 2, a.size - 1)) * se / m)
    return m, m / factor, m * factor


def dumps_json(obj: Any, indent: int | None = 1) -> str:
    """Strict JSON: NaN and infinities become ``null`` (bare ``NaN`` is not JSON)."""

    def clean(v: Any) -> Any:
        if isinstance(v, float | np.floating):
            return float(v) if math.isfinite(v) else None
        if isinstance(v, np.integer | np.bool_):
            return v.item()
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        if isinstance(v, str | int | bool) or v is None:
            return v
        return str(v)

    return json.dumps(clean(obj), indent=indent, allow_nan=False)


def paired_gap(cost: Sequence[float], ref: Sequence[float]) -> tuple[float, float]:
    """Mean and t half-width of the per-seed percent gaps ``100 (c - r) / r``."""
    c, r = np.asarray(cost, dtype=float), np.asarray(ref, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        gaps = np.where(r > 0, 100.0 * (c - r) / r, np.where(c == r, 0.0, np.nan))
    if not np.all(np.isfinite(gaps)):
        return math.nan, math.nan
    return mean_ci(gaps)


@dataclass(frozen=True)
class PolicyStats:
    """One policy on one (scenario, value), over seeds."""

    scenario: str
    param: str
    value: Any
    policy: str
    kind: str
    privileged: bool
    n_seeds: int
    n_loops: int
    lqr: tuple[float, float]
    excess: tuple[float, float]
    gap_excess_pct: tuple[float, float] | None
    gap_lqr_pct: tuple[float, float] | None
    unstable_fraction: tuple[float, float]
    decision_time_ms: float
    lqr_ci: tuple[float, float] = (math.nan, math.nan)
    """95% interval of the mean summed LQR cost (:func:`positive_ci`, stays positive)."""
    excess_ci: tuple[float, float] = (math.nan, math.nan)
    """95% interval of the mean summed excess cost (:func:`positive_ci`)."""
    scenario_name: str = ""
    """The scenario's ``name`` (plots and headings); ``scenario`` is the spec as given."""


def _groups(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Rows by (scenario, repr(value)), in row order."""
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        out.setdefault((row["scenario"], repr(row["value"])), []).append(row)
    return out


def summarize(rows: Sequence[dict[str, Any]], reference: str) -> list[PolicyStats]:
    """Per (scenario, value, policy) statistics, in row order of first appearance."""
    out = []
    for group in _groups(rows).values():
        by_policy: dict[str, dict[int, dict[str, Any]]] = {}
        for row in group:
            by_policy.setdefault(row["policy"], {})[row["seed"]] = row
        ref = by_policy.get(reference)
        for name, per_seed in by_policy.items():
            seeds = sorted(per_seed)
            rs = [per_seed[s] for s in seeds]
            exc = [r["summed_excess_cost"] for r in rs]
            lqr = [r["summed_lqr_cost"] for r in rs]
            gap_e = gap_l = None
            if ref is not None and all(s in ref for s in seeds):
                gap_e = paired_gap(exc, [ref[s]["summed_excess_cost"] for s in seeds])
                gap_l = paired_gap(lqr, [ref[s]["summed_lqr_cost"] for s in seeds])
            first = rs[0]
            out.append(
                PolicyStats(
                    scenario=first["scenario"],
                    param=first["param"],
                    value=first["value"],
                    policy=name,
                    kind=first["kind"],
                    privileged=bool(first["privileged"]),
                    n_seeds=len(rs),
                    n_loops=int(first["n_loops"]),
                    lqr=mean_ci(lqr),
                    excess=mean_ci(exc),
                    gap_excess_pct=gap_e,
                    gap_lqr_pct=gap_l,
                    unstable_fraction=mean_ci([r["unstable_fraction"] for r in rs]),
                    decision_time_ms=1e3 * float(np.mean([r["decision_time_mean_s"] for r in rs])),
                    lqr_ci=positive_ci(lqr)[1:],
                    excess_ci=positive_ci(exc)[1:],
                    scenario_name=str(first.get("scenario_name") or first["scenario"]),
                )
            )
    return out


def trace_mismatches(rows: Sequence[dict[str, Any]]) -> list[str]:
    """(scenario, value, seed) whose policies did not all see the same channel trace."""
    seen: dict[tuple[str, str, int], set[str]] = {}
    for row in rows:
        seen.setdefault((row["scenario"], repr(row["value"]), row["seed"]), set()).add(
            row["trace_sha"]
        )
    return [f"{k[0]} value={k[1]} seed={k[2]}" for k, v in seen.items() if len(v) > 1]


# --------------------------------------------------------------------------------------------
# Formatting
# --------------------------------------------------------------------------------------------
def _sig(x: float, digits: int = 3) -> str:
    if not math.isfinite(x):
        return "—"
    if x == 0:
        return "0"
    mag = math.floor(math.log10(abs(x)))
    decimals = max(0, digits - 1 - mag)
    return f"{x:.{decimals}f}"


def _ci(m: float, lo_hi: tuple[float, float], digits: int = 3) -> str:
    """``m [lo, hi]`` with ``digits`` significant digits of the mean (just ``m`` without an
    interval)."""
    lo, hi = lo_hi
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return _sig(m, digits)
    mag = math.floor(math.log10(abs(m))) if m != 0 and math.isfinite(m) else 0
    decimals = max(0, digits - 1 - mag)
    return f"{m:.{decimals}f} [{lo:.{decimals}f}, {hi:.{decimals}f}]"


def _gap(g: tuple[float, float] | None) -> str:
    if g is None:
        return "n/a"
    m, h = g
    if not math.isfinite(m):
        return "—"
    if m == 0 and (h == 0 or not math.isfinite(h)):
        return "0 (ref.)"
    if not math.isfinite(h):
        return f"{m:+.1f}"
    return f"{m:+.1f} [{m - h:+.1f}, {m + h:+.1f}]"


def format_value(param: str, value: Any) -> str:
    """``bandwidth_hz=200000.0`` -> ``200 kHz``; other values as written."""
    if param.endswith("_hz") and isinstance(value, int | float) and not isinstance(value, bool):
        for unit, scale in (("GHz", 1e9), ("MHz", 1e6), ("kHz", 1e3)):
            if abs(value) >= scale:
                return f"{value / scale:g} {unit}"
        return f"{value:g} Hz"
    if param.endswith("_m_per_s") and isinstance(value, int | float):
        return f"{value:g} m/s"
    return f"{value}"


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(text)).strip("_")


# --------------------------------------------------------------------------------------------
# Tables and files
# --------------------------------------------------------------------------------------------
def _csv_cell(v: Any) -> Any:
    if isinstance(v, bool | np.bool_):
        return int(bool(v))
    if isinstance(v, float | np.floating):
        return repr(float(v))
    return v


def write_csv(path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for row in rows:
            w.writerow([_csv_cell(row[c]) for c in columns])


def summary_table(st: Sequence[PolicyStats], reference: str) -> list[str]:
    """A markdown table for one (scenario, value), sorted by mean excess cost."""
    lines = [
        "| Scheme | Oracle CSI | Summed LQR cost | Summed excess cost | "
        f"Gap to {reference}, excess (%) | Gap, LQR (%) | Unstable loop-cycles (%) | "
        "Decision time (ms/step) |",
        "|---|:-:|--:|--:|--:|--:|--:|--:|",
    ]
    for s in sorted(st, key=lambda s: (s.excess[0], s.policy)):
        unst = (100 * s.unstable_fraction[0], 100 * s.unstable_fraction[1])
        # A fraction: the t-interval clipped to [0, 100]%.
        lo, hi = max(0.0, unst[0] - unst[1]), min(100.0, unst[0] + unst[1])
        unst_text = _ci(unst[0], (lo, hi), 2) if unst[0] > 0 else "0"
        lines.append(
            f"| {s.policy} | {'yes' if s.privileged else 'no'} | {_ci(s.lqr[0], s.lqr_ci)} | "
            f"{_ci(s.excess[0], s.excess_ci)} "
            f"| {_gap(s.gap_excess_pct)} | {_gap(s.gap_lqr_pct)} | {unst_text} | "
            f"{s.decision_time_ms:.3g} |"
        )
    return lines


def write_summary(path: Path, args: Args, outcome: Outcome, st: Sequence[PolicyStats]) -> None:
    cfg = outcome.config
    seeds = list(args.seeds)
    steps = sorted({r["steps"] for r in outcome.rows})
    modes = sorted({m["cost_mode"] for m in outcome.meta.values()}) or sorted(
        {str(r.get("cost_mode")) for r in outcome.rows}
    )
    lines = ["# Scheme comparison on common channel traces", ""]
    if cfg.get("partial"):
        lines += [
            f"**PARTIAL: interrupted after {cfg.get('runs_finished')} of "
            f"{cfg.get('runs_planned')} runs.** Only the finished runs are below; groups "
            "missing some policy or seed are not comparable with a full report.",
            "",
        ]
    lines += [
        f"Scenarios: {', '.join(_scenario_label(s, outcome) for s in args.scenarios)}; "
        f"{len(seeds)} seeds ({_seed_text(seeds)}), one channel trace each, shared by every "
        f"policy; {'/'.join(map(str, steps))} cycles per run"
        + (f"; sweep over `{args.sweep.param}`" if args.sweep else "")
        + f"; cost mode {', '.join(f'`{m}`' for m in modes)}.",
        "",
        *_cost_mode_text(modes, {r["policy"] for r in outcome.rows}),
    ]
    if len(seeds) < MIN_SEEDS:
        lines += [
            f"**Warning: only {len(seeds)} seed(s)**: the intervals below are rough; use at "
            f"least {MIN_SEEDS} (`--n-seeds`).",
            "",
        ]
    lines += [
        "Costs are summed over the loops and averaged over the cycles of a run, then given as "
        "mean [95% interval] over seeds, the interval computed in log space (it stays "
        "positive, as costs do; see `evaluation.report.positive_ci`). The *excess* cost is the "
        "LQR cost above each loop's full-information floor (what the reward counts, capped at "
        "the unstable penalty per loop-cycle); the summed LQR cost adds the constant floor. "
        f"Gaps to `{args.reference}` are paired: the mean over seeds of the per-seed percent "
        "gap, with its 95% interval in brackets. *Oracle CSI*: the scheme reads the true "
        "channel of the cycle it allocates. Decision time: wall-clock of one `predict` call, "
        f"measured with {cfg['runtime']['workers']} parallel worker(s) "
        f"({cfg['runtime']['backend']} backend); it is the only non-deterministic column.",
        "",
    ]
    mism = trace_mismatches(outcome.rows)
    if mism:
        lines += [
            f"**WARNING: policies saw different channel traces on {len(mism)} run(s)**: "
            + "; ".join(mism[:5]),
            "",
        ]
    else:
        lines += [
            "Common random numbers verified: on every (scenario, value, seed) all policies saw "
            "the same channel gains (hash `trace_sha` in results.csv).",
            "",
        ]
    for note in outcome.notes:
        lines += [f"Note: {note}", ""]
    groups: dict[tuple[str, str], list[PolicyStats]] = {}
    for s in st:
        groups.setdefault((s.scenario, repr(s.value)), []).append(s)
    for (scenario, _), group in groups.items():
        first = group[0]
        title = f"## {_scenario_label(scenario, outcome)}"
        if first.param:
            title += f", {first.param} = {format_value(first.param, first.value)}"
        title += f" (K = {first.n_loops}, {first.n_seeds} seeds)"
        lines += [title, "", *summary_table(group, args.reference), ""]
    if args.sweep is not None and len(args.sweep.values) > 1:
        lines += _sweep_table(st, args, outcome)
    files = [p.name for p in outcome.files] if outcome.files else []
    v = cfg["versions"]
    git = cfg.get("git", {})
    lines += [
        "## Provenance",
        "",
        f"- command: `{cfg.get('command') or 'evaluation.compare.run(Args(...))'}`",
        f"- config_sha256: `{cfg['config_sha256']}` (full config in config.json and results.json)",
        f"- git: {git.get('commit')}" + (" (uncommitted changes)" if git.get("dirty") else ""),
        "- versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
        f"- runtime: {cfg['runtime']['elapsed_s']:.1f} s, {cfg['runtime']['workers']} "
        f"worker(s), {cfg['runtime']['backend']} backend, {cfg['runtime']['platform']}",
        f"- created: {cfg['created']}",
    ]
    if files:
        lines.append("- files: " + ", ".join(files))
    lines += ["", "<details><summary>config</summary>", "", "```json"]
    lines += [json.dumps({k: cfg[k] for k in ("args", "policies")}, indent=2), "```", ""]
    lines += ["</details>", ""]
    path.write_text("\n".join(lines))


def _name(scenario: str, outcome: Outcome) -> str:
    """The scenario's ``name`` (unique among the compared ones), else the spec as given."""
    for (spec, _), m in outcome.meta.items():
        if spec == scenario:
            return str(m["name"])
    return scenario


def _scenario_label(scenario: str, outcome: Outcome) -> str:
    name = _name(scenario, outcome)
    return f"`{name}`" if name == scenario else f"`{name}` (`{scenario}`)"


COST_MODE_TEXT = {
    "stationary": "the paper's bound (eq. (9)) on each cycle's task bits",
    "dynamic": "the entropy-power recursion (the cost depends on earlier cycles)",
    "simulated": "simulated quantized control loops (`sc3env/plant_sim.py`), measured",
}


def _cost_mode_text(modes: Sequence[str], policies: set[str]) -> list[str]:
    """What each cost mode scores, and where a scheme optimizes a stand-in for it."""
    lines = []
    for mode in modes:
        what = COST_MODE_TEXT.get(mode, "a registered cost model")
        text = f"Cost mode `{mode}`: every run is scored on {what}."
        if mode == "simulated":
            opt = [p for p in ("JointOptimal", "PerLoopOptimal") if p in policies]
            if opt:
                names = " and ".join(f"`{p}`" for p in opt)
                one = len(opt) == 1
                text += (
                    f" {names} optimize{'s' if one else ''} the stationary bound, a stand-in "
                    f"for the simulated cost {'it is' if one else 'they are'} scored on (that "
                    f"cost has no closed form): {'it is' if one else 'they are'} not the "
                    "optimum of this score, and a gap to it may be negative."
                )
        elif mode == "dynamic" and "JointOptimal" in policies:
            text += (
                " `JointOptimal` is myopic here: it minimizes the next cycle's cost, not the "
                "episode's, so a policy that plans ahead can beat it."
            )
        lines += [text, ""]
    return lines


def _seed_text(seeds: Sequence[int]) -> str:
    s = sorted(seeds)
    if s == list(range(s[0], s[0] + len(s))) and len(s) > 2:
        return f"{s[0]}–{s[-1]}"
    return ", ".join(map(str, s))


def _sweep_table(st: Sequence[PolicyStats], args: Args, outcome: Outcome) -> list[str]:
    """Excess cost (mean ± CI) with one row per policy and one column per swept value."""
    assert args.sweep is not None
    lines = []
    for scenario in args.scenarios:
        cell = {(s.policy, repr(s.value)): s for s in st if s.scenario == scenario}
        policies = list(dict.fromkeys(s.policy for s in st if s.scenario == scenario))
        vals = args.sweep.values
        head = " | ".join(format_value(args.sweep.param, v) for v in vals)
        lines += [
            f"## {_scenario_label(scenario, outcome)}: summed excess cost against "
            f"{args.sweep.param}",
            "",
            f"| Scheme | {head} |",
            "|---|" + "--:|" * len(vals),
        ]
        for p in policies:
            cells = [
                _ci(cell[(p, repr(v))].excess[0], cell[(p, repr(v))].excess_ci)
                if (p, repr(v)) in cell
                else "—"
                for v in vals
            ]
            lines.append(f"| {p} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


# --------------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------------
def _png_metadata(outcome: Outcome) -> dict[str, str]:
    cfg = outcome.config
    return {
        "Software": f"sc3env {cfg['versions']['sc3env']} evaluate.py compare",
        "Description": json.dumps(
            {
                "config_sha256": cfg["config_sha256"],
                "args": cfg["args"],
                "versions": cfg["versions"],
            },
            default=str,
        ),
    }


def _colors(names: Sequence[str]) -> dict[str, Any]:
    plt = _plt()
    cmap = plt.get_cmap("tab10")
    return {n: cmap(i % 10) for i, n in enumerate(names)}


def _log_if_spread(ax: Any, values: Sequence[float], axis: str = "y") -> None:
    v = np.asarray([x for x in values if math.isfinite(x) and x > 0])
    if v.size and v.max() / v.min() > 20:
        (ax.set_yscale if axis == "y" else ax.set_xscale)("log")


def plot_cost_by_scheme(
    path: Path, st: Sequence[PolicyStats], scenario: str, args: Args, outcome: Outcome
) -> None:
    """Grouped bars: policy on x, one bar per swept value; LQR and excess cost panels."""
    plt = _plt()
    sub = [s for s in st if s.scenario == scenario]
    policies = sorted(
        dict.fromkeys(s.policy for s in sub),
        key=lambda p: min(s.excess[0] for s in sub if s.policy == p),
    )
    values = list(dict.fromkeys(repr(s.value) for s in sub))
    cell = {(s.policy, repr(s.value)): s for s in sub}
    fig, axes = plt.subplots(
        1, 2, figsize=(max(7.0, 1.5 * len(policies) + 3), 4.5), layout="constrained"
    )
    width = 0.8 / len(values)
    for ax, key, label in (
        (axes[0], "lqr", "summed LQR cost (mean over cycles)"),
        (axes[1], "excess", "summed excess cost (mean over cycles)"),
    ):
        allv = []
        for j, v in enumerate(values):
            means, errs, xs = [], [], []
            for i, p in enumerate(policies):
                s = cell.get((p, v))
                if s is None:
                    continue
                m = getattr(s, key)[0]
                lo, hi = getattr(s, f"{key}_ci")
                means.append(m)
                errs.append((m - lo, hi - m) if math.isfinite(lo) else (0.0, 0.0))
                xs.append(i + (j - (len(values) - 1) / 2) * width)
                allv.append(m)
            first = next(s for s in sub if repr(s.value) == v)
            lab = (
                f"{first.param} = {format_value(first.param, first.value)}" if first.param else None
            )
            yerr = np.array(errs, dtype=float).reshape(-1, 2).T
            ax.bar(xs, means, width=width * 0.95, yerr=yerr, capsize=3, label=lab)
        _log_if_spread(ax, allv)
        ax.set_xticks(range(len(policies)), policies, rotation=30, ha="right")
        ax.set_ylabel(label)
        ax.set_title(label.split(" (")[0])
    n = sub[0].n_seeds
    fig.suptitle(f"{_name(scenario, outcome)}: cost by scheme (mean and 95% CI over {n} seeds)")
    if len(values) > 1:
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=len(values))
    fig.savefig(path, metadata=_png_metadata(outcome))
    plt.close(fig)


def plot_cost_vs_param(
    path: Path, st: Sequence[PolicyStats], scenario: str, args: Args, outcome: Outcome
) -> None:
    """Summed excess cost against the swept value, one line (and 95% band) per policy."""
    assert args.sweep is not None
    plt = _plt()
    sub = [s for s in st if s.scenario == scenario]
    policies = list(dict.fromkeys(s.policy for s in sub))
    colors = _colors(policies)
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in args.sweep.values)
    xs_all = list(args.sweep.values) if numeric else list(range(len(args.sweep.values)))
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    allv: list[float] = []
    bands: list[tuple[Any, np.ndarray, np.ndarray, Any]] = []
    for p in policies:
        pts = [(s.value, s.excess) for s in sub if s.policy == p]
        order = {repr(v): i for i, v in enumerate(args.sweep.values)}
        pts.sort(key=lambda t: order[repr(t[0])])
        # Dodge the policies a little so that their error bars do not overlap.
        dodge = (policies.index(p) - (len(policies) - 1) / 2) * 0.012
        x = [_dodge(xs_all[order[repr(v)]], dodge, numeric) for v, _ in pts]
        m = np.array([e[0] for _, e in pts])
        ci = {repr(s.value): s.excess_ci for s in sub if s.policy == p}
        lo = np.array([ci[repr(v)][0] for v, _ in pts])
        hi = np.array([ci[repr(v)][1] for v, _ in pts])
        lo, hi = np.where(np.isfinite(lo), lo, m), np.where(np.isfinite(hi), hi, m)
        allv += list(m)
        ax.plot(x, m, marker="o", color=colors[p], label=p)
        bands.append((x, m, lo, hi, colors[p]))
    _log_if_spread(ax, allv)
    if ax.get_yscale() == "log":
        # A lower bound at or below zero would drag a log axis down: clip it at the axis.
        pos = [v for v in allv if v > 0]
        bottom = min(pos) / 3
        ax.set_ylim(bottom, max(max(b[3]) for b in bands) * 1.5)
    else:
        bottom = -np.inf
    for x, m, lo, hi, color in bands:
        err = np.vstack([m - np.maximum(lo, bottom), hi - m])
        ax.errorbar(x, m, yerr=err, fmt="none", ecolor=color, capsize=3, alpha=0.8)
    if numeric:
        xv = np.asarray(xs_all, dtype=float)
        if np.all(xv > 0) and xv.max() / xv.min() >= 8:
            ax.set_xscale("log")
        ax.set_xticks(xs_all, [format_value(args.sweep.param, v) for v in args.sweep.values])
        ax.minorticks_off()
    else:
        ax.set_xticks(xs_all, [str(v) for v in args.sweep.values])
    ax.set_xlabel(_param_label(args.sweep.param))
    ax.set_ylabel("summed excess cost (mean over cycles)")
    n = sub[0].n_seeds
    ax.set_title(
        f"{_name(scenario, outcome)}: excess cost vs {args.sweep.param} (mean, 95% CI, {n} seeds)"
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, metadata=_png_metadata(outcome))
    plt.close(fig)


def _dodge(x: float, amount: float, multiplicative: bool) -> float:
    return x * (1 + amount) if multiplicative and x > 0 else x + amount * 5


def _param_label(param: str) -> str:
    labels = {
        "bandwidth_hz": "cell bandwidth B",
        "n_loops": "number of loops K",
        "speed_m_per_s": "user speed",
        "cpu_hz": "shared CPU pool",
        "loop_cpu_hz": "per-loop CPU",
    }
    return labels.get(param, param)


def plot_cdf(
    path: Path,
    results: Sequence[JobResult],
    scenario: str,
    value: str,
    outcome: Outcome,
) -> None:
    """Empirical CDF of the per-cycle summed excess cost, pooled over seeds."""
    plt = _plt()
    sel = [r for r in results if r.row["scenario"] == scenario and repr(r.row["value"]) == value]
    if not sel:  # a partial run may have none
        return
    policies = list(dict.fromkeys(r.row["policy"] for r in sel))
    colors = _colors(policies)
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    pos = np.concatenate([r.cycle_excess for r in sel])
    pos = pos[pos > 0]
    floor = float(pos.min()) if pos.size else 1e-6
    for p in policies:
        x = np.sort(np.concatenate([r.cycle_excess for r in sel if r.row["policy"] == p]))
        y = np.arange(1, x.size + 1) / x.size
        ax.step(np.maximum(x, floor), y, where="post", color=colors[p], label=p)
    ax.set_xscale("log")
    ax.set_xlabel("per-cycle summed excess cost (log scale)")
    ax.set_ylabel("fraction of cycles ≤ x")
    ax.set_ylim(0, 1.01)
    first = sel[0].row
    n_seeds = len({r.row["seed"] for r in sel})
    what = f", {first['param']} = {format_value(first['param'], first['value'])}"
    ax.set_title(
        f"{_name(scenario, outcome)}{what if first['param'] else ''}: CDF over "
        f"{n_seeds} seeds × {first['steps']} cycles"
    )
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, metadata=_png_metadata(outcome))
    plt.close(fig)


def plot_allocation(
    path: Path,
    results: Sequence[JobResult],
    scenario: str,
    value: str,
    seed: int,
    reference: str,
    outcome: Outcome,
) -> None:
    """Stacked per-loop bandwidth (UL solid, DL hatched) over one trace, a few policies; with
    a shared CPU a second column stacks each loop's share of the pool."""
    plt = _plt()
    here = [r for r in results if r.row["scenario"] == scenario and repr(r.row["value"]) == value]
    if not here:  # a partial run may have none
        return
    if seed not in {r.row["seed"] for r in here}:
        seed = min(r.row["seed"] for r in here)
    sel = {r.row["policy"]: r for r in here if r.row["seed"] == seed}
    order = [reference] if reference in sel else []
    order += [p for p, r in sel.items() if r.row["kind"] == "agent" and p not in order]
    order += [p for p in sel if p not in order]
    order = order[:ALLOCATION_PANELS]
    k = sel[order[0]].bandwidth_ul_hz.shape[1]
    meta = outcome.meta.get((scenario, value), {})
    cpu = bool(meta.get("cpu_shared")) and all(sel[p].cpu_hz is not None for p in order)
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(
        len(order),
        2 if cpu else 1,
        figsize=(14 if cpu else 9, 1.8 * len(order) + 0.8),
        sharex=True,
        squeeze=False,
        layout="constrained",
    )
    if cpu:
        for ax, p in zip(axes[:, 1], order, strict=True):
            f = np.asarray(sel[p].cpu_hz, dtype=float) / 1e9
            t = np.arange(f.shape[0])
            ax.stackplot(t, *f.T, colors=[cmap(j % 10) for j in range(k)], linewidth=0)
            ax.set_ylim(0, float(f.sum(axis=1).max()) * 1.05)
            ax.set_ylabel("CPU (GHz)")
            ax.set_title(f"{p}: shared CPU split", fontsize=9)
            ax.grid(False)
        axes[-1, 1].set_xlabel("control cycle")
    for ax, p in zip(axes[:, 0], order, strict=True):
        r = sel[p]
        t = np.arange(r.bandwidth_ul_hz.shape[0])
        layers, colors, hatches, labels = [], [], [], []
        for j in range(k):
            layers += [r.bandwidth_ul_hz[:, j] / 1e3, r.bandwidth_dl_hz[:, j] / 1e3]
            colors += [cmap(j % 10), cmap(j % 10)]
            hatches += [None, "////"]
            labels += [f"loop {j + 1} UL", f"loop {j + 1} DL"]
        polys = ax.stackplot(t, *layers, colors=colors, labels=labels, linewidth=0)
        for poly, hatch in zip(polys, hatches, strict=True):
            if hatch:
                poly.set_hatch(hatch)
                poly.set_alpha(0.55)
                poly.set_edgecolor("white")
        top = float((r.bandwidth_ul_hz + r.bandwidth_dl_hz).sum(axis=1).max()) / 1e3
        unstable = ~r.stable
        for j in range(k):
            tt = t[unstable[:, j]]
            if tt.size:
                ax.plot(
                    tt,
                    np.full(tt.size, top * (1.03 + 0.035 * j)),
                    "|",
                    color=cmap(j % 10),
                    markersize=5,
                )
        ax.set_ylim(0, top * (1.06 + 0.035 * k))
        ax.set_ylabel("bandwidth (kHz)")
        ax.set_title(
            f"{p}: summed excess {r.row['summed_excess_cost']:.3g}, "
            f"unstable loop-cycles {100 * r.row['unstable_fraction']:.1f}%",
            fontsize=9,
        )
        ax.grid(False)
    axes[-1, 0].set_xlabel("control cycle")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", ncol=1 + (2 * k > 16), fontsize=7.5)
    first = sel[order[0]].row
    what = (
        f", {first['param']} = {format_value(first['param'], first['value'])}"
        if first["param"]
        else ""
    )
    fig.suptitle(
        f"{_name(scenario, outcome)}{what}, seed {seed}: per-loop bandwidth"
        + (" and shared CPU" if cpu else "")
        + "\n(UL solid, DL hatched; ticks above: unstable loop-cycles)",
        fontsize=10,
    )
    fig.savefig(path, metadata=_png_metadata(outcome))
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# Everything
# --------------------------------------------------------------------------------------------
def write_all(args: Args, outcome: Outcome) -> list[Path]:
    """Write every output file of the comparison, as a unit; returns their final paths.

    Everything is written into a staging folder beside ``args.out``, which then replaces it
    (:func:`evaluation.outputs.staged`): files of an earlier report never survive beside
    these (``--no-plots`` leaves no stale PNGs), and a kill leaves the earlier report whole.
    """
    final = Path(args.out)
    with staged(final, _owned) as tmp:
        names = _write_files(tmp, args, outcome)
    outcome.files = [final / n for n in names]
    return outcome.files


def _write_files(out: Path, args: Args, outcome: Outcome) -> list[str]:
    from evaluation.compare import COLUMNS

    cfg = outcome.config
    names: list[str] = []

    def add(name: str) -> Path:
        names.append(name)
        return out / name

    add("config.json").write_text(dumps_json(cfg, indent=2) + "\n")
    write_csv(add("results.csv"), outcome.rows, COLUMNS)
    rows_json = [r.row | {"per_loop": r.per_loop} for r in outcome.results]
    payload = {
        "config": cfg,
        "columns": list(COLUMNS),
        "partial": bool(cfg.get("partial")),
        "rows": rows_json,
    }
    add("results.json").write_text(dumps_json(payload) + "\n")
    steps = max(r.cycle_excess.shape[0] for r in outcome.results)

    def pad(a: np.ndarray) -> np.ndarray:
        return np.pad(a.astype(float), (0, steps - a.shape[0]), constant_values=np.nan)

    np.savez_compressed(
        add("per_cycle.npz"),
        summed_excess_cost=np.stack([pad(r.cycle_excess) for r in outcome.results]),
        summed_lqr_cost=np.stack([pad(r.cycle_lqr) for r in outcome.results]),
        row=np.arange(len(outcome.results)),
        config_sha256=np.array(cfg["config_sha256"]),
        note=np.array("row i of the arrays is row i of results.csv; NaN pads shorter runs"),
    )
    st = summarize(outcome.rows, args.reference)
    if args.plots:
        raws = args.sweep.values if args.sweep else ("",)
        values = [repr(v) for v in raws]
        done = {r.row["scenario"] for r in outcome.results}
        for scenario in (s for s in args.scenarios if s in done):
            s = _slug(_name(scenario, outcome))
            plot_cost_by_scheme(add(f"cost_by_scheme_{s}.png"), st, scenario, args, outcome)
            if args.sweep is not None and len(args.sweep.values) > 1:
                name = f"cost_vs_{_slug(args.sweep.param)}_{s}.png"
                plot_cost_vs_param(add(name), st, scenario, args, outcome)
            have = {repr(r.row["value"]) for r in outcome.results if r.row["scenario"] == scenario}
            for v, raw in zip(values, raws, strict=True):
                if v not in have:
                    continue
                suffix = f"_{_slug(args.sweep.param)}_{_slug(raw)}" if args.sweep else ""
                plot_cdf(add(f"cdf_cost_{s}{suffix}.png"), outcome.results, scenario, v, outcome)
            first = next(v for v in values if v in have)
            plot_allocation(
                add(f"allocation_{s}.png"),
                outcome.results,
                scenario,
                first,
                args.seeds[0],
                args.reference,
                outcome,
            )
    summary = add("summary.md")
    outcome.files = [Path(args.out) / n for n in names]
    write_summary(summary, args, outcome, st)
    return names
