"""Reproduce the paper's Figs. 2-4 and the numbers it quotes (``evaluate.py paper --out DIR``).

One concept (hence its size): the paper's figures and numbers.

Writes to ``DIR``:

* ``fig2_lqr_vs_bandwidth.{png,csv}``: LQR cost against the available bandwidth ``B_max``
  for the proposed scheme (Algorithm 1), the sum-rate scheme of [ref1] (both weightings: the
  text's ``rho D_u + D_d`` and the raw sum ``D_u + D_d``) and the 5G static configuration,
  with the range where no scheme stabilizes the loop shaded.
* ``fig3_ul_dl_bits.{png,csv}``: UL task bits ``rho D_u`` and DL bits ``D_d`` per cycle at
  ``B_max = 1 MHz`` for each scheme, with each scheme's LQR cost on a second axis.
* ``fig4_lqr_contour.{png,csv}`` and ``fig4_level_line.csv``: the optimal LQR cost over
  bandwidth and CPU frequency, with the ``l = 1.2`` line (computed by root-finding).
* ``summary.md``: the anchor values, the Fig. 3 bottlenecks, and the Fig. 4 trade-off numbers
  the paper quotes, recomputed; ``config.json``: the loop and the package versions.

Everything is computed on the vectorized paths (one batch per curve or grid).
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
from scipy.optimize import brentq

from baselines.optimal import loop_snr_coefficients, optimal_allocation_sweep
from baselines.p3 import solve_p3
from baselines.static5g import static_5g_batch
from baselines.sumrate import sum_rate_sweep
from evaluation.cli import fail, parse
from evaluation.plotting import pyplot as _plt
from evaluation.report import csv_cell
from sc3env.config import LoopConfig
from sc3env.cycle import Allocation
from sc3env.provenance import package_versions as _package_versions

__all__ = ["Args", "CliArgs", "level_task_bits", "main", "parse_args", "run"]

LEVEL = 1.2
"""The contour the paper discusses in Fig. 4."""
FIG3_BANDWIDTH_HZ = 1e6
ANCHOR_TASK_BITS = 1012.0
ANCHOR_EXCESS = 2e-6


@dataclass(frozen=True)
class Args:
    """Options of ``evaluate.py paper``."""

    out: Path
    """Output directory (created)."""
    fig2_points: int = 241
    """Bandwidths in Fig. 2 (log-spaced, 1 kHz to 10 MHz)."""
    fig4_points: int = 241
    """Grid points per axis in Fig. 4."""
    d0_bits: float = 100.0
    """Disparity bound ``D0`` of the sum-rate scheme."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if self.fig2_points < 5:
            raise ValueError(f"fig2_points must be >= 5, got {self.fig2_points}")
        if self.fig4_points < 5:
            raise ValueError(f"fig4_points must be >= 5, got {self.fig4_points}")
        if not (math.isfinite(self.d0_bits) and self.d0_bits >= 0):
            raise ValueError(f"d0_bits must be finite and >= 0, got {self.d0_bits}")


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``evaluate.py paper`` (one flag per field, its docstring the
    help): :meth:`to_args` turns it into :class:`Args`."""

    out: Path
    """output directory (created)"""
    fig2_points: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 241)")
    ] = None
    """bandwidths in Fig. 2 (log-spaced, 1 kHz to 10 MHz)"""
    fig4_points: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 241)")
    ] = None
    """grid points per axis in Fig. 4"""
    d0_bits: float = Args.d0_bits
    """disparity bound ``D0`` of the sum-rate scheme"""
    coarse: bool = False
    """coarse grids (41 points) for a quick check"""
    progress: bool = True
    """show a progress bar"""

    def to_args(self) -> Args:
        """The checked :class:`Args` (``ValueError`` naming the flag)."""
        if self.coarse and (self.fig2_points is not None or self.fig4_points is not None):
            raise ValueError(
                "--coarse sets the grids to 41 points: give it or --fig2-points/--fig4-points"
            )
        coarse = 41 if self.coarse else None
        fig2 = Args.fig2_points if self.fig2_points is None else self.fig2_points
        fig4 = Args.fig4_points if self.fig4_points is None else self.fig4_points
        return Args(
            out=self.out,
            fig2_points=coarse or fig2,
            fig4_points=coarse or fig4,
            d0_bits=self.d0_bits,
            progress=self.progress,
        )


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line (:class:`CliArgs`); a bad argument prints one
    line and exits 2."""
    prog = "evaluate.py paper"
    cli = parse(
        CliArgs, argv, prog=prog, description="Reproduce the paper's Figs. 2-4 and numbers."
    )
    try:
        return cli.to_args()
    except ValueError as exc:
        fail(prog, exc)


