"""The results of a comparison and what a report needs to know of the run: the table's
columns, one job's result, the outcome of a run, and the run's description
(:class:`ReportSpec`). The report writer (:mod:`evaluation.report`) takes these, never the
command line's arguments; :mod:`evaluation.compare` produces them."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BOUND_POLICY",
    "CELL_COLUMNS",
    "COLUMNS",
    "MYOPIC",
    "ROLES",
    "TIMING_COLUMNS",
    "TRACE_NEUTRAL_PARAMS",
    "JobResult",
    "Outcome",
    "ReportSpec",
    "Sweep",
    "parse_value",
]

CELL_COLUMNS = ("scenario", "param", "value", "seed", "n_loops", "steps")
"""The columns of :data:`COLUMNS` that say which run a row is of (scenario, sweep value, seed)
and its size: a bound row copies them from its run."""
COLUMNS = (
    "policy",
    "kind",
    "privileged",
    *CELL_COLUMNS,
    "summed_excess_cost",
    "summed_lqr_cost",
    "summed_lqr_floor",
    "unstable_fraction",
    "p95_cycle_excess_cost",
    "mean_task_bits",
    "mean_reward",
    "decision_time_mean_s",
    "decision_time_p95_s",
    "wall_time_s",
    "trace_sha",
    "config_sha256",
    "sc3env_version",
    "cost_mode",
    "scenario_name",
    "role",
    "noncausal",
    "bound_certified",
)
"""Columns of ``results.csv`` (costs: summed over loops, mean over cycles). ``cost_mode`` is
the cost model every run is scored with; ``scenario_name`` the scenario's ``name`` (plots and
the report use it; ``scenario`` is the preset or file as given). ``role``: ``oracle`` for a
privileged scheme (it reads the true channel, ignoring the CSI settings: an upper bound on
what a deployed scheduler can do), ``causal`` for a scheme or agent that reads only the
observation (:data:`ROLES`). ``noncausal``: the row reads future channels (``Clairvoyant``,
``MPC-H*`` and the clairvoyant bound of the dynamic mode). Rows of kind ``bound`` are not
runs: the certified lower bound of :func:`baselines.sequential.lagrangian_bound` on the
trace of that seed (``summed_excess_cost``; columns that have no meaning for it are empty);
``bound_certified`` (those rows only) says whether it is tight (no capped alternative is
lower: it equals the replayed clairvoyant schedule's cost) or valid but loose."""

ROLES = ("oracle", "causal")
"""Values of the ``role`` column."""
BOUND_POLICY = "Clairvoyant bound"
"""The ``policy`` of the bound rows (kind ``bound``)."""
MYOPIC = "JointOptimal"
"""The myopic optimum of the dynamic mode: the share of the room is measured from it."""
TRACE_NEUTRAL_PARAMS = frozenset(
    {
        "csi_delay",
        "csi_noise_std_db",
        "csi_estimation_nmse",
        "csi_history",
        "csi_age_feature",
        "cost_mode",
        "time_control",
        "unstable_penalty",
    }
)
"""Swept parameters that never change the channel (``docs/csi.md``, random streams): the
common-random-numbers check then requires one trace per (scenario, seed) across all their
values; any other sweep (bandwidth, loops, speeds, ...) is checked within each value."""

TIMING_COLUMNS = ("decision_time_mean_s", "decision_time_p95_s", "wall_time_s")
"""Measured wall-clock columns: the only ones that differ between identical runs."""


@dataclass(frozen=True)
class Sweep:
    """One swept env kwarg (a :class:`sc3env.scenario.Scenario` field or ``n_loops``)."""

    param: str
    values: tuple[Any, ...]

    @classmethod
    def parse(cls, text: str) -> Sweep:
        name, sep, rest = text.partition("=")
        if not sep or not name.strip() or not rest.strip():
            raise ValueError(f"--sweep wants PARAM=v1,v2,..., got {text!r}")
        values = tuple(parse_value(v) for v in rest.split(",") if v.strip())
        if len(set(map(repr, values))) != len(values):
            raise ValueError(f"--sweep {name}: repeated values in {rest!r}")
        return cls(name.strip(), values)


@dataclass(frozen=True)
class ReportSpec:
    """What a report needs to know of the run behind its results."""

    out: Path
    """The report's folder."""
    scenarios: tuple[str, ...]
    seeds: tuple[int, ...]
    reference: str
    """Policy the gaps are measured against."""
    sweep: Sweep | None = None
    plots: bool = True


def parse_value(text: str) -> Any:
    """``"4"`` -> 4, ``"2e5"`` -> 200000.0, ``"true"`` -> True, anything else a string."""
    s = text.strip()
    if re.fullmatch(r"[+-]?\d+", s):
        return int(s)
    if s.lower() in ("true", "false"):
        return s.lower() == "true"
    try:
        return float(s)
    except ValueError:
        return s


@dataclass
class JobResult:
    """A job's row plus the per-cycle arrays behind the plots."""

    index: int
    row: dict[str, Any]
    per_loop: dict[str, list[float]]
    cycle_excess: np.ndarray
    cycle_lqr: np.ndarray
    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    stable: np.ndarray
    cpu_hz: np.ndarray | None = None
    """``(steps, K)`` CPU of each loop (what the allocation plot shows when it is shared)."""
    bound: dict[str, Any] | None = None
    """``Clairvoyant`` runs: its certified lower bound on this trace (``bound``, mean summed
    excess per cycle), ``cap_can_pay``, ``objective`` (the plan's) and ``solver_margin``."""


@dataclass
class Outcome:
    """What :func:`run` produced."""

    rows: list[dict[str, Any]]
    results: list[JobResult]
    config: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    meta: dict[tuple[str, str], dict[str, Any]] = field(default_factory=dict)
    """:func:`scenario_meta` of the run (names, cost modes, shared CPU)."""
