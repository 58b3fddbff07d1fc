"""How close real quantized loops get to the paper's LQR bound (``evaluate.py bound --out DIR``).

One concept (hence its size): the bound-against-simulation study, sweeps, tables and plots.

The paper's cost (eq. (9)) is a lower bound from rate-cost theory (Kostina & Hassibi 2019).
This runs the simulated code-controllers of :mod:`sc3env.plant_sim` and writes to ``DIR``:

* ``bound_sweep.csv``, ``bound_cost_vs_rate.png``, ``bound_gap.png``: the measured long-run
  cost against the bound over constant rates ``D`` for the paper's plant (``n = 100``,
  ``A = 2^(1/2) I``), an anisotropic diagonal ``n = 100`` plant, a random non-normal ``n = 10``
  plant and a scalar plant, for each code (``ecsq``, ``ecdq``, ``fixed``), with the gap in dB
  (of the excess cost over ``tr(Sigma S)``) and in bits per dimension (the extra rate the code
  needs for the cost the bound promises).
* ``stability.csv``, ``stability_thresholds.csv``, ``stability_growth.png``,
  ``stability_threshold_vs_intrinsic.png``: the growth rate of a far-out state against ``D``
  and the rate at which each loop actually loses stability, against ``log2|det A|``.
* ``dynamic_trace.csv``, ``dynamic_vs_simulated.png``: the dynamic cost model (note section
  4, :func:`sc3env.control.dynamic_cost`) against the simulated cost under a time-varying rate
  trace, with correlation and mean error.
* ``summary.md`` with these numbers and the simulator's speed; ``config.json`` (seed,
  parameters, versions). One ``--seed`` fixes every draw (plants, traces, noise, dither).

Estimators. Each replica is an independent loop; a long-run mean is the mean over replicas of
each replica's time average after a warm-up, and its standard error is the replicas' spread
over ``sqrt(replicas)`` (batch means with one batch per replica, so autocorrelation inside a
run does not bias it). The raw cost ``x^T Q x + u^T R u`` carries the process-noise term; the
separation identity ``J = tr(Sigma S) + lim avg E[e^T A^T M A e]`` gives a twin estimator free
of it (:attr:`~sc3env.plant_sim.SimulatedCost.error_cost`), used for the gaps; both are
written and both are checked against the bound.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from evaluation.cli import fail, parse
from evaluation.plotting import pyplot
from evaluation.report import csv_cell
from sc3env import ENV_ID
from sc3env.control import Plant, dynamic_cost, dynamic_entropy_step, lqr_cost_bound
from sc3env.plant_sim import (
    AUTO_ENTROPY_MIN_DIM,
    ZOOM,
    SimulatedCost,
    diagonal_plant,
    isotropic_plant,
    random_plant,
    resolve_code,
    scalar_plant,
)
from sc3env.provenance import git_commit, package_versions

__all__ = ["Args", "CliArgs", "PlantCase", "main", "parse_args", "run"]

CODES = ("ecsq", "ecdq", "fixed")
PAPER_OPERATING_BITS = 1012.0
"""``D*`` of the paper's scheme at ``B_max = 1 MHz`` (note section 1): its operating point."""


@dataclass(frozen=True)
class Args:
    """Options of ``evaluate.py bound``."""

    out: Path
    """Output directory (created)."""
    seed: int = 0
    """Seeds everything: plants, rate traces, process noise, dither."""
    quick: bool = False
    """Few rates, replicas and cycles: a smoke run for tests (numbers are rough)."""
    replicas: int = 16
    """Independent replicas per rate (the error bars come from their spread)."""
    cycles: int = 1500
    """Cycles per replica in the constant-rate sweep, after the warm-up."""
    warmup: int = 400
    """Cycles discarded before averaging."""
    trace_cycles: int = 600
    """Length of the time-varying rate trace."""
    trace_replicas: int = 64
    """Replicas that run the trace (the simulated cost is their mean)."""
    progress: bool = True
    """Show progress bars (tqdm, on stderr)."""

    def __post_init__(self) -> None:
        for name in ("replicas", "cycles", "trace_cycles", "trace_replicas"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be >= 2, got {getattr(self, name)}")
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup}")


_SIZES = ("replicas", "cycles", "warmup", "trace_cycles", "trace_replicas")


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``evaluate.py bound`` (one flag per field, its docstring the
    help): :meth:`to_args` turns it into :class:`Args`."""

    out: Path
    """output directory (created)"""
    seed: int = Args.seed
    """seeds everything: plants, rate traces, process noise, dither"""
    replicas: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 16)")
    ] = None
    """independent replicas per rate (the error bars come from their spread)"""
    cycles: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 1500)")
    ] = None
    """cycles per replica in the constant-rate sweep, after the warm-up"""
    warmup: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 400)")
    ] = None
    """cycles discarded before averaging"""
    trace_cycles: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 600)")
    ] = None
    """length of the time-varying rate trace"""
    trace_replicas: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 64)")
    ] = None
    """replicas that run the trace (the simulated cost is their mean)"""
    quick: bool = False
    """a fast smoke run (rough numbers); sets the sizes itself"""
    progress: bool = True
    """show progress bars (tqdm, on stderr)"""

    def to_args(self) -> Args:
        """The checked :class:`Args` (``ValueError`` naming the flag)."""
        given = [f"--{n.replace('_', '-')}" for n in _SIZES if getattr(self, n) is not None]
        if self.quick and given:
            raise ValueError(
                f"--quick sets the sizes itself: give it or {', '.join(given)}, not both"
            )
        if self.quick:
            return Args(
                out=self.out,
                seed=self.seed,
                quick=True,
                replicas=4,
                cycles=40,
                warmup=10,
                trace_cycles=40,
                trace_replicas=4,
                progress=self.progress,
            )
        return Args(
            out=self.out,
            seed=self.seed,
            progress=self.progress,
            **{n: getattr(self, n) for n in _SIZES if getattr(self, n) is not None},
        )


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line (:class:`CliArgs`); a bad argument prints one
    line and exits 2."""
    prog = "evaluate.py bound"
    description = "Simulated quantized loops against the paper's LQR bound."
    cli = parse(CliArgs, argv, prog=prog, description=description)
    try:
        return cli.to_args()
    except ValueError as exc:
        fail(prog, exc)