# --------------------------------------------------------------------------------------------
# Schemes over a bandwidth sweep
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scheme:
    key: str
    label: str
    """The legend's label (matplotlib mathtext)."""
    style: dict[str, Any]
    sweep: Callable[[np.ndarray], Allocation]
    name: str = ""
    """The name in text (the summary, the CSV files); the label where empty."""

    def __post_init__(self) -> None:
        if not self.name:
            object.__setattr__(self, "name", self.label)


def _schemes(loop: LoopConfig, d0_bits: float) -> list[Scheme]:
    return [
        Scheme(
            "optimal",
            "Proposed (Algorithm 1)",
            {"color": "C0", "ls": "-", "lw": 2.2},
            lambda b: optimal_allocation_sweep(loop, bandwidth_hz=b),
        ),
        Scheme(
            "sumrate_text",
            r"[ref1] sum rate, $\rho D_u + D_d$ (text)",
            {"color": "C1", "ls": "-", "lw": 1.6},
            lambda b: sum_rate_sweep(loop, bandwidth_hz=b, d0_bits=d0_bits),
            "[ref1] sum rate, w = (rho, 1), the text's rho D_u + D_d",
        ),
        Scheme(
            "sumrate_raw",
            r"[ref1] sum rate, $D_u + D_d$ (raw)",
            {"color": "C2", "ls": "--", "lw": 1.6},
            lambda b: sum_rate_sweep(loop, bandwidth_hz=b, d0_bits=d0_bits, weight_ul=1.0),
            "[ref1] sum rate, w = (1, 1), the raw sum D_u + D_d",
        ),
        Scheme(
            "static",
            "5G static (FDD 1:1, slot format 34)",
            {"color": "C3", "ls": "-.", "lw": 1.6},
            lambda b: static_5g_batch(loop, bandwidth_hz=b),
        ),
    ]


def _stability_edge(
    scheme: Scheme,
    bandwidths: np.ndarray,
    stable: np.ndarray,
    rounds: int = 6,
    points: int = 48,
) -> float:
    """Smallest stabilizing ``B_max``: the first stable grid point, refined against the last
    unstable one before it by ``rounds`` rounds of a ``points``-point log grid (one batch per
    round; the bracket shrinks ``points - 1`` times per round, to ~1e-10 relative).
    ``nan`` if never stable on the grid, the grid's first point if always stable."""
    idx = np.flatnonzero(stable)
    if idx.size == 0:
        return math.nan
    i = int(idx[0])
    if i == 0:
        return float(bandwidths[0])
    lo, hi = math.log(bandwidths[i - 1]), math.log(bandwidths[i])
    for _ in range(rounds):
        grid = np.linspace(lo, hi, points)
        ok = np.asarray(scheme.sweep(np.exp(grid)).stable)
        ok[-1] = True  # hi is stable by construction
        k = int(np.flatnonzero(ok)[0])
        if k == 0:  # the bracket's low end tested stable: keep the bracket's known low end
            hi = grid[0]
            break
        lo, hi = grid[k - 1], grid[k]
    return math.exp(hi)


# --------------------------------------------------------------------------------------------
# Fig. 4 level set
# --------------------------------------------------------------------------------------------
def level_task_bits(loop: LoopConfig, level: float) -> float:
    """Task bits ``D`` at which the bound (eq. (9)) equals ``level``:
    ``D = log2|det A| + (n/2) log2(1 + lqr_scale / (level - lqr_floor))``."""
    if not level > loop.lqr_floor:
        raise ValueError(f"level must exceed lqr_floor={loop.lqr_floor}, got {level}")
    return loop.log2_det_a + 0.5 * loop.n_state * math.log2(
        1.0 + loop.lqr_scale / (level - loop.lqr_floor)
    )


