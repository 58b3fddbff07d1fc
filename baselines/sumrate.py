"""The paper's "[ref1]" comparison scheme: weighted sum rate with a UL/DL disparity bound.

Section IV of the paper replicates El-Hajj et al. [ref1] as (at full power and ``f = f_max``)::

    maximize_{B_u, B_d, t_u, t_d, D_u, D_d >= 0}   w_u D_u + w_d D_d
    subject to   |rho D_u - D_d| <= D0                      (disparity bound, D0 = 100 bits)
                 D_u <= t_u R(B_u),  D_d <= t_d R(B_d)      (eq. (3))
                 t_u + alpha D_u / f + t_d <= T             (eq. (8))
                 B_u + B_d <= B_max

The text writes the objective as ``rho D_u + D_d`` (``w_u = rho, w_d = 1``; the default here);
``docs/model.md`` ("The comparison schemes") shows that the Fig. 3 narrative fits the raw
sum ``D_u + D_d``. Both are a parameter.

**Inner problem (fixed bandwidths) in closed form.** With ``w > 0`` the rate constraints are
tight (a slack one frees time), so ``t_u = D_u / R_u``, ``t_d = D_d / R_d`` and the problem is
the two-variable LP ``max w . D`` over the polygon ``D >= 0``, ``a D_u + b D_d <= T``,
``|rho D_u - D_d| <= D0`` with ``a = 1/R_u + alpha/f`` and ``b = 1/R_d``. Its vertices are
``(0, 0)``, ``(0, min(D0, T/b))``, ``(min(D0/rho, T/a), 0)`` and the two intersections of the
time line with the disparity lines ``rho D_u - D_d = +-D0``::

    D_u = (T +- b D0) / (a + rho b),   D_d = rho D_u -+ D0,

each a vertex when it has nonnegative coordinates. The LP value is the largest objective over
the feasible vertices (:func:`sum_rate_lp`): exact, no LP solver.

**Outer problem (the split).** The budget is tight, ``B_u = phi B_max``, ``B_d = (1-phi) B_max``.
The LP value ``V(phi)`` is continuous and piecewise smooth: on each interval where the same
vertex is optimal it is one of the closed forms above (kinks where the optimal vertex
changes). Monotone structure: the objective's slope along the time line,
``w_u/a - w_d/b``, increases strictly with ``phi`` (``R_u`` up, ``R_d`` down), so the optimum
switches once from the "DL-ahead" side (vertices with ``rho D_u - D_d = -D0`` or ``D_u = 0``)
to the "UL-ahead" side; the value on the ``D_u = 0`` piece, ``w_d T R_d``, decreases and that
on the ``D_d = 0`` piece, ``w_u T/a``, increases in ``phi``. ``V`` is *not* unimodal in general
(a second local maximum appears at ``phi -> 1`` when the DL gets nothing), but on every piece of
constant optimal vertex it is (checked on 3000 random instances with 40001-point grids while
developing this; ``tests/test_comparison_schemes.py`` re-checks the final answer against an
independent LP solve). The solver (:func:`sum_rate_batch`) therefore evaluates ``V`` on a grid
in ``z = logit(phi)`` (dense near both ends) plus the end points ``phi = 0, 1``, takes the
``K`` best grid local maxima, refines each on its bracket of two grid cells by a multi-section
search (33 evenly spaced samples per round, the bracket shrunk to the best sample's two
neighbours: a factor 16 per round) to ``1e-13`` in ``z`` (like golden section it needs only
unimodality on the bracket, not smoothness: a kink where the optimal vertex changes is fine;
unlike it, a round is one numpy call over many points, so 11 rounds replace 64), and keeps
the best of the refined points and the grid (whose end points ``phi = 0, 1`` are exact). All
instances of a batch are solved together in numpy. Where ``V`` is flat near its maximum
(equal to rounding over a range of splits) the optimum is not unique and the split returned
is one point of that plateau: the objective is the same, the task bits and the LQR cost the
split gives can differ in their 7th digit between two correct searches (measured when the
refinement replaced golden section: SumRate's costs moved by at most 4e-7 relative).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import expit

from baselines.optimal import BATCH_INPUTS, loop_snr_coefficients
from sc3env.config import LoopConfig
from sc3env.cycle import Allocation, allocation_from_times, evaluate_allocation
from sc3env.link import rate_bps

__all__ = [
    "VERTEX_NAMES",
    "SumRateSolution",
    "sum_rate_allocation",
    "sum_rate_batch",
    "sum_rate_lp",
    "sum_rate_sweep",
]

VERTEX_NAMES: tuple[str, ...] = ("none", "dl_only", "ul_only", "ul_ahead", "dl_ahead")
"""The LP's vertices, in the order of :func:`sum_rate_lp`'s ``vertex`` index:
``(0, 0)``; ``D_u = 0``; ``D_d = 0``; ``rho D_u - D_d = +D0`` (UL ahead: the DL is the
bottleneck); ``rho D_u - D_d = -D0`` (DL ahead: the UL is the bottleneck)."""

_FEAS_RTOL = 1e-12
_GRID_Z_MAX = 36.0  # expit(-36) ~ 2e-16: the grid reaches the ends up to rounding
_REFINE_WIDTH_Z = 1e-13  # the refinement stops when every bracket is this narrow in z
_MAX_REFINE_ROUNDS = 64  # a bracket of two grid cells gets there in 11 rounds of 33 points


@dataclass(frozen=True)
class SumRateSolution:
    """Optimum of the sum-rate scheme for a batch (arrays of the broadcast shape)."""

    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    bits_ul: np.ndarray
    """Raw UL bits ``D_u`` (uploaded and processed)."""
    bits_dl: np.ndarray
    """DL bits ``D_d``."""
    time_ul_s: np.ndarray
    time_comp_s: np.ndarray
    time_dl_s: np.ndarray
    objective_bits: np.ndarray
    """``w_u D_u + w_d D_d`` at the optimum."""
    vertex: np.ndarray
    """Index into :data:`VERTEX_NAMES` of the LP vertex that is optimal."""


def sum_rate_lp(
    rate_ul_bps: np.ndarray | float,
    rate_dl_bps: np.ndarray | float,
    *,
    rho: np.ndarray | float,
    alpha_cycles_per_bit: np.ndarray | float,
    cpu_hz: np.ndarray | float,
    cycle_s: np.ndarray | float,
    d0_bits: np.ndarray | float,
    weight_ul: np.ndarray | float,
    weight_dl: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inner LP for fixed rates, in closed form over its vertices (module docstring).

    Returns ``(D_u, D_d, value, vertex)`` (broadcast shape). Rates may be zero (a link with
    no bandwidth carries nothing).
    """
    r_u, r_d, rho_, alpha, f, t, d0, w_u, w_d = np.broadcast_arrays(
        *(
            np.asarray(v, dtype=float)
            for v in (
                rate_ul_bps,
                rate_dl_bps,
                rho,
                alpha_cycles_per_bit,
                cpu_hz,
                cycle_s,
                d0_bits,
                weight_ul,
                weight_dl,
            )
        )
    )
    return _lp_vertices(r_u, r_d, rho_, alpha, f, t, d0, w_u, w_d)