# --------------------------------------------------------------------------------------------
# Plants
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PlantCase:
    """A plant of the study and the constant rates it is swept over."""

    key: str
    label: str
    plant: Plant
    rates: np.ndarray
    """Constant task bits per cycle ``D`` of the sweep."""
    stability_grid: np.ndarray
    """Rates at which the growth of a far-out state is measured."""

    @property
    def n(self) -> int:
        return self.plant.n_state

    @property
    def a(self) -> float:
        return self.plant.log2_det_a


def _cases(args: Args, seeds: np.random.SeedSequence) -> list[PlantCase]:
    rng_random, rng_diag = (np.random.default_rng(s) for s in seeds.spawn(2))
    per_dim = np.array([0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0])
    per_dim_10 = np.array([0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0])
    scalar_rates = np.array([2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0, 12.0])
    if args.quick:
        per_dim, per_dim_10 = np.array([0.5, 2.0, 6.0]), np.array([1.0, 3.0])
        scalar_rates = np.array([3.0, 8.0])
    diag_a = np.exp2(50.0 * rng_diag.dirichlet(np.ones(100)))
    paper = Plant.paper()
    grid_100 = 50.0 + 100.0 * np.linspace(-0.1, 0.5, 5 if args.quick else 31)
    return [
        PlantCase(
            "paper",
            "paper: n=100, A=2^(1/2) I, Σ=0.01 I",
            paper,
            np.concatenate([50.0 + 100.0 * per_dim, [PAPER_OPERATING_BITS]]),
            grid_100,
        ),
        PlantCase(
            "diag100",
            "diagonal n=100, log2|det A|=50 (spread modes)",
            diagonal_plant(diag_a, 0.01),
            50.0 + 100.0 * per_dim,
            grid_100,
        ),
        PlantCase(
            "random10",
            "random non-normal n=10, log2|det A|=5",
            random_plant(10, 5.0, rng_random),
            5.0 + 10.0 * per_dim_10,
            5.0 + 10.0 * np.linspace(-0.2, 1.0, 5 if args.quick else 25),
        ),
        PlantCase(
            "scalar",
            "scalar a=2 (log2|a|=1), σ²=1",
            scalar_plant(2.0, 1.0),
            scalar_rates,
            np.arange(0.25, 6.01, 1.0 if args.quick else 0.25),
        ),
    ]


def _family(args: Args, seeds: np.random.SeedSequence) -> list[tuple[str, Plant]]:
    """Plants of several intrinsic rates, for the threshold-vs-``log2|det A|`` figure."""
    rngs = [np.random.default_rng(s) for s in seeds.spawn(4)]
    scalar = [scalar_plant(2.0**b, 1.0) for b in ((1.0,) if args.quick else (0.5, 1, 2, 3))]
    rand = [
        random_plant(10, a, r)
        for a, r in zip((5.0,) if args.quick else (2.5, 5.0, 10.0, 20.0), rngs, strict=False)
    ]
    iso = [isotropic_plant(100, a, 0.01) for a in ((25.0,) if args.quick else (25.0, 50.0, 100.0))]
    return (
        [("scalar", p) for p in scalar]
        + [("random n=10", p) for p in rand]
        + [("isotropic n=100", p) for p in iso]
    )


# --------------------------------------------------------------------------------------------
# Measurements
# --------------------------------------------------------------------------------------------
def _equivalent_rate(excess: float, n: int, a: float, scale: float) -> float:
    """The rate at which the bound's excess equals ``excess``: ``l^{-1}`` (eq. (9))."""
    if not (math.isfinite(excess) and excess > 0):
        return math.inf if excess == 0 else math.nan
    return a + 0.5 * n * math.log2(1.0 + scale / excess)