@dataclass(frozen=True)
class LevelSet:
    """The line ``l*(B, f) = level``: ``H(B) + alpha / (rho f) = T / D_level`` with ``H`` the
    optimal value of (P3) (decreasing in ``B``)."""

    loop: LoopConfig
    level: float

    @property
    def task_bits(self) -> float:
        return level_task_bits(self.loop, self.level)

    @property
    def g_target(self) -> float:
        return self.loop.cycle_s / self.task_bits

    def h(self, bandwidth_hz: np.ndarray | float) -> np.ndarray:
        c_u, c_d = loop_snr_coefficients(self.loop)
        return solve_p3(c_u, c_d, self.loop.rho, bandwidth_hz).objective_s_per_bit

    def comp_time_per_bit(self, cpu_hz: float) -> float:
        return self.loop.alpha_cycles_per_bit / (self.loop.rho * cpu_hz)

    @property
    def cpu_min_hz(self) -> float:
        """``f`` on the line as ``B -> inf`` (rates saturate at ``c / ln 2``)."""
        c_u, c_d = loop_snr_coefficients(self.loop)
        h_inf = math.log(2.0) * (1.0 / (self.loop.rho * c_u) + 1.0 / c_d)
        return self.loop.alpha_cycles_per_bit / (self.loop.rho * (self.g_target - h_inf))

    @property
    def bandwidth_min_hz(self) -> float:
        """``B`` on the line as ``f -> inf``."""
        return self._root_b(self.g_target)

    def bandwidth_at(self, cpu_hz: float) -> float:
        """``B`` on the line at CPU frequency ``cpu_hz`` (``nan`` below ``cpu_min_hz``)."""
        rest = self.g_target - self.comp_time_per_bit(cpu_hz)
        return self._root_b(rest)

    def cpu_at(self, bandwidth_hz: float) -> float:
        """``f`` on the line at bandwidth ``bandwidth_hz`` (``inf`` below ``bandwidth_min``)."""
        rest = self.g_target - float(self.h(bandwidth_hz))
        if rest <= 0:
            return math.inf
        return self.loop.alpha_cycles_per_bit / (self.loop.rho * rest)

    def _root_b(self, h_value: float) -> float:
        """Solve ``H(B) = h_value`` for ``B`` (``H`` decreases from ``inf`` at ``B -> 0``)."""
        lo, hi = 1.0, 1e12
        if not (h_value > 0 and float(self.h(hi)) < h_value < float(self.h(lo))):
            return math.nan
        root = brentq(
            lambda lb: float(self.h(math.exp(lb))) / h_value - 1.0,
            math.log(lo),
            math.log(hi),
            xtol=1e-15,
            rtol=4 * np.finfo(float).eps,
            maxiter=200,
        )
        return math.exp(root)


