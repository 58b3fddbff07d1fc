"""Files of ``evaluate.py compare``: tables, paired statistics, the markdown report, plots.

One concept (hence its size): the comparison report, written from :mod:`evaluation.results` only.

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

from evaluation.outputs import json_safe, staged
from evaluation.plotting import pyplot as _plt
from evaluation.results import BOUND_POLICY, COLUMNS, MYOPIC, TRACE_NEUTRAL_PARAMS

if TYPE_CHECKING:
    from evaluation.results import JobResult, Outcome, ReportSpec

__all__ = [
    "MIN_SEEDS",
    "OWNED_FILES",
    "SUMMARY_COLUMNS",
    "PolicyStats",
    "csv_cell",
    "dumps_json",
    "mean_ci",
    "paired_gap",
    "positive_ci",
    "share_of_room",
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
    "summary.csv",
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
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False)


def paired_gap(cost: Sequence[float], ref: Sequence[float]) -> tuple[float, float]:
    """Mean and t half-width of the per-seed percent gaps ``100 (c - r) / r``."""
    c, r = np.asarray(cost, dtype=float), np.asarray(ref, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        gaps = np.where(r > 0, 100.0 * (c - r) / r, np.where(c == r, 0.0, np.nan))
    if not np.all(np.isfinite(gaps)):
        return math.nan, math.nan
    return mean_ci(gaps)


def share_of_room(
    cost: Sequence[float], myopic: Sequence[float], bound: Sequence[float], level: float = 0.95
) -> tuple[float, float]:
    """Share of the room between the myopic optimum and the clairvoyant bound that a policy
    takes, paired over seeds: ``R = mean(m - c) / mean(m - b)`` (0: myopic, 1: the bound,
    negative: worse than myopic), with the half-width of its ``level`` interval by the delta
    method for a ratio of paired means (the t-quantile times the standard error of
    ``mean(d) / mean(m - b)``, ``d_s = (m_s - c_s) - R (m_s - b_s)``).

    The ratio of means rather than the mean of per-seed ratios: a trace with almost no room
    would blow a per-seed ratio up. ``(nan, nan)`` where the mean room is not positive (no
    room to share); the half-width is NaN (no interval) with one seed or where the room's
    own interval reaches 0 (the ratio is then not meaningful to first order)."""
    c, m, b = (np.asarray(v, dtype=float) for v in (cost, myopic, bound))
    if not (c.shape == m.shape == b.shape) or c.size == 0:
        raise ValueError("cost, myopic and bound must be equal-length, non-empty")
    x, y = m - c, m - b
    ybar = float(y.mean())
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))) or ybar <= 0:
        return math.nan, math.nan
    r = float(x.mean()) / ybar
    if c.size < 2:
        return r, math.nan
    t = float(stats.t.ppf(0.5 + level / 2, c.size - 1))
    if ybar - t * float(y.std(ddof=1)) / math.sqrt(y.size) <= 0:
        return r, math.nan
    d = x - r * y
    return r, t * float(d.std(ddof=1)) / math.sqrt(d.size) / ybar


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
    role: str = ""
    """``oracle`` (privileged: reads the true channel) or ``causal`` (reads only the
    observation); the ``role`` column of results.csv."""
    noncausal: bool = False
    """Reads future channels (Clairvoyant, MPC, the clairvoyant bound)."""
    best_causal: str | None = None
    """The causal scheme with the least mean summed excess cost in this (scenario, value)
    (agents excluded: they are measured against it); None without one."""
    gap_causal_pct: tuple[float, float] | None = None
    """Paired percent gap of the summed excess cost to :attr:`best_causal` (mean, half)."""
    share: tuple[float, float] | None = None
    """Dynamic mode with the clairvoyant bound: :func:`share_of_room` (share, half-width),
    over the seeds where the bound is certified (all seeds where it is certified on none)."""
    share_seeds: tuple[int, ...] = ()
    """The seeds :attr:`share` is computed on."""
    share_certified: bool = True
    """Whether those seeds' bounds are all certified (else the share is conservative)."""