def sweep(case: PlantCase, code: str, args: Args, seed: int, bar: Any) -> list[dict[str, Any]]:
    """Long-run cost at each constant rate of ``case`` (one batched simulator for all)."""
    d = case.rates[:, None]
    r = args.replicas
    sim = SimulatedCost(case.plant, seed, batch_shape=(d.shape[0], r), code=code)
    half = args.cycles // 2
    sums = {k: np.zeros((d.shape[0], r)) for k in ("cost", "err", "bits", "h1", "h2")}
    bits_max = np.zeros((d.shape[0], r))
    for i in range(args.warmup + args.cycles):
        cost = sim.step(d)
        if i >= args.warmup:
            j = i - args.warmup
            err = sim.error_cost
            sums["cost"] += cost
            sums["err"] += err
            sums["bits"] += sim.bits_used
            sums["h1" if j < half else "h2"] += err
            bits_max = np.maximum(bits_max, sim.bits_used)
        if i % 50 == 0:
            bar.update(min(50, args.warmup + args.cycles - i))
    p = case.plant
    bound = sim.bound(d)[:, 0]
    rows = []
    for k, dk in enumerate(case.rates):
        dead = bool(np.any(sim.diverged[k]))
        cost = sums["cost"][k] / args.cycles
        err = sums["err"][k] / args.cycles
        h1 = sums["h1"][k] / half
        h2 = sums["h2"][k] / (args.cycles - half)
        with np.errstate(invalid="ignore"):  # inf - inf in the spread of diverged replicas
            se = float(cost.std(ddof=1) / math.sqrt(r))
            err_m, err_se = float(err.mean()), float(err.std(ddof=1) / math.sqrt(r))
        ex_bound = float(bound[k] - p.lqr_floor)
        with np.errstate(invalid="ignore"):
            drift = float(np.mean(h2 - h1))
            drift_se = float(np.std(h2 - h1, ddof=1) / math.sqrt(r))
        d_eq = _equivalent_rate(err_m, p.n_state, p.log2_det_a, p.lqr_scale)
        # Unstable: a replica diverged, or the error cost still grows (an unstable loop grows
        # geometrically: the 2nd half's mean is orders of magnitude above the 1st; the median
        # over replicas keeps rare large excursions of a stable loop from looking unstable).
        with np.errstate(divide="ignore", invalid="ignore"):
            growing = bool(np.median(h2 / h1) > 10.0)
        ok = not dead and not growing and math.isfinite(err_m)
        rows.append(
            {
                "plant": case.key,
                "code": resolve_code(code, p.n_state),
                "n": p.n_state,
                "log2_det_a": p.log2_det_a,
                "task_bits": float(dk),
                "excess_bits_per_dim": (float(dk) - p.log2_det_a) / p.n_state,
                "bound": float(bound[k]),
                "excess_bound": ex_bound,
                "stable": ok,
                "cost": float(cost.mean()) if ok else math.inf,
                "cost_se": se if ok else math.nan,
                "cost_sep": p.lqr_floor + err_m if ok else math.inf,
                "excess": err_m if ok else math.inf,
                "excess_se": err_se if ok else math.nan,
                "gap_db": 10.0 * math.log10(err_m / ex_bound) if ok and err_m > 0 else math.inf,
                "gap_db_se": 10.0 / math.log(10.0) * err_se / err_m if ok and err_m > 0 else 0.0,
                "gap_bits_per_dim": (float(dk) - d_eq) / p.n_state if ok else math.inf,
                "bits_used_mean": float(sums["bits"][k].mean() / args.cycles),
                "bits_used_max": float(bits_max[k].max()),
                "diverged_frac": float(np.mean(sim.diverged[k])),
                "converged": bool(ok and abs(drift) <= 4.0 * drift_se + 0.02 * abs(err_m)),
                "replicas": r,
                "cycles": args.cycles,
            }
        )
    return rows


def growth_rates(
    plant: Plant, code: str, grid: np.ndarray, seed: int, cycles: int = 40
) -> np.ndarray:
    """``log2 |x|^2`` growth per cycle from a far-out state (scale ``1e12``), per rate.

    Far out, the process noise is negligible and the code-controller is scale invariant
    (every step and range follows the model covariance), so the growth rate is the loop's
    Lyapunov exponent: positive where it cannot be stabilized at that rate.
    """
    replicas = 4
    sim = SimulatedCost(plant, seed, batch_shape=(grid.size, replicas), code=code)
    sim.reset(seed, initial_scale=1e12)
    start = np.log2(sim.state_norm2())
    for _ in range(cycles):
        sim.step(grid[:, None])
    return ((np.log2(sim.state_norm2()) - start) / cycles).mean(axis=1)


def threshold(grid: np.ndarray, growth: np.ndarray) -> float:
    """Lowest rate above which the growth stays negative (linear zero crossing)."""
    pos = np.nonzero(growth >= 0)[0]
    if pos.size == 0:
        return float(grid[0])
    i = int(pos.max())
    if i + 1 >= grid.size:
        return math.nan
    g0, g1 = growth[i], growth[i + 1]
    return float(grid[i] + (grid[i + 1] - grid[i]) * g0 / (g0 - g1))


def rate_trace(n: int, a: float, cycles: int, rng: np.random.Generator) -> np.ndarray:
    """A time-varying task-bit trace: log-normal Gauss-Markov fading around ``a + 0.8 n``
    bits (coefficient 0.95, so a few dozen cycles of memory) with outage bursts of 2-5 cycles
    at ``0.3 a`` (below the intrinsic rate) about every 100 cycles."""
    s = np.empty(cycles)
    s[0] = rng.standard_normal()
    for i in range(1, cycles):
        s[i] = 0.95 * s[i - 1] + math.sqrt(1 - 0.95**2) * rng.standard_normal()
    d = a + 0.8 * n * np.exp(0.6 * s - 0.18)
    i = 30
    while i < cycles:
        length = int(rng.integers(2, 6))
        d[i : i + length] = 0.3 * a
        i += int(rng.integers(70, 130))
    return d