# --------------------------------------------------------------------------------------------
# Output helpers
# --------------------------------------------------------------------------------------------
def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow([csv_cell(v) for v in row])


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
def fig2(loop: LoopConfig, args: Args) -> dict[str, Any]:
    """LQR cost against ``B_max`` for every scheme (one batch per scheme)."""
    plt = _plt()
    bandwidths = np.logspace(3.0, 7.0, args.fig2_points)
    schemes = _schemes(loop, args.d0_bits)
    allocs = {s.key: s.sweep(bandwidths) for s in schemes}
    edges = {
        s.key: _stability_edge(s, bandwidths, np.asarray(allocs[s.key].stable)) for s in schemes
    }
    header = ["bandwidth_hz"]
    for s in schemes:
        header += [f"lqr_cost_{s.key}", f"task_bits_{s.key}", f"stable_{s.key}"]
    rows = []
    for i, b in enumerate(bandwidths):
        row: list[Any] = [float(b)]
        for s in schemes:
            a = allocs[s.key]
            row += [float(a.lqr_cost[i]), float(a.task_bits[i]), bool(a.stable[i])]
        rows.append(row)
    _write_csv(args.out / "fig2_lqr_vs_bandwidth.csv", header, rows)

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.6, 7.2), sharex=True)
    edge_opt = edges["optimal"]
    for ax in (ax1, ax2):
        if math.isfinite(edge_opt):
            ax.axvspan(bandwidths[0], edge_opt, color="0.85", zorder=0)
        for s in schemes:
            if math.isfinite(edges[s.key]) and edges[s.key] > bandwidths[0]:
                ax.axvline(edges[s.key], color=s.style["color"], ls=":", lw=1.0)
    for s in schemes:
        a = allocs[s.key]
        cost = np.where(np.asarray(a.stable), np.asarray(a.lqr_cost, dtype=float), np.nan)
        excess = np.where(np.asarray(a.stable), np.asarray(a.excess_cost, dtype=float), np.nan)
        ax1.plot(bandwidths, cost, label=s.label, **s.style)
        ax2.plot(bandwidths, excess, label=s.label, **s.style)
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_ylim(0.9, 1e3)
    ax1.set_ylabel(r"LQR cost bound $l$ (eq. (9))")
    ax1.set_title(r"Fig. 2: LQR cost vs available bandwidth ($f_{\max}$ = 1 GHz)")
    if math.isfinite(edge_opt):
        ax1.text(
            math.sqrt(bandwidths[0] * edge_opt),
            3e2,
            "unstable for\nevery scheme",
            ha="center",
            va="top",
            fontsize=8.5,
        )
    ax1.legend(loc="upper right")
    ax2.set_yscale("log")
    ax2.set_ylim(1e-11, 1e3)
    ax2.set_xlabel(r"available bandwidth $B_{\max}$ (Hz)")
    ax2.set_ylabel(r"excess cost $l - \mathrm{tr}(\Sigma_v S)$")
    ax2.text(
        0.02,
        0.04,
        "grey: no scheme stabilizes; dotted: each scheme's stability edge",
        transform=ax2.transAxes,
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(args.out / "fig2_lqr_vs_bandwidth.png")
    plt.close(fig)
    return {"edges_hz": edges, "labels": {s.key: s.name for s in schemes}}


def fig3(loop: LoopConfig, args: Args) -> list[dict[str, Any]]:
    """UL task bits and DL bits per cycle at ``B_max = 1 MHz`` (bars) and each LQR cost."""
    plt = _plt()
    b = np.array([FIG3_BANDWIDTH_HZ])
    rows = []
    for s in _schemes(loop, args.d0_bits):
        a = s.sweep(b)
        ul_task = float(loop.rho * a.bits_ul[0])
        dl = float(a.bits_dl[0])
        rel = (ul_task - dl) / max(ul_task, dl)
        bottleneck = "balanced" if abs(rel) <= 1e-6 else ("DL" if ul_task > dl else "UL")
        rows.append(
            {
                "scheme": s.key,
                "label": s.name,
                "bandwidth_ul_hz": float(a.bandwidth_ul_hz[0]),
                "bandwidth_dl_hz": float(a.bandwidth_dl_hz[0]),
                "time_ul_s": float(a.time_ul_s[0]),
                "time_comp_s": float(a.time_comp_s[0]),
                "time_dl_s": float(a.time_dl_s[0]),
                "ul_task_bits": ul_task,
                "dl_bits": dl,
                "task_bits": float(a.task_bits[0]),
                "lqr_cost": float(a.lqr_cost[0]),
                "excess_cost": float(a.excess_cost[0]),
                "bottleneck": bottleneck,
            }
        )
    header = list(rows[0])
    _write_csv(args.out / "fig3_ul_dl_bits.csv", header, [list(r.values()) for r in rows])

    fig, ax = plt.subplots(figsize=(7.2, 4.6))
    x = np.arange(len(rows))
    w = 0.36
    bars_ul = ax.bar(
        x - w / 2, [r["ul_task_bits"] for r in rows], w, label=r"UL task bits $\rho D_u$"
    )
    bars_dl = ax.bar(x + w / 2, [r["dl_bits"] for r in rows], w, label=r"DL bits $D_d$")
    for bars in (bars_ul, bars_dl):
        ax.bar_label(bars, fmt="%.0f", fontsize=7.5, padding=2)
    ax.set_yscale("log")
    ax.set_ylabel("task-related bits per SC³ cycle (bits)")
    ax.set_xticks(x)
    short = ["Proposed", "[ref1]\n" + r"$\rho D_u + D_d$", "[ref1]\n" + r"$D_u + D_d$", "5G static"]
    ax.set_xticks(x, short[: len(rows)])
    ax.set_title(r"Fig. 3: UL/DL task bits and LQR cost at $B_{\max}$ = 1 MHz")
    ax.grid(axis="x", visible=False)
    ax2 = ax.twinx()
    ax2.plot(x, [r["excess_cost"] for r in rows], "ko-", lw=1.5, label="LQR cost (right)")
    for xi, r in zip(x, rows, strict=True):
        ax2.annotate(
            f"l = {r['lqr_cost']:.9f}\n"
            + ("balanced" if r["bottleneck"] == "balanced" else f"{r['bottleneck']} bottleneck"),
            (xi, r["excess_cost"]),
            textcoords="offset points",
            xytext=(0, 8),
            ha="center",
            fontsize=7.5,
        )
    ax2.set_yscale("log")
    ax2.set_ylim(1e-7, 10.0)
    ax2.set_ylabel(r"excess LQR cost $l - \mathrm{tr}(\Sigma_v S)$ (black)")
    ax2.grid(False)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left")
    ax.set_ylim(10.0, 1e5)
    fig.tight_layout()
    fig.savefig(args.out / "fig3_ul_dl_bits.png")
    plt.close(fig)
    return rows


def fig4(loop: LoopConfig, args: Args, level_set: LevelSet) -> dict[str, Any]:
    """Contour map of the optimal LQR cost over ``(B_max, f_max)`` with the ``l = 1.2`` line."""
    plt = _plt()
    n = args.fig4_points
    # Wide enough for the unstable corner, the bandwidth-limited branch of the 1.2 line
    # (near-vertical, large f) and its CPU-limited branch (near-horizontal, large B).
    bandwidths = np.logspace(np.log10(1e4), np.log10(1e6), n)
    cpus = np.logspace(np.log10(2e7), np.log10(1e10), n)
    alloc = optimal_allocation_sweep(loop, bandwidth_hz=bandwidths[None, :], cpu_hz=cpus[:, None])
    cost = np.asarray(alloc.lqr_cost, dtype=float)
    bits = np.asarray(alloc.task_bits, dtype=float)
    stable = np.asarray(alloc.stable)
    rows = [
        [float(bandwidths[j]), float(cpus[i]), float(bits[i, j]), float(cost[i, j]), stable[i, j]]
        for i in range(n)
        for j in range(n)
    ]
    _write_csv(
        args.out / "fig4_lqr_contour.csv",
        ["bandwidth_hz", "cpu_hz", "task_bits", "lqr_cost", "stable"],
        rows,
    )
    # The level line itself, by root-finding at each CPU frequency above its asymptote.
    f_lo = max(level_set.cpu_at(float(bandwidths[-1])), float(cpus[0]))
    f_line = np.logspace(np.log10(f_lo), np.log10(cpus[-1]), 200)
    b_line = np.array([level_set.bandwidth_at(float(f)) for f in f_line])
    _write_csv(
        args.out / "fig4_level_line.csv",
        ["cpu_hz", "bandwidth_hz", "lqr_cost"],
        [[float(f), float(bb), LEVEL] for f, bb in zip(f_line, b_line, strict=True)],
    )

    fig, ax = plt.subplots(figsize=(6.6, 5.2))
    kb, gf = bandwidths / 1e3, cpus / 1e9
    excess = np.where(stable, cost - loop.lqr_floor, np.nan)
    log_excess = np.log10(excess)
    levels = np.arange(-6.0, 2.01, 0.5)
    # Unstable cells take the top colour (then hatched over): NaN there would leave an
    # unfilled band along the stability edge, since contourf skips cells touching a NaN.
    filled = np.clip(np.where(stable, log_excess, np.inf), -5.999, 1.999)
    cs = ax.contourf(kb, gf, filled, levels=levels, cmap="viridis_r")
    cbar = fig.colorbar(cs, ax=ax)
    cbar.set_label(r"$\log_{10}(l^* - \mathrm{tr}(\Sigma_v S))$")
    line_levels = [1.01, 1.05, 1.1, 1.5, 2.0, 5.0]
    cl = ax.contour(kb, gf, cost, levels=line_levels, colors="w", linewidths=0.7)
    ax.clabel(cl, fmt=lambda v: f"{v:g}", fontsize=7)
    ax.contour(kb, gf, cost, levels=[LEVEL], colors="red", linewidths=2.2)
    ax.plot(b_line / 1e3, f_line / 1e9, "k--", lw=0.9, label=f"l* = {LEVEL} (root-finding)")
    ax.plot([], [], color="red", lw=2.2, label=f"l* = {LEVEL} contour")
    unstable = np.where(stable, np.nan, 1.0)
    ax.contourf(kb, gf, unstable, levels=[0.5, 1.5], colors="0.6", hatches=["//"], alpha=0.9)
    ax.plot([], [], color="0.6", lw=6, label="unstable (l* = inf)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(r"bandwidth $B_{\max}$ (kHz)")
    ax.set_ylabel(r"CPU frequency $f_{\max}$ (GHz)")
    ax.set_title("Fig. 4: optimal LQR cost over bandwidth and CPU frequency")
    box = {"boxstyle": "round", "fc": "w", "alpha": 0.8}
    b_knee = level_set.bandwidth_at(1e9) / 1e3
    ax.annotate(
        "bandwidth-limited\n(line near-vertical)",
        (b_knee, 3.0),
        xytext=(b_knee * 2.2, 3.0),
        arrowprops={"arrowstyle": "->"},
        fontsize=8,
        bbox=box,
        va="center",
    )
    f_knee = level_set.cpu_at(4e5) / 1e9
    ax.annotate(
        "CPU-limited\n(line near-horizontal)",
        (400.0, f_knee),
        xytext=(150.0, f_knee * 0.35),
        arrowprops={"arrowstyle": "->"},
        fontsize=8,
        bbox=box,
        ha="center",
    )
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    fig.savefig(args.out / "fig4_lqr_contour.png")
    plt.close(fig)
    return {
        "bandwidth_range_hz": [bandwidths[0], bandwidths[-1]],
        "cpu_range_hz": [cpus[0], cpus[-1]],
    }


def fig4_numbers(level_set: LevelSet) -> dict[str, Any]:
    """The trade-off numbers the paper quotes for Fig. 4, by root-finding on the level set."""
    ghz, khz = 1e9, 1e3
    # Bandwidth-limited region: the bandwidth that offsets 1 GHz of CPU, B(f) - B(f + 1 GHz).
    offsets = []
    for f in (0.5, 1.0, 2.0, 3.0, 4.0):
        b1, b2 = level_set.bandwidth_at(f * ghz), level_set.bandwidth_at((f + 1.0) * ghz)
        share = level_set.comp_time_per_bit(f * ghz) / level_set.g_target
        offsets.append(
            {
                "f_from_hz": (f + 1) * ghz,
                "f_to_hz": f * ghz,
                "delta_b_hz": b1 - b2,
                "b_at_f_to_hz": b1,
                "compute_share_at_f_to": share,
            }
        )
    f_4k = brentq(
        lambda f: level_set.bandwidth_at(f) - level_set.bandwidth_at(f + ghz) - 4 * khz,
        0.3 * ghz,
        5.0 * ghz,
        xtol=1e3,
    )
    # CPU-limited region: the CPU frequency that 20 kHz offsets, f(B) - f(B + 20 kHz).
    cpu_offsets = []
    b_min = level_set.bandwidth_min_hz
    for b in (80e3, 90e3, 100e3, 120e3, 150e3, 200e3):
        if b <= b_min:
            continue
        f1, f2 = level_set.cpu_at(b), level_set.cpu_at(b + 20 * khz)
        share = level_set.comp_time_per_bit(f1) / level_set.g_target
        cpu_offsets.append(
            {
                "b_from_hz": b,
                "b_to_hz": b + 20 * khz,
                "delta_f_hz": f1 - f2,
                "f_at_b_from_hz": f1,
                "compute_share_at_b_from": share,
            }
        )
    b_110 = brentq(
        lambda b: level_set.cpu_at(b) - level_set.cpu_at(b + 20 * khz) - 110e6,
        b_min * 1.02,
        1e6,
        xtol=1.0,
    )
    return {
        "level": level_set.level,
        "level_task_bits": level_set.task_bits,
        "bandwidth_min_hz": b_min,
        "cpu_min_hz": level_set.cpu_min_hz,
        "bandwidth_offsets": offsets,
        "f_to_where_1ghz_offset_is_4khz_hz": f_4k,
        "b_at_f_4k_hz": level_set.bandwidth_at(f_4k),
        "cpu_offsets": cpu_offsets,
        "b_from_where_20khz_offsets_110mhz_hz": b_110,
        "f_at_b_110_hz": level_set.cpu_at(b_110),
        "f_at_b_110_plus_hz": level_set.cpu_at(b_110 + 20 * khz),
        "compute_share_at_b_110": level_set.comp_time_per_bit(level_set.cpu_at(b_110))
        / level_set.g_target,
    }


# --------------------------------------------------------------------------------------------
# Summary, config, driver
# --------------------------------------------------------------------------------------------
def _sig(x: float, digits: int = 1) -> float:
    if x == 0 or not math.isfinite(x):
        return x
    return round(x, digits - 1 - math.floor(math.log10(abs(x))))


def write_summary(
    path: Path,
    loop: LoopConfig,
    anchor: Allocation,
    f2: dict[str, Any],
    f3: list[dict[str, Any]],
    f4: dict[str, Any],
) -> None:
    lines: list[str] = ["# Paper reproduction: summary", ""]
    d_star = float(anchor.task_bits)
    ex = float(anchor.excess_cost)
    ok_d = abs(d_star - ANCHOR_TASK_BITS) <= 1.0
    ok_l = ex < ANCHOR_EXCESS
    lines += [
        "## Anchor (Algorithm 1 at the paper's defaults, B_max = 1 MHz)",
        "",
        f"- D* = {d_star:.4f} bits per cycle (note: about {ANCHOR_TASK_BITS:g}): "
        f"{'OK' if ok_d else 'MISMATCH'}",
        f"- l* - tr(Sigma S) = {ex:.4g} (note: below {ANCHOR_EXCESS:g}): "
        f"{'OK' if ok_l else 'MISMATCH'}",
        f"- B_u* = {float(anchor.bandwidth_ul_hz):.2f} Hz, "
        f"B_d* = {float(anchor.bandwidth_dl_hz):.2f} Hz; "
        f"t_u* = {float(anchor.time_ul_s) * 1e3:.4f} ms, t_c* = "
        f"{float(anchor.time_comp_s) * 1e3:.4f} ms, "
        f"t_d* = {float(anchor.time_dl_s) * 1e3:.4f} ms",
        "",
        "## Fig. 2: smallest bandwidth that stabilizes the loop (f_max = 1 GHz)",
        "",
        "| scheme | B_max at the stability edge |",
        "|---|---|",
    ]
    for key, edge in f2["edges_hz"].items():
        lines.append(f"| {f2['labels'][key]} | {edge / 1e3:.4f} kHz |")
    lines += [
        "",
        "## Fig. 3: UL/DL task bits per cycle at B_max = 1 MHz",
        "",
        "| scheme | rho D_u (bits) | D_d (bits) | D (bits) | LQR cost l | bottleneck |",
        "|---|---|---|---|---|---|",
    ]
    for r in f3:
        lines.append(
            f"| {r['label']} | {r['ul_task_bits']:.2f} | {r['dl_bits']:.2f} | "
            f"{r['task_bits']:.2f} | {r['lqr_cost']:.9f} | {r['bottleneck']} |"
        )
    by_key = {r["scheme"]: r for r in f3}
    static_ul = by_key["static"]["bottleneck"] == "UL"
    narrative = [k for k in ("sumrate_text", "sumrate_raw") if by_key[k]["bottleneck"] == "DL"]
    names = {
        "sumrate_text": "w = (rho, 1), the text's rho D_u + D_d",
        "sumrate_raw": "w = (1, 1), the raw sum D_u + D_d",
    }
    lines += [
        "",
        "The paper's narrative: under [ref1] the DL is the bottleneck, under the static "
        "configuration the UL is.",
        f"- Static: bottleneck {by_key['static']['bottleneck']} "
        f"({'matches' if static_ul else 'does NOT match'} the narrative).",
    ]
    for k in ("sumrate_text", "sumrate_raw"):
        lines.append(
            f"- [ref1] with {names[k]}: bottleneck {by_key[k]['bottleneck']} "
            f"({'matches' if k in narrative else 'does NOT match'} the narrative)."
        )
    lines.append(
        "- Weights that reproduce the narrative: "
        + (", ".join(names[k] for k in narrative) if narrative else "none of the two")
        + "."
    )
    ranking = sorted(f3, key=lambda r: r["lqr_cost"])
    lines.append(
        "- LQR cost order (lowest first): " + " < ".join(r["scheme"] for r in ranking) + "."
    )
    lines += [
        "",
        f"## Fig. 4: the l* = {f4['level']} line (D = {f4['level_task_bits']:.4f} bits per cycle)",
        "",
        f"Asymptotes: B_max -> {f4['bandwidth_min_hz'] / 1e3:.4f} kHz as f_max -> inf; "
        f"f_max -> {f4['cpu_min_hz'] / 1e6:.4f} MHz as B_max -> inf. All values below are "
        "exact roots of H(B) + alpha/(rho f) = T/D on the level set (H: optimal (P3) value).",
        "",
        "Bandwidth-limited region (paper: a 4 kHz increase in bandwidth offsets 1 GHz of CPU):",
        "",
        "| CPU from -> to | bandwidth needed at 'to' | extra bandwidth | computing share of G |",
        "|---|---|---|---|",
    ]
    for o in f4["bandwidth_offsets"]:
        lines.append(
            f"| {o['f_from_hz'] / 1e9:g} -> {o['f_to_hz'] / 1e9:g} GHz | "
            f"{o['b_at_f_to_hz'] / 1e3:.4f} kHz | {o['delta_b_hz'] / 1e3:.4f} kHz | "
            f"{o['compute_share_at_f_to']:.1%} |"
        )
    at1 = next(o for o in f4["bandwidth_offsets"] if o["f_to_hz"] == 1e9)
    f_4k = f4["f_to_where_1ghz_offset_is_4khz_hz"]
    match4 = _sig(at1["delta_b_hz"] / 1e3) == 4.0
    lines += [
        "",
        f"Taking the paper's f_max = 1 GHz as the point the CPU drops to (2 GHz -> 1 GHz), the "
        f"offset is {at1['delta_b_hz'] / 1e3:.4f} kHz: "
        + (
            "this rounds to the paper's 4 kHz, so it matches to the one significant figure "
            "the paper gives."
            if match4
            else "this does NOT round to the paper's 4 kHz."
        )
        + f" The offset is exactly 4 kHz for the step {f_4k / 1e9 + 1:.4f}"
        f" -> {f_4k / 1e9:.4f} GHz. The number depends on "
        "where on the line it is read (the table), and the paper does not say where.",
        "",
        "CPU-limited region (paper: an additional 20 kHz of bandwidth compensates only for "
        "110 MHz of CPU):",
        "",
        "| bandwidth from -> to | CPU needed at 'from' | CPU saved | computing share of G |",
        "|---|---|---|---|",
    ]
    for o in f4["cpu_offsets"]:
        lines.append(
            f"| {o['b_from_hz'] / 1e3:g} -> {o['b_to_hz'] / 1e3:g} kHz | "
            f"{o['f_at_b_from_hz'] / 1e6:.3f} MHz | {o['delta_f_hz'] / 1e6:.3f} MHz | "
            f"{o['compute_share_at_b_from']:.1%} |"
        )
    b110 = f4["b_from_where_20khz_offsets_110mhz_hz"]
    lines += [
        "",
        f"20 kHz saves exactly 110 MHz for the step {b110 / 1e3:.4f} -> {b110 / 1e3 + 20:.4f} kHz"
        f" (CPU {f4['f_at_b_110_hz'] / 1e6:.3f} -> {f4['f_at_b_110_plus_hz'] / 1e6:.3f} MHz, "
        f"computing {f4['compute_share_at_b_110']:.1%} of the time per task bit). The saving "
        "falls steeply along the line (see the table), so the paper's 110 MHz is reproduced "
        "only at that reading point; the paper does not state its reading point, and its figure "
        "is missing from the source, so which point it used cannot be checked. Qualitatively "
        "the trade-off the paper describes holds: bandwidth is worth hundreds of MHz of CPU per "
        "kHz near the bandwidth asymptote and only a few MHz per kHz near the CPU asymptote.",
        "",
    ]
    path.write_text("\n".join(lines))


def run(args: Args) -> dict[str, Any]:
    """Produce every output of ``evaluate.py paper`` in ``args.out``; returns the numbers."""
    from tqdm.auto import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    loop = LoopConfig.paper()
    steps = ["anchor", "fig2", "fig3", "fig4", "fig4 numbers", "summary"]
    results: dict[str, Any] = {}
    with tqdm(total=len(steps), desc="paper", disable=not args.progress, file=sys.stderr) as bar:
        bar.set_postfix_str("anchor")
        anchor = optimal_allocation_sweep(loop)
        bar.update()
        bar.set_postfix_str("fig2")
        results["fig2"] = fig2(loop, args)
        bar.update()
        bar.set_postfix_str("fig3")
        results["fig3"] = fig3(loop, args)
        bar.update()
        level_set = LevelSet(loop, LEVEL)
        bar.set_postfix_str("fig4")
        results["fig4_grid"] = fig4(loop, args, level_set)
        bar.update()
        bar.set_postfix_str("fig4 numbers")
        results["fig4"] = fig4_numbers(level_set)
        bar.update()
        bar.set_postfix_str("summary")
        write_summary(
            args.out / "summary.md",
            loop,
            anchor,
            results["fig2"],
            results["fig3"],
            results["fig4"],
        )
        config = {
            "loop": loop.to_dict(),
            "derived": {
                "gain_ul": loop.gain_ul,
                "gain_dl": loop.gain_dl,
                "snr_coef_ul_hz": loop.snr_coef_ul_hz,
                "snr_coef_dl_hz": loop.snr_coef_dl_hz,
            },
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(args).items()},
            "versions": _package_versions(),
        }
        (args.out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        bar.update()
    results["anchor"] = anchor
    return results


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    run(args)
    print(f"wrote the paper reproduction to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