def _groups(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Rows by (scenario, repr(value)), in row order."""
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        out.setdefault((row["scenario"], repr(row["value"])), []).append(row)
    return out


def _role(row: dict[str, Any]) -> str:
    return str(row.get("role") or ("oracle" if row["privileged"] else "causal"))


def _nanmean_ci(values: Sequence[Any]) -> tuple[float, float]:
    """:func:`mean_ci` of the values that are given (None: not defined for the row)."""
    got = [float(v) for v in values if v is not None]
    return mean_ci(got) if got else (math.nan, math.nan)


def _paired(
    per_seed: dict[int, dict[str, Any]], other: dict[int, dict[str, Any]] | None, key: str
) -> tuple[float, float] | None:
    seeds = sorted(per_seed)
    if other is None or not all(s in other for s in seeds):
        return None
    return paired_gap([per_seed[s][key] for s in seeds], [other[s][key] for s in seeds])


def summarize(rows: Sequence[dict[str, Any]], reference: str) -> list[PolicyStats]:
    """Per (scenario, value, policy) statistics, in row order of first appearance.

    Gaps are paired over seeds: to ``reference`` (the oracle ``JointOptimal`` by default)
    and to the best causal scheme of the (scenario, value); with the bound rows of the
    dynamic mode (kind ``bound``), each policy's :func:`share_of_room` between
    ``JointOptimal`` (myopic there) and the bound."""

    out = []
    for group in _groups(rows).values():
        by_policy: dict[str, dict[int, dict[str, Any]]] = {}
        for row in group:
            by_policy.setdefault(row["policy"], {})[row["seed"]] = row
        ref = by_policy.get(reference)
        causal = {
            name: float(np.mean([r["summed_excess_cost"] for r in per_seed.values()]))
            for name, per_seed in by_policy.items()
            if _role(next(iter(per_seed.values()))) == "causal"
            and next(iter(per_seed.values()))["kind"] == "scheme"
        }
        best = min(causal, key=lambda n: (causal[n], n)) if causal else None
        best_rows = by_policy[best] if best is not None else None
        myopic, bound = by_policy.get(MYOPIC), by_policy.get(BOUND_POLICY)
        for name, per_seed in by_policy.items():
            seeds = sorted(per_seed)
            rs = [per_seed[s] for s in seeds]
            exc = [r["summed_excess_cost"] for r in rs]
            lqr = [r["summed_lqr_cost"] for r in rs]
            first = rs[0]
            is_bound = first["kind"] == "bound"
            share, share_seeds, certified = None, (), True
            if myopic is not None and bound is not None:
                common = [s for s in seeds if s in myopic and s in bound]
                cert = [s for s in common if _certified(bound[s])]
                certified = bool(cert) or not common
                share_seeds = tuple(cert or common)
                if share_seeds:
                    share = share_of_room(
                        [per_seed[s]["summed_excess_cost"] for s in share_seeds],
                        [myopic[s]["summed_excess_cost"] for s in share_seeds],
                        [bound[s]["summed_excess_cost"] for s in share_seeds],
                    )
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
                    gap_excess_pct=_paired(per_seed, ref, "summed_excess_cost"),
                    gap_lqr_pct=_paired(per_seed, ref, "summed_lqr_cost"),
                    unstable_fraction=_nanmean_ci([r["unstable_fraction"] for r in rs]),
                    decision_time_ms=1e3 * _nanmean_ci([r["decision_time_mean_s"] for r in rs])[0],
                    # The bound may be negative (a loose certificate): a plain t-interval.
                    lqr_ci=_t_bounds(lqr) if is_bound else positive_ci(lqr)[1:],
                    excess_ci=_t_bounds(exc) if is_bound else positive_ci(exc)[1:],
                    scenario_name=str(first.get("scenario_name") or first["scenario"]),
                    role=_role(first),
                    noncausal=bool(first.get("noncausal")),
                    best_causal=best,
                    gap_causal_pct=_paired(per_seed, best_rows, "summed_excess_cost"),
                    share=share,
                    share_seeds=share_seeds,
                    share_certified=certified,
                )
            )
    return out


def _certified(row: dict[str, Any]) -> bool:
    """A bound row's ``bound_certified`` (bool, or 1/0 as read back from the CSV; unknown:
    taken as certified)."""
    v = row.get("bound_certified")
    if v is None or v == "":
        return True
    return str(v).lower() in ("1", "true")


def _t_bounds(x: Sequence[float]) -> tuple[float, float]:
    m, h = mean_ci(x)
    return m - h, m + h


def trace_mismatches(rows: Sequence[dict[str, Any]], across_values: bool = False) -> list[str]:
    """Runs whose policies did not all see the same channel trace: per (scenario, value,
    seed), or, with ``across_values`` (a sweep over a parameter that never changes the
    channel, :data:`evaluation.compare.TRACE_NEUTRAL_PARAMS`), per (scenario, seed) across
    every swept value."""
    seen: dict[tuple[str, str, int], set[str]] = {}
    for row in rows:
        value = "*" if across_values else repr(row["value"])
        seen.setdefault((row["scenario"], value, row["seed"]), set()).add(row["trace_sha"])
    return [
        f"{k[0]} seed={k[2]}" if across_values else f"{k[0]} value={k[1]} seed={k[2]}"
        for k, v in seen.items()
        if len(v) > 1
    ]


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


def _gap(g: tuple[float, float] | None, is_ref: bool | None = None) -> str:
    """A paired percent gap ``m [m - h, m + h]``; ``0 (ref.)`` for the row it is measured
    against (``is_ref``; None: any exact zero, as before), ``0`` for an exact tie."""
    if g is None:
        return "n/a"
    m, h = g
    if not math.isfinite(m):
        return "—"
    if m == 0 and (h == 0 or not math.isfinite(h)):
        return "0 (ref.)" if is_ref or is_ref is None else "0"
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
def csv_cell(v: Any) -> Any:
    """A value as a CSV cell: booleans as 0/1, floats as their ``repr`` (exact)."""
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
            w.writerow([csv_cell(row[c]) for c in columns])


def _share(sh: tuple[float, float] | None) -> str:
    if sh is None:
        return "n/a"
    m, h = sh
    if not math.isfinite(m):
        return "n/a"
    if not math.isfinite(h):
        return f"{m:.2f}"
    return f"{m:.2f} [{m - h:.2f}, {m + h:.2f}]"


def _role_text(s: PolicyStats) -> str:
    if s.kind == "bound":
        return "bound, non-causal"
    return s.role + (", non-causal" if s.noncausal else "")


def summary_table(st: Sequence[PolicyStats], reference: str) -> list[str]:
    """Markdown tables for one (scenario, value): the oracle rows (privileged: they read the
    true channel, whatever the CSI settings), then the causal rows (they read only the
    observation), each sorted by mean excess cost. Columns: role, costs, the paired gaps to
    ``reference`` (excess, LQR) and to the best causal scheme (where there is one), unstable
    loop-cycles, decision time and, with the clairvoyant bound, the share of the room."""
    best = next((s.best_causal for s in st if s.best_causal is not None), None)
    sharing = next((s for s in st if s.share is not None), None)
    with_share = sharing is not None
    share_head = ""
    if sharing is not None:
        n_all = max(s.n_seeds for s in st if s.kind == "bound")
        n = len(sharing.share_seeds)
        which = "certified" if sharing.share_certified else "none certified: conservative"
        share_head = f" Share of room, myopic → bound ({n} of {n_all} seeds, {which}) |"
    head = (
        "| Scheme | Role | Summed LQR cost | Summed excess cost | "
        f"Gap to {reference}, excess (%) | Gap, LQR (%) | "
        + (f"Gap to best causal ({best}), excess (%) | " if best else "")
        + "Unstable loop-cycles (%) | Decision time (ms/step) |"
        + share_head
    )
    rule = "|---|:-:|--:|--:|--:|--:|" + ("--:|" if best else "") + "--:|--:|"
    rule += "--:|" if with_share else ""
    lines: list[str] = []
    sections = (
        ("oracle", "Oracle rows (privileged: read the true channel, ignoring the CSI settings)"),
        ("causal", "Causal rows (read only the observation: deployable)"),
    )
    for role, title in sections:
        rows = [s for s in st if (s.role or ("oracle" if s.privileged else "causal")) == role]
        if not rows:
            continue
        lines += [f"*{title}:*", "", head, rule]
        for s in sorted(rows, key=lambda s: (s.excess[0], s.policy)):
            unst = (100 * s.unstable_fraction[0], 100 * s.unstable_fraction[1])
            if not math.isfinite(unst[0]):
                unst_text = "—"
            else:  # a fraction: the t-interval clipped to [0, 100]%
                lo, hi = max(0.0, unst[0] - unst[1]), min(100.0, unst[0] + unst[1])
                unst_text = _ci(unst[0], (lo, hi), 2) if unst[0] > 0 else "0"
            dt = f"{s.decision_time_ms:.3g}" if math.isfinite(s.decision_time_ms) else "—"
            lines.append(
                f"| {s.policy} | {_role_text(s)} | {_ci(s.lqr[0], s.lqr_ci)} | "
                f"{_ci(s.excess[0], s.excess_ci)} "
                f"| {_gap(s.gap_excess_pct, s.policy == reference)} | "
                f"{_gap(s.gap_lqr_pct, s.policy == reference)} | "
                + (f"{_gap(s.gap_causal_pct, s.policy == best)} | " if best else "")
                + f"{unst_text} | {dt} |"
                + (f" {_share(s.share)} |" if with_share else "")
            )
        lines.append("")
    return lines[:-1] if lines else lines


def write_summary(
    path: Path, spec: ReportSpec, outcome: Outcome, st: Sequence[PolicyStats]
) -> None:
    cfg = outcome.config
    seeds = list(spec.seeds)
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
        f"Scenarios: {', '.join(_scenario_label(s, outcome) for s in spec.scenarios)}; "
        f"{len(seeds)} seeds ({_seed_text(seeds)}), one channel trace each, shared by every "
        f"policy; {'/'.join(map(str, steps))} cycles per run"
        + (f"; sweep over `{spec.sweep.param}`" if spec.sweep else "")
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
        f"Gaps to `{spec.reference}` are paired: the mean over seeds of the per-seed percent "
        "gap, with its 95% interval in brackets. *Role* (column `role` of results.csv): "
        "*oracle* rows are privileged schemes that read the true channel of the cycle they "
        "allocate, whatever the CSI settings (upper bounds on what a deployed scheduler can "
        "do, not deployable); *causal* rows (causal schemes and agents) read only the "
        "observation. Each table gives every row's paired gap to the oracle "
        f"`{spec.reference}` and to the *best causal scheme* of its (scenario, value): the "
        "causal scheme (agents excluded, so that they are measured against it) with the "
        "least mean summed excess cost. Decision time: wall-clock of one `predict` call, "
        f"measured with {cfg['runtime']['workers']} parallel worker(s) "
        f"({cfg['runtime']['backend']} backend); it is the only non-deterministic column.",
        "",
    ]
    lines += _share_text(outcome)
    lines += _crn_text(spec, outcome)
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
        lines += [title, "", *summary_table(group, spec.reference), ""]
        lines += _bound_note(outcome.rows, scenario, first.value)
    if spec.sweep is not None and len(spec.sweep.values) > 1:
        lines += _sweep_table(st, spec, outcome)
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


def _crn_text(spec: ReportSpec, outcome: Outcome) -> list[str]:
    """The common-random-numbers check: across every value of a sweep over a parameter that
    never changes the channel (:data:`evaluation.compare.TRACE_NEUTRAL_PARAMS`), else
    within each value."""

    across = (
        spec.sweep is not None
        and spec.sweep.param in TRACE_NEUTRAL_PARAMS
        and len(spec.sweep.values) > 1
    )
    mism = trace_mismatches(outcome.rows, across_values=across)
    unit = "(scenario, seed)" if across else "(scenario, value, seed)"
    if across:
        assert spec.sweep is not None
        where = (
            f"(scenario, seed) across every value of `{spec.sweep.param}` (it changes only "
            "the observation or the scoring, never the channel)"
        )
    else:
        where = "(scenario, value, seed)"
        if spec.sweep is not None and len(spec.sweep.values) > 1:
            where += f"; `{spec.sweep.param}` may change the channel, so values are not compared"
    if mism:
        return [
            f"**WARNING: common random numbers violated: on {len(mism)} {unit} group(s) the "
            f"runs saw different channel traces** (checked per {where}): "
            + "; ".join(mism[:5])
            + ("; ..." if len(mism) > 5 else ""),
            "",
        ]
    return [
        f"Common random numbers verified: on every {where} all runs saw the same channel "
        "gains (hash `trace_sha` in results.csv).",
        "",
    ]


def _share_text(outcome: Outcome) -> list[str]:

    if not any(r["policy"] == BOUND_POLICY for r in outcome.rows):
        return []
    return [
        f"*Dynamic mode, planning:* `{BOUND_POLICY}` is the certified lower bound of the "
        "clairvoyant problem on each trace (`baselines.sequential.lagrangian_bound`: weak "
        "duality of the per-cycle bandwidth constraints, the env's state cap included), "
        "which no policy's cost on that trace is below; `Clairvoyant` is the offline optimum "
        "of the whole trace replayed in the env and `MPC-H<h>` re-plans every cycle over the "
        "next h cycles with perfect lookahead. All three are privileged and **non-causal** "
        "(they read future channels): references, not deployable policies. *Share of room*: "
        f"the part of the room between the myopic optimum (`{MYOPIC}`, which minimizes the "
        "next cycle only) and the bound that a row takes, paired over seeds: "
        "`sum_s (myopic_s - cost_s) / sum_s (myopic_s - bound_s)` (0: myopic, 1: the bound, "
        "below 0: worse than myopic), with a delta-method 95% interval where the room is "
        "significantly positive (`evaluation.report.share_of_room`), over the seeds where "
        "the bound is *certified* (`bound_certified`: no capped alternative is lower, so it "
        "equals the replayed clairvoyant cost). Where it is not (reaching the cap could pay) "
        "the bound is valid but loose, and a share against it would understate every "
        "policy: those seeds are left out of the share (the header says how many remain; "
        "with none certified, all seeds are used and the shares are conservative). The "
        "bound rows' cost intervals are plain t-intervals (a loose bound may be negative).",
        "",
    ]


def _bound_note(rows: Sequence[dict[str, Any]], scenario: str, value: Any) -> list[str]:
    """Per (scenario, value) with bound rows: how tight the certificate is."""
    here = [
        r
        for r in rows
        if r["kind"] == "bound" and r["scenario"] == scenario and repr(r["value"]) == repr(value)
    ]
    if not here:
        return []
    cert = [r for r in here if r["bound"]["certified"]]
    gaps = [r["bound"]["replayed_gap_rel"] for r in cert]
    text = (
        f"Clairvoyant bound certified (no capped alternative is lower) on {len(cert)} of "
        f"{len(here)} seeds"
    )
    if gaps:
        text += (
            f"; there the replayed clairvoyant schedule is within {max(gaps):.1e} "
            "(relative) of the bound"
        )
    loose = [str(r["seed"]) for r in here if not r["bound"]["certified"]]
    if loose:
        text += f"; not certified (valid but loose) on seed(s) {', '.join(loose)}"
    return [text + ".", ""]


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
    "simulated": "simulated quantized control loops (`sc3env/plant_sim/`), measured",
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
                "episode's, so a policy that plans ahead can beat it"
                + (
                    "; how much at most, the clairvoyant bound says (below)."
                    if "Clairvoyant bound" in policies
                    else "."
                )
            )
        lines += [text, ""]
    return lines


def _seed_text(seeds: Sequence[int]) -> str:
    s = sorted(seeds)
    if s == list(range(s[0], s[0] + len(s))) and len(s) > 2:
        return f"{s[0]}–{s[-1]}"
    return ", ".join(map(str, s))


def _sweep_table(st: Sequence[PolicyStats], spec: ReportSpec, outcome: Outcome) -> list[str]:
    """Excess cost (mean ± CI) with one row per policy and one column per swept value."""
    assert spec.sweep is not None
    lines = []
    for scenario in spec.scenarios:
        cell = {(s.policy, repr(s.value)): s for s in st if s.scenario == scenario}
        policies = list(dict.fromkeys(s.policy for s in st if s.scenario == scenario))
        vals = spec.sweep.values
        head = " | ".join(format_value(spec.sweep.param, v) for v in vals)
        lines += [
            f"## {_scenario_label(scenario, outcome)}: summed excess cost against "
            f"{spec.sweep.param}",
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
    path: Path, st: Sequence[PolicyStats], scenario: str, spec: ReportSpec, outcome: Outcome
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
    path: Path, st: Sequence[PolicyStats], scenario: str, spec: ReportSpec, outcome: Outcome
) -> None:
    """Summed excess cost against the swept value, one line (and 95% band) per policy."""
    assert spec.sweep is not None
    plt = _plt()
    sub = [s for s in st if s.scenario == scenario]
    policies = list(dict.fromkeys(s.policy for s in sub))
    colors = _colors(policies)
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in spec.sweep.values)
    xs_all = list(spec.sweep.values) if numeric else list(range(len(spec.sweep.values)))
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    allv: list[float] = []
    bands: list[tuple[Any, np.ndarray, np.ndarray, Any]] = []
    for p in policies:
        pts = [(s.value, s.excess) for s in sub if s.policy == p]
        order = {repr(v): i for i, v in enumerate(spec.sweep.values)}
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
        ax.set_xticks(xs_all, [format_value(spec.sweep.param, v) for v in spec.sweep.values])
        ax.minorticks_off()
    else:
        ax.set_xticks(xs_all, [str(v) for v in spec.sweep.values])
    ax.set_xlabel(_param_label(spec.sweep.param))
    ax.set_ylabel("summed excess cost (mean over cycles)")
    n = sub[0].n_seeds
    ax.set_title(
        f"{_name(scenario, outcome)}: excess cost vs {spec.sweep.param} (mean, 95% CI, {n} seeds)"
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
def write_all(spec: ReportSpec, outcome: Outcome) -> list[Path]:
    """Write every output file of the comparison, as a unit; returns their final paths.

    Everything is written into a staging folder beside ``spec.out``, which then replaces it
    (:func:`evaluation.outputs.staged`): files of an earlier report never survive beside
    these (``--no-plots`` leaves no stale PNGs), and a kill leaves the earlier report whole.
    """
    final = Path(spec.out)
    with staged(final, _owned) as tmp:
        names = _write_files(tmp, spec, outcome)
    outcome.files = [final / n for n in names]
    return outcome.files


SUMMARY_COLUMNS = (
    "scenario",
    "scenario_name",
    "param",
    "value",
    "policy",
    "kind",
    "role",
    "noncausal",
    "n_seeds",
    "n_loops",
    "excess_mean",
    "excess_lo",
    "excess_hi",
    "lqr_mean",
    "lqr_lo",
    "lqr_hi",
    "gap_ref_excess_pct",
    "gap_ref_excess_half_pct",
    "gap_ref_lqr_pct",
    "gap_ref_lqr_half_pct",
    "best_causal",
    "gap_best_causal_excess_pct",
    "gap_best_causal_excess_half_pct",
    "share_of_room",
    "share_of_room_half",
    "share_seeds",
    "unstable_fraction",
    "decision_time_ms",
)
"""Columns of ``summary.csv`` (and of ``summary`` in results.json): one row per (scenario,
value, policy), the numbers of summary.md. ``*_lo``/``*_hi``: 95% interval of the mean
(log space; t-interval for the bound rows); ``*_half_pct``: half-width of the paired 95%
interval of a percent gap; ``gap_ref_*``: to ``--reference`` (the oracle ``JointOptimal``);
``gap_best_causal_*``: to ``best_causal``, the causal scheme with the least mean excess cost
there; ``share_of_room[_half]``: :func:`share_of_room` (dynamic mode, with the clairvoyant
bound) over ``share_seeds`` (space-separated: the seeds where the bound is certified, or
every seed where it is certified on none). Empty (CSV) / null (JSON) where not defined."""


def _stats_row(s: PolicyStats) -> dict[str, Any]:
    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    def pair(g: tuple[float, float] | None) -> tuple[float | None, float | None]:
        return (None, None) if g is None else (num(g[0]), num(g[1]))

    gap_e, gap_l, gap_c, share = (
        pair(s.gap_excess_pct),
        pair(s.gap_lqr_pct),
        pair(s.gap_causal_pct),
        pair(s.share),
    )
    return {
        "scenario": s.scenario,
        "scenario_name": s.scenario_name,
        "param": s.param,
        "value": s.value,
        "policy": s.policy,
        "kind": s.kind,
        "role": s.role,
        "noncausal": s.noncausal,
        "n_seeds": s.n_seeds,
        "n_loops": s.n_loops,
        "excess_mean": num(s.excess[0]),
        "excess_lo": num(s.excess_ci[0]),
        "excess_hi": num(s.excess_ci[1]),
        "lqr_mean": num(s.lqr[0]),
        "lqr_lo": num(s.lqr_ci[0]),
        "lqr_hi": num(s.lqr_ci[1]),
        "gap_ref_excess_pct": gap_e[0],
        "gap_ref_excess_half_pct": gap_e[1],
        "gap_ref_lqr_pct": gap_l[0],
        "gap_ref_lqr_half_pct": gap_l[1],
        "best_causal": s.best_causal,
        "gap_best_causal_excess_pct": gap_c[0],
        "gap_best_causal_excess_half_pct": gap_c[1],
        "share_of_room": share[0],
        "share_of_room_half": share[1],
        "share_seeds": " ".join(map(str, s.share_seeds)),
        "unstable_fraction": num(s.unstable_fraction[0]),
        "decision_time_ms": num(s.decision_time_ms),
    }


def _write_files(out: Path, spec: ReportSpec, outcome: Outcome) -> list[str]:

    cfg = outcome.config
    names: list[str] = []

    def add(name: str) -> Path:
        names.append(name)
        return out / name

    add("config.json").write_text(dumps_json(cfg, indent=2) + "\n")
    write_csv(add("results.csv"), outcome.rows, COLUMNS)
    st = summarize(outcome.rows, spec.reference)
    stats_rows = [_stats_row(s) for s in st]
    write_csv(add("summary.csv"), stats_rows, SUMMARY_COLUMNS)
    rows_json = [r.row | {"per_loop": r.per_loop} for r in outcome.results]
    rows_json += [row for row in outcome.rows if row["kind"] == "bound"]
    payload = {
        "config": cfg,
        "columns": list(COLUMNS),
        "partial": bool(cfg.get("partial")),
        "rows": rows_json,
        "summary_columns": list(SUMMARY_COLUMNS),
        "summary": stats_rows,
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
        note=np.array(
            "row i of the arrays is row i of results.csv (the bound rows, last there, have "
            "none); NaN pads shorter runs"
        ),
    )
    runs_st = [s for s in st if s.kind != "bound"]  # the plots show runs (a bound may be < 0)
    if spec.plots:
        raws = spec.sweep.values if spec.sweep else ("",)
        values = [repr(v) for v in raws]
        done = {r.row["scenario"] for r in outcome.results}
        for scenario in (s for s in spec.scenarios if s in done):
            s = _slug(_name(scenario, outcome))
            plot_cost_by_scheme(add(f"cost_by_scheme_{s}.png"), runs_st, scenario, spec, outcome)
            if spec.sweep is not None and len(spec.sweep.values) > 1:
                name = f"cost_vs_{_slug(spec.sweep.param)}_{s}.png"
                plot_cost_vs_param(add(name), runs_st, scenario, spec, outcome)
            have = {repr(r.row["value"]) for r in outcome.results if r.row["scenario"] == scenario}
            for v, raw in zip(values, raws, strict=True):
                if v not in have:
                    continue
                suffix = f"_{_slug(spec.sweep.param)}_{_slug(raw)}" if spec.sweep else ""
                plot_cdf(add(f"cdf_cost_{s}{suffix}.png"), outcome.results, scenario, v, outcome)
            first = next(v for v in values if v in have)
            plot_allocation(
                add(f"allocation_{s}.png"),
                outcome.results,
                scenario,
                first,
                spec.seeds[0],
                spec.reference,
                outcome,
            )
    summary = add("summary.md")
    outcome.files = [Path(spec.out) / n for n in names]
    write_summary(summary, spec, outcome, st)
    return names