def _lp_vertices(
    r_u: np.ndarray,
    r_d: np.ndarray,
    rho_: np.ndarray,
    alpha: np.ndarray,
    f: np.ndarray,
    t: np.ndarray,
    d0: np.ndarray,
    w_u: np.ndarray,
    w_d: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`sum_rate_lp` on float arrays that broadcast against the rates' shape
    (elementwise operations: the same bits as on the broadcast arrays, without building
    them; the outer search calls this some seventy times per decision)."""
    shape = np.broadcast_shapes(r_u.shape, r_d.shape)
    zero = np.zeros(shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        # T/a: raw UL bits when the whole cycle goes to UL + computing; T/b = T R_d.
        ul_full = np.where(r_u > 0, t * r_u * f / (f + alpha * r_u), 0.0)
        dl_full = t * r_d
        # Intersections with rho D_u - D_d = +-D0, multiplied through by R_u R_d f so that
        # zero rates need no special case: D_u = (T R_d +- D0) R_u f / den.
        den = r_d * f + alpha * r_d * r_u + rho_ * r_u * f
        du_p = np.where(den > 0, (t * r_d + d0) * r_u * f / den, 0.0)
        du_m = np.where(den > 0, (t * r_d - d0) * r_u * f / den, 0.0)
        cands = (
            (zero, zero),
            (zero, np.minimum(d0, dl_full)),
            (np.minimum(d0 / rho_, ul_full), zero),
            (du_p, rho_ * du_p - d0),
            (du_m, rho_ * du_m + d0),
        )
        # The first three vertices are feasible by construction (each fits the cycle and the
        # disparity bound on its own), so only the two intersections are checked.
        values = [zero, w_d * cands[1][1], w_u * cands[2][0]]
        tol_bits = _FEAS_RTOL * (1.0 + d0 + rho_ * ul_full + dl_full)
        t_max = t * (1.0 + 1e3 * _FEAS_RTOL)
        for du, dd in cands[3:]:
            time = np.where(du > 0, du / r_u + alpha * du / f, 0.0) + np.where(
                dd > 0, dd / r_d, 0.0
            )
            ok = (
                (du >= -tol_bits)
                & (dd >= -tol_bits)
                & (time <= t_max)
                & (np.abs(rho_ * du - dd) <= d0 + tol_bits)
            )
            values.append(np.where(ok, w_u * du + w_d * dd, -np.inf))
    # Every candidate has the full shape already (each involves a rate or zero).
    vertex = np.argmax(np.stack(values), axis=0)
    d_u = np.maximum(np.choose(vertex, [c[0] for c in cands]), 0.0)
    d_d = np.maximum(np.choose(vertex, [c[1] for c in cands]), 0.0)
    return d_u, d_d, w_u * d_u + w_d * d_d, vertex


def _check_weights(d0_bits: np.ndarray, weight_ul: np.ndarray, weight_dl: np.ndarray) -> None:
    if not np.all(np.isfinite(d0_bits)) or not np.all(d0_bits >= 0):
        raise ValueError("d0_bits must be finite and >= 0")
    for name, w in (("weight_ul", weight_ul), ("weight_dl", weight_dl)):
        if not np.all(np.isfinite(w)) or not np.all(w >= 0):
            raise ValueError(f"{name} must be finite and >= 0")
    if not np.all(weight_ul + weight_dl > 0):
        raise ValueError("weight_ul and weight_dl must not both be 0")


def sum_rate_batch(
    c_ul_hz: np.ndarray | float,
    c_dl_hz: np.ndarray | float,
    *,
    rho: np.ndarray | float,
    alpha_cycles_per_bit: np.ndarray | float,
    cpu_hz: np.ndarray | float,
    cycle_s: np.ndarray | float,
    bandwidth_hz: np.ndarray | float,
    d0_bits: np.ndarray | float = 100.0,
    weight_ul: np.ndarray | float | None = None,
    weight_dl: np.ndarray | float = 1.0,
    grid_points: int = 1024,
    n_candidates: int = 6,
    refine_points: int = 33,
) -> SumRateSolution:
    """Solve the sum-rate scheme exactly for a batch of instances (module docstring).

    Arguments broadcast together; ``weight_ul=None`` means ``rho``. ``grid_points`` (in
    ``logit(phi)``), ``n_candidates`` (grid local maxima refined) and ``refine_points``
    (samples per bracket and round of the refinement) control the outer search; the
    refinement runs until every bracket is narrower than ``~1e-13`` in ``logit(phi)``.
    """
    if grid_points < 8 or n_candidates < 1 or refine_points < 4:
        raise ValueError("grid_points >= 8, n_candidates >= 1 and refine_points >= 4")
    rho_in = np.asarray(rho, dtype=float)
    w_u_in = rho_in if weight_ul is None else np.asarray(weight_ul, dtype=float)
    arrays = np.broadcast_arrays(
        *(
            np.asarray(v, dtype=float)
            for v in (
                c_ul_hz,
                c_dl_hz,
                rho_in,
                alpha_cycles_per_bit,
                cpu_hz,
                cycle_s,
                bandwidth_hz,
                d0_bits,
                w_u_in,
                weight_dl,
            )
        )
    )
    for name, v in zip(BATCH_INPUTS, arrays[:7], strict=True):
        if not np.all(np.isfinite(v)) or not np.all(v > 0):
            raise ValueError(f"{name} must be finite and > 0")
    if not np.all(arrays[2] < 1):
        raise ValueError("rho must be in the open interval (0, 1)")
    _check_weights(arrays[7], arrays[8], arrays[9])
    shape = arrays[0].shape
    c_u, c_d, rho_, alpha, f, t, b_max, d0, w_u, w_d = (a.reshape(-1, 1) for a in arrays)

    def value(z: np.ndarray) -> tuple[np.ndarray, ...]:
        b_u = b_max * expit(z)
        b_d = b_max * expit(-z)
        r_u = rate_bps(b_u, c_u)
        r_d = rate_bps(b_d, c_d)
        d_u, d_d, val, vert = _lp_vertices(r_u, r_d, rho_, alpha, f, t, d0, w_u, w_d)
        return val, d_u, d_d, vert, r_u, r_d

    # Grid in z = logit(phi), with the end points phi = 0 and 1 (z = -+inf).
    z_inner = np.linspace(-_GRID_Z_MAX, _GRID_Z_MAX, grid_points)
    z_grid = np.concatenate(([-np.inf], z_inner, [np.inf]))
    with np.errstate(over="ignore"):
        v_grid = value(z_grid[None, :])[0]
    n_inst, n_grid = v_grid.shape
    # Grid local maxima (ties included), best first.
    left = np.concatenate((np.full((n_inst, 1), -np.inf), v_grid[:, :-1]), axis=1)
    right = np.concatenate((v_grid[:, 1:], np.full((n_inst, 1), -np.inf)), axis=1)
    is_max = (v_grid >= left) & (v_grid >= right)
    ranked = np.argsort(np.where(is_max, -v_grid, np.inf), axis=1, kind="stable")
    k = min(n_candidates, n_grid)
    idx = ranked[:, :k]
    z_clip = np.clip(z_grid, -_GRID_Z_MAX, _GRID_Z_MAX)
    lo = z_clip[np.maximum(idx - 1, 0)]
    hi = z_clip[np.minimum(idx + 1, n_grid - 1)]

    # Multi-section search on each bracket (all instances and candidates in one call per
    # round): sample the bracket at ``refine_points`` evenly spaced points with its ends; on a
    # unimodal bracket the maximum lies between the best sample's two neighbours, so each
    # round shrinks the bracket by (refine_points - 1) / 2. Few rounds of many points cost
    # far fewer numpy calls than golden section's one point per round (the calls, not the
    # arithmetic, are the cost at a few loops).
    steps = np.linspace(0.0, 1.0, refine_points)
    lanes = lo.shape
    z_ref = np.empty(lanes)
    v_ref = np.full(lanes, -np.inf)
    for _ in range(_MAX_REFINE_ROUNDS):
        z_pts = lo[..., None] + (hi - lo)[..., None] * steps
        v_pts = value(z_pts.reshape(n_inst, -1))[0].reshape(z_pts.shape)
        j = np.argmax(v_pts, axis=-1)
        v_best = np.take_along_axis(v_pts, j[..., None], axis=-1)[..., 0]
        z_best = np.take_along_axis(z_pts, j[..., None], axis=-1)[..., 0]
        better = v_best >= v_ref
        z_ref = np.where(better, z_best, z_ref)
        v_ref = np.where(better, v_best, v_ref)
        lo = np.take_along_axis(z_pts, np.maximum(j - 1, 0)[..., None], axis=-1)[..., 0]
        hi = np.take_along_axis(z_pts, np.minimum(j + 1, refine_points - 1)[..., None], axis=-1)[
            ..., 0
        ]
        if np.all(hi - lo <= _REFINE_WIDTH_Z):
            break
    # Best of the refined candidates and of the raw grid (the grid includes the end points).
    best_ref = np.argmax(v_ref, axis=1)
    rows = np.arange(n_inst)
    z_best_ref = z_ref[rows, best_ref]
    v_best_ref = v_ref[rows, best_ref]
    g_best = np.argmax(v_grid, axis=1)
    use_grid = v_grid[rows, g_best] > v_best_ref
    z_best = np.where(use_grid, z_grid[g_best], z_best_ref)[:, None]
    with np.errstate(over="ignore"):
        val, d_u, d_d, vert, r_u, r_d = value(z_best)
    b_u = (b_max * expit(z_best)).ravel()
    b_d = (b_max * expit(-z_best)).ravel()
    d_u, d_d, val, vert, r_u, r_d = (x.ravel() for x in (d_u, d_d, val, vert, r_u, r_d))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_u = np.where(d_u > 0, d_u / r_u, 0.0)
        t_d = np.where(d_d > 0, d_d / r_d, 0.0)
    t_c = alpha.ravel() * d_u / f.ravel()
    return SumRateSolution(
        bandwidth_ul_hz=b_u.reshape(shape),
        bandwidth_dl_hz=b_d.reshape(shape),
        bits_ul=d_u.reshape(shape),
        bits_dl=d_d.reshape(shape),
        time_ul_s=t_u.reshape(shape),
        time_comp_s=t_c.reshape(shape),
        time_dl_s=t_d.reshape(shape),
        objective_bits=val.reshape(shape),
        vertex=vert.reshape(shape),
    )


def _resolve_weight_ul(loop: LoopConfig, weight_ul: float | None) -> float:
    return loop.rho if weight_ul is None else weight_ul


def sum_rate_allocation(
    loop: LoopConfig,
    d0_bits: float = 100.0,
    weight_ul: float | None = None,
    weight_dl: float = 1.0,
    *,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
) -> Allocation:
    """The sum-rate scheme's allocation of one loop (exact optimum) and what it achieves.

    Maximizes ``weight_ul D_u + weight_dl D_d`` (``weight_ul=None`` means ``rho``, the paper
    text's ``rho D_u + D_d``) under the disparity bound ``|rho D_u - D_d| <= d0_bits`` and the
    loop's time and bandwidth constraints (module docstring). Gains may be arrays.
    """
    c_u, c_d = loop_snr_coefficients(loop, gain_ul, gain_dl)
    sol = sum_rate_batch(
        c_u,
        c_d,
        rho=loop.rho,
        alpha_cycles_per_bit=loop.alpha_cycles_per_bit,
        cpu_hz=loop.cpu_hz,
        cycle_s=loop.cycle_s,
        bandwidth_hz=loop.bandwidth_hz,
        d0_bits=d0_bits,
        weight_ul=_resolve_weight_ul(loop, weight_ul),
        weight_dl=weight_dl,
    )
    return evaluate_allocation(
        loop,
        bandwidth_ul_hz=sol.bandwidth_ul_hz,
        bandwidth_dl_hz=sol.bandwidth_dl_hz,
        time_ul_s=sol.time_ul_s,
        time_comp_s=sol.time_comp_s,
        time_dl_s=sol.time_dl_s,
        cpu_hz=loop.cpu_hz,
        gain_ul=gain_ul,
        gain_dl=gain_dl,
    )


def sum_rate_sweep(
    loop: LoopConfig,
    *,
    bandwidth_hz: np.ndarray | float | None = None,
    cpu_hz: np.ndarray | float | None = None,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
    d0_bits: float = 100.0,
    weight_ul: float | None = None,
    weight_dl: float = 1.0,
) -> Allocation:
    """The sum-rate scheme for one loop with ``B_max``, ``f_max`` or the gains swept (arrays
    broadcast, solved as one batch). Returns an :class:`~sc3env.cycle.Allocation` of arrays."""
    c_u, c_d = loop_snr_coefficients(loop, gain_ul, gain_dl)
    f = np.asarray(loop.cpu_hz if cpu_hz is None else cpu_hz, dtype=float)
    sol = sum_rate_batch(
        c_u,
        c_d,
        rho=loop.rho,
        alpha_cycles_per_bit=loop.alpha_cycles_per_bit,
        cpu_hz=f,
        cycle_s=loop.cycle_s,
        bandwidth_hz=loop.bandwidth_hz if bandwidth_hz is None else bandwidth_hz,
        d0_bits=d0_bits,
        weight_ul=_resolve_weight_ul(loop, weight_ul),
        weight_dl=weight_dl,
    )
    shape = sol.bits_ul.shape
    f = np.broadcast_to(f, shape)
    c_u, c_d = np.broadcast_to(c_u, shape), np.broadcast_to(c_d, shape)
    return allocation_from_times(
        loop,
        sol.bandwidth_ul_hz,
        sol.bandwidth_dl_hz,
        sol.time_ul_s,
        sol.time_comp_s,
        sol.time_dl_s,
        f,
        c_u,
        c_d,
    )