def dynamic_comparison(
    plant: Plant,
    code: str,
    trace: np.ndarray,
    replicas: int,
    seed: int,
    gap_bits: np.ndarray,
    gap_db: float,
) -> dict[str, Any]:
    """Simulated per-cycle cost (mean over replicas) vs the dynamic model on one trace.

    Besides the model itself, two calibrations from the constant-rate sweep: ``calibrated``
    runs the model at ``D_i - n g(D_i)``, ``g`` the measured stationary gap (bits/dim) at the
    cycle's own rate (clamped to the swept range), and ``scaled`` multiplies the model's excess
    by ``10^(gap_db / 10)``, the measured gap (dB) at the trace's mean rate.
    """
    n, a = plant.n_state, plant.log2_det_a
    nv, root, floor = plant.noise_entropy_power, plant.det_m_root, plant.lqr_floor
    sim = SimulatedCost(plant, seed, batch_shape=(replicas,), code=code)
    raw = np.empty((trace.size, replicas))
    sep = np.empty((trace.size, replicas))
    model = np.empty(trace.size)
    model_cal = np.empty(trace.size)
    ent = ent_cal = nv  # P_0 = Sigma_v: the prior's entropy power is N(v)
    for i, d in enumerate(trace):
        raw[i] = sim.step(d)
        sep[i] = floor + sim.error_cost
        ent = float(dynamic_entropy_step(ent, d, n, a, nv))
        model[i] = float(dynamic_cost(ent, n, root, nv, floor))
        ent_cal = float(dynamic_entropy_step(ent_cal, max(d - n * gap_bits[i], 0.0), n, a, nv))
        model_cal[i] = float(dynamic_cost(ent_cal, n, root, nv, floor))
    sim_mean = raw.mean(axis=1)
    sep_mean = sep.mean(axis=1)
    model_scaled = floor + (model - floor) * 10.0 ** (gap_db / 10.0)
    ok = np.isfinite(sep_mean) & np.isfinite(model) & np.isfinite(model_cal)

    def corr(u: np.ndarray, v: np.ndarray) -> float:
        return float(np.corrcoef(u[ok], v[ok])[0, 1]) if ok.sum() > 2 else math.nan

    ex_sim = np.maximum(sep_mean - floor, 1e-300)
    per_replica = [
        corr(raw[:, j], model) for j in range(replicas) if np.all(np.isfinite(raw[ok, j]))
    ]
    return {
        "trace": trace,
        "sim_raw_mean": sim_mean,
        "sim_sep_mean": sep_mean,
        "sim_p10": np.percentile(raw, 10, axis=1),
        "sim_p90": np.percentile(raw, 90, axis=1),
        "model": model,
        "model_calibrated": model_cal,
        "model_scaled": model_scaled,
        "bound": lqr_cost_bound(trace, n, a, plant.lqr_scale, floor),
        "corr": corr(sim_mean, model),
        "corr_sep": corr(sep_mean, model),
        "corr_log_excess": corr(np.log(ex_sim), np.log(np.maximum(model - floor, 1e-300))),
        "corr_calibrated": corr(sep_mean, model_cal),
        "corr_scaled": corr(sep_mean, model_scaled),
        "mean_rel_error_scaled": float(np.mean((sep_mean / model_scaled - 1.0)[ok])),
        "corr_single_replica_mean": float(np.mean(per_replica)) if per_replica else math.nan,
        "mean_error": float(np.mean((sep_mean - model)[ok])),
        "mean_rel_error": float(np.mean((sep_mean / model - 1.0)[ok])),
        "median_ratio": float(np.median((sep_mean / model)[ok])),
        "mean_rel_error_calibrated": float(np.mean((sep_mean / model_cal - 1.0)[ok])),
        "mean_sim": float(np.mean(sep_mean[ok])),
        "mean_model": float(np.mean(model[ok])),
        "min_sim_over_model": float(np.min((sep_mean / model)[ok])),
        "gap_bits_per_dim_mean": float(np.mean(gap_bits)),
        "gap_db_used": gap_db,
        "diverged_frac": float(np.mean(sim.diverged)),
    }


def speed(seed: int, quick: bool) -> dict[str, Any]:
    """Cycles per second of the simulator on the paper's plant, against a plain env step."""
    out: dict[str, Any] = {}
    reps = 5 if quick else 100
    for k in (1, 4) if quick else (1, 4, 16):
        sim = SimulatedCost([Plant.paper()] * k, seed)
        bits = np.full(k, 300.0)
        for _ in range(3):
            sim.step(bits)
        t0 = time.perf_counter()
        for _ in range(reps):
            sim.step(bits)
        out[f"sim_ms_per_step_K{k}"] = 1e3 * (time.perf_counter() - t0) / reps
    batch = 32 if quick else 256
    sim = SimulatedCost(Plant.paper(), seed, batch_shape=(batch,))
    t0 = time.perf_counter()
    for _ in range(max(reps // 10, 3)):
        sim.step(300.0)
    out["sim_batch"] = batch
    out["sim_loop_cycles_per_s_batch"] = batch * max(reps // 10, 3) / (time.perf_counter() - t0)
    # The stationary cost mode's work per step: the bound for K = 4 loops.
    t0 = time.perf_counter()
    for _ in range(reps * 10):
        lqr_cost_bound(np.full(4, 300.0), 100, 50.0, 1.0, 1.0)
    out["bound_ms_per_step_K4"] = 1e3 * (time.perf_counter() - t0) / (reps * 10)
    try:  # a plain env step (stationary cost), if the env is available in this checkout
        import gymnasium as gym

        import sc3env  # noqa: F401  (registers the env, if it exists)

        env = gym.make(ENV_ID, n_loops=4, cost_mode="stationary")
        env.reset(seed=seed)
        action = env.action_space.sample()
        for _ in range(3):
            env.step(action)
        t0 = time.perf_counter()
        for _ in range(reps):
            env.step(action)
        out["env_ms_per_step_K4"] = 1e3 * (time.perf_counter() - t0) / reps
        env.close()
        from sc3env.scenario import register_cost_mode

        register_cost_mode("simulated", "sc3env.plant_sim:SimulatedCostModel")
        env = gym.make(ENV_ID, n_loops=4, cost_mode="simulated")
        env.reset(seed=seed)
        for _ in range(3):
            env.step(action)
        t0 = time.perf_counter()
        for _ in range(reps):
            env.step(action)
        out["env_simulated_ms_per_step_K4"] = 1e3 * (time.perf_counter() - t0) / reps
        env.close()
    except Exception as exc:  # the env is built by another module; report its absence
        out["env_ms_per_step_K4"] = None
        out["env_unavailable"] = f"{type(exc).__name__}: {exc}"
    return out


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------
def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(rows[0]))
        for row in rows:
            w.writerow([csv_cell(v) for v in row.values()])


_STYLE = {
    "ecsq": {"color": "tab:blue", "marker": "o", "label": "ECSQ (entropy-coded, centroid)"},
    "ecdq": {"color": "tab:green", "marker": "s", "label": "ECDQ (dithered, entropy-coded)"},
    "fixed": {"color": "tab:red", "marker": "^", "label": "fixed-rate uniform (zooming)"},
}


def _finite(x: Sequence[float]) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    return np.where(np.isfinite(a), a, np.nan)


def plot_sweep(cases: list[PlantCase], rows: list[dict[str, Any]], out: Path) -> None:
    plt = pyplot(font_size=9.5, legend_size=8.0)
    fig, axes = plt.subplots(2, 2, figsize=(10.5, 7.5))
    for ax, case in zip(axes.ravel(), cases, strict=True):
        p = case.plant
        d = np.geomspace(p.log2_det_a + 0.02 * p.n_state, case.rates.max() * 1.05, 300)
        ax.plot(d, lqr_cost_bound(d, p.n_state, p.log2_det_a, p.lqr_scale, p.lqr_floor), "k-")
        ax.plot([], [], "k-", label="bound l(D), eq. (9)")
        ax.axhline(p.lqr_floor, color="gray", ls=":", lw=1, label="floor tr(ΣS)")
        ax.axvline(p.log2_det_a, color="gray", ls="--", lw=1, label="log2|det A|")
        for code in CODES:
            rs = [r for r in rows if r["plant"] == case.key and r["code"] == code]
            x = np.array([r["task_bits"] for r in rs])
            y = _finite([r["cost_sep"] for r in rs])
            e = _finite([2.0 * r["excess_se"] for r in rs])
            st = _STYLE[code]
            ax.errorbar(x, y, yerr=e, ls="-", lw=1, ms=4, capsize=2, **st)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("task bits per cycle D (bits/cycle)")
        ax.set_ylabel("long-run LQR cost per cycle")
        ax.set_title(case.label, fontsize=9)
    axes[0, 0].legend(loc="upper right")
    fig.suptitle(
        "Measured long-run cost of real quantized loops vs the rate-cost lower bound "
        "(±2 s.e.; missing points: unstable)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(out / "bound_cost_vs_rate.png")
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    marks = {"paper": "-", "diag100": "--", "random10": "-.", "scalar": ":"}
    for case in cases:
        for code in CODES:
            rs = [r for r in rows if r["plant"] == case.key and r["code"] == code]
            x = np.array([r["excess_bits_per_dim"] for r in rs])
            st = dict(_STYLE[code])
            st.pop("label")
            lab = f"{case.key} / {code}"
            axes[0].plot(x, _finite([r["gap_db"] for r in rs]), ls=marks[case.key], ms=3.5, **st)
            axes[1].plot(
                x,
                _finite([r["gap_bits_per_dim"] for r in rs]),
                ls=marks[case.key],
                ms=3.5,
                label=lab,
                **st,
            )
    axes[0].axhline(10 * math.log10(math.pi * math.e / 6), color="k", lw=0.8, ls=":")
    axes[0].text(
        0.02, 0.03, "dotted: 1.53 dB / 0.254 bits, the scalar quantizer's space-filling loss",
        transform=axes[0].transAxes, fontsize=7.5,
    )  # fmt: skip
    axes[1].axhline(0.5 * math.log2(math.pi * math.e / 6), color="k", lw=0.8, ls=":")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("rate above the intrinsic rate, (D − log2|det A|)/n (bits/dim/cycle)")
    axes[0].set_ylim(0.0, 16.0)
    axes[0].set_ylabel("gap of the excess cost over tr(ΣS) (dB)")
    axes[1].set_yscale("log")
    axes[1].set_ylabel("extra rate for the bound's cost (bits/dim/cycle)")
    axes[1].legend(fontsize=6.5, ncol=2, loc="upper left")
    fig.suptitle(
        "Gap of real codes to the bound (line style: plant; colour: code; off-scale or "
        "missing: > 16 dB or unstable)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(out / "bound_gap.png")
    plt.close(fig)


def plot_stability(
    cases: list[PlantCase],
    growth: dict[tuple[str, str], np.ndarray],
    family: list[dict[str, Any]],
    out: Path,
) -> None:
    plt = pyplot(font_size=9.5, legend_size=8.0)
    fig, axes = plt.subplots(1, len(cases), figsize=(13, 3.6), sharey=False)
    for ax, case in zip(axes, cases, strict=True):
        for code in CODES:
            st = _STYLE[code]
            ax.plot(case.stability_grid, growth[(case.key, code)], ms=3, **st)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.axvline(case.a, color="gray", ls="--", lw=1, label="log2|det A|")
        ax.set_xlabel("task bits per cycle D (bits/cycle)")
        ax.set_title(case.key, fontsize=9)
    axes[0].set_ylabel("growth of log2|x|² (bits/cycle)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Growth rate of a far-out state: > 0 means the loop cannot be stabilized")
    fig.tight_layout()
    fig.savefig(out / "stability_growth.png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4.6))
    kinds = {"scalar": "o", "random n=10": "s", "isotropic n=100": "D"}
    top = max(r["log2_det_a"] for r in family)
    ax.plot([0.3, top * 1.3], [0.3, top * 1.3], "k-", lw=1, label="D = log2|det A| (theorem)")
    for code in ("ecsq", "fixed"):
        for kind, mk in kinds.items():
            rs = [r for r in family if r["code_requested"] == code and r["family"] == kind]
            ax.plot(
                [r["log2_det_a"] for r in rs],
                _finite([r["threshold_bits"] for r in rs]),
                marker=mk,
                color=_STYLE[code]["color"],
                ls="none",
                ms=6,
                mfc="none" if code == "fixed" else _STYLE[code]["color"],
                label=f"{kind}, {code}",
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("intrinsic rate log2|det A| (bits/cycle)")
    ax.set_ylabel("measured stability threshold (bits/cycle)")
    ax.set_title("Rate at which real loops lose stability", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "stability_threshold_vs_intrinsic.png")
    plt.close(fig)


def plot_dynamic(dyn: dict[str, dict[str, Any]], out: Path) -> None:
    plt = pyplot(font_size=9.5, legend_size=8.0)
    keys = list(dyn)
    fig, axes = plt.subplots(2, len(keys), figsize=(6.5 * len(keys), 6.2), squeeze=False)
    for j, key in enumerate(keys):
        res = dyn[key]
        i = np.arange(res["trace"].size)
        ax = axes[0, j]
        ax.plot(i, res["trace"], color="tab:purple", lw=1)
        ax.axhline(res["log2_det_a"], color="gray", ls="--", lw=1, label="log2|det A|")
        ax.set_ylabel("task bits D_i (bits/cycle)")
        ax.set_title(f"{key}: rate trace", fontsize=9)
        ax.legend(fontsize=7)
        ax = axes[1, j]
        ax.fill_between(
            i, res["sim_p10"], res["sim_p90"], color="tab:blue", alpha=0.2, lw=0,
            label="simulated, 10-90% of replicas",
        )  # fmt: skip
        ax.plot(i, res["sim_sep_mean"], color="tab:blue", lw=1.2, label="simulated (mean)")
        ax.plot(i, res["model"], color="k", lw=1, label="dynamic model (note §4)")
        ax.plot(
            i, res["model_calibrated"], color="tab:orange", lw=1, ls="--",
            label="dynamic model at D − n·gap(D)",
        )  # fmt: skip
        ax.plot(
            i, res["model_scaled"], color="tab:green", lw=1, ls=":",
            label=f"dynamic model, excess x {10 ** (res['gap_db_used'] / 10):.2f}",
        )  # fmt: skip
        ax.set_yscale("log")
        ax.set_xlabel("cycle i")
        ax.set_ylabel("cost of cycle i")
        ax.set_title(
            f"corr {res['corr_sep']:.3f}, mean rel. error {100 * res['mean_rel_error']:+.0f}%",
            fontsize=9,
        )
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "dynamic_vs_simulated.png")
    plt.close(fig)


def _g(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return "unstable" if x > 0 else "-inf"
    return f"{x:.{digits}g}"


def write_summary(
    path: Path,
    args: Args,
    cases: list[PlantCase],
    rows: list[dict[str, Any]],
    thresholds: list[dict[str, Any]],
    family: list[dict[str, Any]],
    dyn: dict[str, dict[str, Any]],
    spd: dict[str, Any],
) -> None:
    lines = [
        "# Real quantized loops vs the paper's LQR bound",
        "",
        f"seed {args.seed}; {args.replicas} replicas x {args.cycles} cycles after a "
        f"{args.warmup}-cycle warm-up per rate"
        + (" (QUICK run: rough numbers)." if args.quick else "."),
        "",
        "The bound `l(D) = n N(v)|det M|^(1/n) / (2^(2(D - log2|det A|)/n) - 1) + tr(ΣS)` is a "
        "lower bound (Kostina & Hassibi 2019). The loops run a real code-controller: the "
        "prediction error is transformed to the eigenbasis of its weighted model covariance, "
        "bits are reverse-water-filled over the components, quantized by a uniform scalar "
        "quantizer and sent in at most `D` bits *every cycle* (a Shannon-Fano-Elias/arithmetic "
        "codeword; overflow coarsens all steps by a coded global scale, else falls back to a "
        "fixed-rate zooming code; leftover bits refine cells); "
        "the actuator runs certainty-equivalent LQR. `auto` = `ecsq` for n >= "
        f"{AUTO_ENTROPY_MIN_DIM}, `fixed` below.",
        "",
        "Gap in dB: `10 log10(excess / excess_bound)` with `excess = cost - tr(ΣS)`. Gap in "
        "bits/dim: `(D - D_eq)/n`, `D_eq` the rate at which the bound equals the measured "
        "cost. The measured cost is the separation-identity estimator (`tr(ΣS) + mean e^T A^T "
        "M A e`); the raw `x^T Q x + u^T R u` mean is in the CSV and agrees within its larger "
        "error bar. A scalar quantizer at high rate is 1.53 dB / 0.254 bits/dim above the "
        "bound (space-filling loss).",
        "",
        "## Gap to the bound (constant rates)",
        "",
        "| plant | code | D (bits) | (D-a)/n | bound | measured | gap dB | gap bits/dim "
        "| bits used (mean) | converged |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    below = []
    for r in rows:
        lines.append(
            f"| {r['plant']} | {r['code']} | {_g(r['task_bits'], 4)} | "
            f"{_g(r['excess_bits_per_dim'])} | {_g(r['bound'], 5)} | {_g(r['cost_sep'], 5)} | "
            f"{_g(r['gap_db'])} | {_g(r['gap_bits_per_dim'])} | {_g(r['bits_used_mean'], 4)} | "
            f"{'yes' if r['converged'] else 'no'} |"
        )
        for est, se in (("cost", "cost_se"), ("cost_sep", "excess_se")):
            if math.isfinite(r[est]) and r[est] < r["bound"] - 4 * r[se]:
                below.append((r["plant"], r["code"], r["task_bits"], est))
    lines += [
        "",
        "Measured below the bound by more than 4 standard errors: "
        + (", ".join(map(str, below)) if below else "never")
        + ". Bits used never exceeded the budget (checked every cycle by the simulator; "
        "largest `bits_used_max - D` in the sweep: "
        f"{max(r['bits_used_max'] - r['task_bits'] for r in rows):.3g}).",
        "",
        "## Stability threshold vs log2|det A|",
        "",
        "Rate at which the growth rate of a far-out state (noise negligible, code scale-"
        "invariant) crosses zero, by linear interpolation on the grid.",
        "",
        "| plant | code | n | log2\\|det A\\| | threshold D (bits) | excess (bits) "
        "| excess/n (bits/dim) |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in thresholds + family:
        lines.append(
            f"| {t.get('plant', t.get('family'))} | {t['code']} | {t['n']} | "
            f"{_g(t['log2_det_a'], 4)} | {_g(t['threshold_bits'], 4)} | "
            f"{_g(t['threshold_bits'] - t['log2_det_a'])} | "
            f"{_g((t['threshold_bits'] - t['log2_det_a']) / t['n'])} |"
        )
    lines += [
        "",
        "## Dynamic cost model vs the simulated plant (time-varying rate)",
        "",
        "Trace: log-normal Gauss-Markov fading around `a + 0.8 n` bits with outage bursts "
        "at `0.3 a`. Simulated = mean over replicas; model = note section 4 "
        "(`dynamic_entropy_step`, `dynamic_cost`); calibrated = the same model at "
        "`D_i - n g(D_i)`, `g` the measured stationary gap (bits/dim) at the cycle's rate; "
        "scaled = the model's excess times the measured gap (dB) at the trace's mean rate.",
        "",
        "| plant | code | corr (sep) | corr (raw) | corr log-excess | corr 1 replica "
        "| mean error | mean rel. error | median sim/model | min sim/model "
        "| calibrated: corr, rel. err | scaled: corr, rel. err |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, res in dyn.items():
        lines.append(
            f"| {key} | {res['code']} | {res['corr_sep']:.3f} | {res['corr']:.3f} | "
            f"{res['corr_log_excess']:.3f} | {res['corr_single_replica_mean']:.3f} | "
            f"{_g(res['mean_error'])} | {100 * res['mean_rel_error']:+.1f}% | "
            f"{res['median_ratio']:.3g} | {res['min_sim_over_model']:.3g} | "
            f"{res['corr_calibrated']:.3f}, {100 * res['mean_rel_error_calibrated']:+.1f}% | "
            f"{res['corr_scaled']:.3f}, {100 * res['mean_rel_error_scaled']:+.1f}% |"
        )
    lines += [
        "",
        "corr (sep): Pearson correlation over cycles between the model and the replica-mean "
        "of `tr(ΣS) + e^T A^T M A e`; corr (raw): with the replica-mean raw cost; corr 1 "
        "replica: the mean over replicas of the correlation with a single replica's raw cost "
        "(what one env sees). Mean error: mean over cycles of (simulated - model); "
        "relative: of (simulated / model - 1).",
    ]
    env = spd.get("env_ms_per_step_K4")
    lines += [
        "",
        "## Speed (paper plant, n = 100, this machine)",
        "",
        "- simulator step, K loops: "
        + ", ".join(
            f"K = {k[len('sim_ms_per_step_K') :]}: {v:.2f} ms"
            for k, v in spd.items()
            if k.startswith("sim_ms_per_step_K")
        )
        + f" ({1e3 / spd['sim_ms_per_step_K4']:.0f} cycles/s at K = 4)",
        f"- batch of {spd['sim_batch']} loops: {spd['sim_loop_cycles_per_s_batch']:.0f} "
        "loop-cycles/s",
        f"- the stationary mode's cost evaluation (bound, K = 4): "
        f"{1e3 * spd['bound_ms_per_step_K4']:.1f} µs",
        (
            f"- a plain env step (default scenario, K = 4, stationary mode): {env:.3f} ms; "
            "the same env with `cost_mode='simulated'` (`SimulatedCostModel`): "
            f"{spd.get('env_simulated_ms_per_step_K4', math.nan):.3f} ms, a factor "
            f"{spd.get('env_simulated_ms_per_step_K4', math.nan) / env:.0f}"
            if env
            else f"- plain env step: not measured ({spd.get('env_unavailable', 'n/a')})"
        ),
        "",
    ]
    path.write_text("\n".join(lines))


def run(args: Args) -> dict[str, Any]:
    """Produce every output of ``evaluate.py bound`` in ``args.out``; returns the numbers."""
    from tqdm.auto import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    root = np.random.SeedSequence(args.seed)
    s_plants, s_family, s_sweep, s_stab, s_trace, s_dyn = root.spawn(6)
    cases = _cases(args, s_plants)
    family_plants = _family(args, s_family)
    sweep_seeds = iter(s_sweep.generate_state(len(cases) * len(CODES)))
    stab_seeds = iter(s_stab.generate_state((len(cases) + len(family_plants)) * len(CODES)))

    total = len(cases) * len(CODES) * (args.warmup + args.cycles)
    rows: list[dict[str, Any]] = []
    with tqdm(total=total, desc="bound sweep", disable=not args.progress, file=sys.stderr) as bar:
        for case in cases:
            for code in CODES:
                bar.set_postfix_str(f"{case.key}/{code}")
                rows += sweep(case, code, args, int(next(sweep_seeds)), bar)
    _write_csv(args.out / "bound_sweep.csv", rows)
    plot_sweep(cases, rows, args.out)

    growth: dict[tuple[str, str], np.ndarray] = {}
    stab_rows, thresholds, family = [], [], []
    growth_cycles = 20 if args.quick else 40
    jobs = len(cases) * len(CODES) + len(family_plants) * 2
    with tqdm(total=jobs, desc="stability", disable=not args.progress, file=sys.stderr) as bar:
        for case in cases:
            for code in CODES:
                g = growth_rates(
                    case.plant, code, case.stability_grid, int(next(stab_seeds)), growth_cycles
                )
                growth[(case.key, code)] = g
                stab_rows += [
                    {
                        "plant": case.key,
                        "code": code,
                        "n": case.n,
                        "log2_det_a": case.a,
                        "task_bits": float(d),
                        "growth_log2_per_cycle": float(v),
                    }
                    for d, v in zip(case.stability_grid, g, strict=True)
                ]
                thresholds.append(
                    {
                        "plant": case.key,
                        "code": code,
                        "n": case.n,
                        "log2_det_a": case.a,
                        "threshold_bits": threshold(case.stability_grid, g),
                    }
                )
                bar.update()
        for kind, p in family_plants:
            a, n = p.log2_det_a, p.n_state
            grid = (
                np.arange(0.25, a + 6.0, 0.5 if args.quick else 0.25)
                if n == 1
                else a + n * np.linspace(-0.1, 1.0, 6 if args.quick else 23)
            )
            for code in ("ecsq", "fixed"):
                g = growth_rates(p, code, grid, int(next(stab_seeds)), growth_cycles)
                family.append(
                    {
                        "family": kind,
                        "code": resolve_code(code, n),
                        "code_requested": code,
                        "n": n,
                        "log2_det_a": a,
                        "threshold_bits": threshold(grid, g),
                    }
                )
                bar.update()
    _write_csv(args.out / "stability.csv", stab_rows)
    _write_csv(
        args.out / "stability_thresholds.csv",
        [{"kind": "study", **t} for t in thresholds]
        + [
            {
                "kind": "family",
                "plant": f["family"],
                **{k: f[k] for k in ("code", "n", "log2_det_a", "threshold_bits")},
            }
            for f in family
        ],
    )
    plot_stability(cases, growth, family, args.out)

    dyn: dict[str, dict[str, Any]] = {}
    trace_rng = np.random.default_rng(s_trace)
    dyn_seeds = iter(s_dyn.generate_state(len(cases)))
    dyn_cases = [c for c in cases if c.key in ("paper", "random10")]
    with tqdm(
        total=len(dyn_cases), desc="dynamic", disable=not args.progress, file=sys.stderr
    ) as bar:
        for case in dyn_cases:
            trace = rate_trace(case.n, case.a, args.trace_cycles, trace_rng)
            code = resolve_code("auto", case.n)
            gap_rows = [r for r in rows if r["plant"] == case.key and r["code"] == code]
            xs = np.array([r["excess_bits_per_dim"] for r in gap_rows])
            gs = np.array([r["gap_bits_per_dim"] for r in gap_rows])
            gd = np.array([r["gap_db"] for r in gap_rows])
            ok = np.isfinite(gs) & np.isfinite(gd)
            mean_x = float(np.mean((trace - case.a) / case.n))
            x_i = (trace - case.a) / case.n
            gap = np.interp(x_i, xs[ok], gs[ok]) if ok.any() else np.zeros(trace.size)
            gap_db = float(np.interp(mean_x, xs[ok], gd[ok])) if ok.any() else 0.0
            res = dynamic_comparison(
                case.plant, code, trace, args.trace_replicas, int(next(dyn_seeds)), gap, gap_db
            )
            res["code"] = code
            res["log2_det_a"] = case.a
            dyn[case.key] = res
            bar.update()
    trace_rows = []
    for key, res in dyn.items():
        for i in range(res["trace"].size):
            trace_rows.append(
                {
                    "plant": key,
                    "cycle": i,
                    "task_bits": float(res["trace"][i]),
                    "sim_cost_mean": float(res["sim_raw_mean"][i]),
                    "sim_cost_sep_mean": float(res["sim_sep_mean"][i]),
                    "sim_cost_p10": float(res["sim_p10"][i]),
                    "sim_cost_p90": float(res["sim_p90"][i]),
                    "dynamic_model": float(res["model"][i]),
                    "dynamic_model_calibrated": float(res["model_calibrated"][i]),
                    "dynamic_model_scaled": float(res["model_scaled"][i]),
                    "stationary_bound": float(res["bound"][i]),
                }
            )
    _write_csv(args.out / "dynamic_trace.csv", trace_rows)
    plot_dynamic(dyn, args.out)

    spd = speed(args.seed, args.quick)
    write_summary(args.out / "summary.md", args, cases, rows, thresholds, family, dyn, spd)
    config = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(args).items()},
        "plants": {
            c.key: {
                "label": c.label,
                "n": c.n,
                "log2_det_a": c.a,
                "lqr_scale": c.plant.lqr_scale,
                "lqr_floor": c.plant.lqr_floor,
                "noise_entropy_power": c.plant.noise_entropy_power,
                "eigenvalues_abs": sorted(np.abs(np.linalg.eigvals(c.plant.a)).tolist()),
                "rates": c.rates.tolist(),
            }
            for c in cases
        },
        "simulator": {
            "codes": list(CODES),
            "auto_entropy_min_dim": AUTO_ENTROPY_MIN_DIM,
            "margin_sd": "1 sd for n >= 32, 2 sd below",
            "escape_prob": "2^-6 for n >= 16, 2^-3 below",
            "scale_code": "P(q=0) = 3/4, P(q) = 2^-q / 4 (q >= 1), 2 n_c / sd(L) steps/octave",
            "min_rate": "auto: clip(0.6 n / (D - log2|det A|), 0, 3), half bits",
            "zoom": ZOOM,
        },
        "speed": spd,
        "versions": {**package_versions(), "git_commit": git_commit()},
    }
    (args.out / "config.json").write_text(json.dumps(config, indent=2, default=float) + "\n")
    return {"sweep": rows, "thresholds": thresholds, "family": family, "dynamic": dyn, "speed": spd}


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    run(args)
    print(f"wrote the bound study to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
