"""Scalar quantizers of a Gaussian: their operational rate-distortion curves and the bit
allocation on them.

All in standard normal units (``y ~ N(0, 1)``; a component of variance ``lam`` is scaled by
``sqrt(lam)``):

* :func:`cell_stats`: probability and centroid of a quantizer cell, robust in the tails and
  for narrow cells.
* :class:`Curve`, :func:`entropy_curve`: the lower convex hull of an entropy-coded uniform
  quantizer's (rate, distortion) points (``"ecsq"`` mid-tread with centroid decoder, or
  ``"ecdq"`` subtractively dithered); :func:`midrise_table` / :func:`midrise_mse` the MSE of the
  unbounded midrise quantizer (refinement cells); :func:`fixed_table` the optimal step and MSE
  of the ``2^b``-cell fixed-rate quantizer (Max, "Quantizing for minimum distortion", 1960).
* :func:`waterfill`: reverse water-filling of an expected-rate budget over components on a
  curve; :func:`fixed_allocation`: integer bits for the fixed-rate code.

The codes of :mod:`sc3env.plant_sim.codes` are built on these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy import optimize, special

__all__ = [
    "MAX_BITS_PER_DIM",
    "Curve",
    "cell_stats",
    "entropy_curve",
    "entropy_points",
    "fixed_allocation",
    "fixed_table",
    "midrise_mse",
    "midrise_table",
    "stable_rank",
    "waterfill",
]

MAX_BITS_PER_DIM = 40
"""Highest rate a component can get (bits per cycle); beyond it doubles carry no precision."""

_LN2 = math.log(2.0)
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_H_GAUSS_BITS = 0.5 * math.log2(2.0 * math.pi * math.e)
_EXACT_T_MIN = 0.05  # below this normalized step the high-resolution formulas are exact to 1e-12


# ---------------------------------------------------------------------------------------------
# Gaussian cells (standard normal units), robust in the tails and for narrow cells
# ---------------------------------------------------------------------------------------------
def cell_stats(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(log P(lo < y < hi), E[y | lo < y < hi])`` for ``y ~ N(0, 1)``, ``lo < hi``."""
    lo, hi = np.broadcast_arrays(np.asarray(lo, float), np.asarray(hi, float))
    with np.errstate(all="ignore"):
        w = hi - lo
        mid = 0.5 * (lo + hi)
        narrow = np.isfinite(w) & (w * (np.abs(mid) + w) < 0.05)
        # Midpoint rule with its second-order correction (error O((w |mid|)^4)).
        lm_n = np.log(w) - 0.5 * mid**2 - _LOG_SQRT_2PI + np.log1p(w**2 * (mid**2 - 1.0) / 24.0)
        mean_n = mid * (1.0 - w**2 / 12.0)
        # Exact: reflect cells that lie in y > 0 so that a <= 0, then work with log_ndtr.
        flip = lo > 0
        a = np.where(flip, -hi, lo)
        b = np.where(flip, -lo, hi)
        la = special.log_ndtr(a)
        lb = special.log_ndtr(b)
        lm_e = lb + np.log(-np.expm1(la - lb))
        left = b <= 0  # whole (reflected) cell left of 0: phi(a) <= phi(b)
        log_num = -0.5 * b**2 - _LOG_SQRT_2PI + np.log(-np.expm1(0.5 * (b**2 - a**2)))
        mean_left = -np.exp(log_num - lm_e)
        phi_a = np.exp(-0.5 * a**2 - _LOG_SQRT_2PI)
        phi_b = np.exp(-0.5 * b**2 - _LOG_SQRT_2PI)
        mean_mid = (phi_a - phi_b) / np.exp(lm_e)
        mean_e = np.where(left, mean_left, mean_mid)
        mean_e = np.where(flip, -mean_e, mean_e)
    return np.where(narrow, lm_n, lm_e), np.where(narrow, mean_n, mean_e)


# ---------------------------------------------------------------------------------------------
# Operational rate-distortion curves of the scalar quantizers, for y ~ N(0, 1)
# ---------------------------------------------------------------------------------------------
class _CountAbove:
    """``count(values > exp(z))`` for a fixed strictly decreasing positive array, in O(1).

    A lookup table over a uniform grid of ``log`` values (fine enough that a grid cell holds
    at most ``k`` of them) plus ``k`` comparisons replaces a binary search: the allocations'
    bisections call it a few dozen times per cycle on every component.
    """

    def __init__(self, values: np.ndarray, max_cells: int = 1 << 21) -> None:
        zs = np.log(np.asarray(values, dtype=float))
        if zs.size and np.any(np.diff(zs) >= 0):
            raise ValueError("values must be strictly decreasing")
        self.zs = zs
        self.z0 = float(zs.min()) - 1.0
        span = float(zs.max()) + 1.0 - self.z0
        k = 2
        gaps = zs[:-k] - zs[k:] if zs.size > k else np.array([span])
        cells = int(min(max_cells, math.ceil(span / max(float(gaps.min()), span / max_cells))))
        self.inv_h = cells / span
        edges = self.z0 + np.arange(cells + 1) / self.inv_h
        self.lut = np.searchsorted(-zs, -edges, side="left").astype(np.intp)
        per_cell = self.lut[:-1] - self.lut[1:]
        self.k = int(per_cell.max()) if per_cell.size else 0

    def __call__(self, z: np.ndarray) -> np.ndarray:
        i = np.clip(np.floor((z - self.z0) * self.inv_h).astype(np.intp) + 1, 0, self.lut.size - 1)
        base = self.lut[i]
        out = base.copy()
        top = self.zs.size - 1
        for r in range(self.k):
            j = base + r
            out += (self.zs[np.minimum(j, top)] > z) & (j <= top)
        return out


@dataclass(frozen=True)
class Curve:
    """Lower convex hull of a quantizer's (rate, distortion) points, vertex 0 = "not coded"."""

    t: np.ndarray
    """Normalized step ``Delta / sigma`` of each vertex (``inf`` at vertex 0)."""
    rate: np.ndarray
    """Expected code length (bits), increasing."""
    dist: np.ndarray
    """Normalized MSE, decreasing (``1`` at vertex 0)."""
    var: np.ndarray
    """Variance of the code length (bits^2)."""
    slope: np.ndarray
    """``(dist[i] - dist[i+1]) / (rate[i+1] - rate[i])``, strictly decreasing (len - 1)."""
    count_above: _CountAbove
    """``count(slope > exp(z))``: the hull vertex chosen at log multiplier ``z``."""


def _ecsq_point(t: float) -> tuple[float, float, float]:
    kmax = math.ceil(10.0 / t) + 1
    k = np.arange(-kmax, kmax + 1, dtype=float)
    lo, hi = (k - 0.5) * t, (k + 0.5) * t
    lo[0], hi[-1] = -np.inf, np.inf
    lm, mean = cell_stats(lo, hi)
    p = np.exp(lm)
    bits = -lm / _LN2
    h = float(np.sum(p * bits))
    return h, float(1.0 - np.sum(p * mean**2)), float(max(np.sum(p * bits**2) - h**2, 0.0))


def _ecdq_point(t: float, n_dither: int = 48) -> tuple[float, float, float]:
    kmax = math.ceil(10.0 / t) + 2
    k = np.arange(-kmax, kmax + 1, dtype=float)[None, :]
    u = ((np.arange(n_dither) + 0.5) / n_dither - 0.5)[:, None] * t
    lo, hi = (k - 0.5) * t - u, (k + 0.5) * t - u
    lo[:, 0], hi[:, -1] = -np.inf, np.inf
    lm, _ = cell_stats(lo, hi)
    p = np.exp(lm)
    bits = -lm / _LN2
    h = float(np.mean(np.sum(p * bits, axis=1)))
    m2 = float(np.mean(np.sum(p * bits**2, axis=1)))
    return h, t * t / 12.0, max(m2 - h * h, 0.0)


def _lower_hull(rate: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Indices of the lower convex hull of points sorted by increasing rate (monotone chain)."""
    hull: list[int] = []
    for i in range(rate.size):
        while len(hull) >= 2:
            i0, i1 = hull[-2], hull[-1]
            cross = (rate[i1] - rate[i0]) * (dist[i] - dist[i0]) - (dist[i1] - dist[i0]) * (
                rate[i] - rate[i0]
            )
            if cross <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    return np.asarray(hull)


@cache
def entropy_points(code: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(t, r(t), d(t), Var L(t))`` of an entropy-coded quantizer on a fine grid, by rate."""
    t_hr = np.exp2(np.arange(-MAX_BITS_PER_DIM, math.log2(_EXACT_T_MIN), 0.01))
    t_ex = np.geomspace(_EXACT_T_MIN, 40.0, 700)
    if code == "ecsq":
        h_hr = _H_GAUSS_BITS - np.log2(t_hr)
        pts = np.array([_ecsq_point(float(t)) for t in t_ex])
    else:
        h_hr = 0.5 * np.log2(2.0 * np.pi * np.e * (1.0 + t_hr**2 / 12.0)) - np.log2(t_hr)
        pts = np.array([_ecdq_point(float(t)) for t in t_ex])
    t_all = np.concatenate([t_ex, t_hr])
    rate = np.concatenate([pts[:, 0], h_hr])
    dist = np.concatenate([pts[:, 1], t_hr**2 / 12.0])
    var = np.concatenate([pts[:, 2], np.full(t_hr.size, 0.5 / _LN2**2)])
    order = np.argsort(rate, kind="stable")
    return t_all[order], rate[order], dist[order], var[order]


@cache
def entropy_curve(code: str, min_rate: float = 0.0) -> Curve:
    """Lower convex hull of "not coded" ``(0, 1)`` and the points of rate ``>= min_rate``.

    A positive ``min_rate`` makes the allocation code fewer components at a higher rate when
    the budget is small (time-sharing, see :class:`SimulatedCost`'s ``min_rate``).
    """
    t, rate, dist, var = entropy_points(code)
    ok = rate >= min_rate
    t = np.concatenate([[np.inf], t[ok]])
    rate = np.concatenate([[0.0], rate[ok]])
    dist = np.concatenate([[1.0], dist[ok]])
    var = np.concatenate([[0.0], var[ok]])
    keep = _lower_hull(rate, dist)
    keep = keep[np.concatenate([[True], np.diff(rate[keep]) > 1e-12])]
    t, rate, dist, var = t[keep], rate[keep], dist[keep], var[keep]
    slope = (dist[:-1] - dist[1:]) / (rate[1:] - rate[:-1])
    sel = np.ones(rate.size, dtype=bool)  # strictly convex vertices only (drop middles of
    sel[1:-1] = np.diff(slope) < 0  # equal-slope runs; the hull leaves none, but be sure)
    if not sel.all():
        t, rate, dist, var = t[sel], rate[sel], dist[sel], var[sel]
        slope = (dist[:-1] - dist[1:]) / (rate[1:] - rate[:-1])
    return Curve(t=t, rate=rate, dist=dist, var=var, slope=slope, count_above=_CountAbove(slope))


@cache
def midrise_table() -> tuple[np.ndarray, np.ndarray]:
    """``(log s, log m(s))``: MSE ``m(s)`` of the unbounded midrise uniform quantizer (step
    ``s``, centroid decoder) on ``N(0, 1)``. A refinement of ``rho`` bits splits an ECSQ cell of
    step ``t`` into the cells of this quantizer with step ``t / 2^rho``."""
    s_hr = np.exp2(np.arange(-MAX_BITS_PER_DIM - 12, math.log2(_EXACT_T_MIN), 0.05))
    s_ex = np.geomspace(_EXACT_T_MIN, 40.0, 400)
    m_ex = []
    for s in s_ex:
        kmax = math.ceil(10.0 / s) + 1
        edges = np.arange(-kmax, kmax + 1, dtype=float) * s
        lo = np.concatenate([[-np.inf], edges])
        hi = np.concatenate([edges, [np.inf]])
        lm, mean = cell_stats(lo, hi)
        m_ex.append(1.0 - np.sum(np.exp(lm) * mean**2))
    s_all = np.concatenate([s_hr, s_ex])
    m_all = np.concatenate([s_hr**2 / 12.0, m_ex])
    return np.log(s_all), np.log(m_all)


def midrise_mse(s: np.ndarray) -> np.ndarray:
    log_s, log_m = midrise_table()
    return np.exp(np.interp(np.log(s), log_s, log_m))


def _fixed_mse(b: int, t: float) -> float:
    """MSE of the 2^b-cell midrise uniform quantizer (step t, centroid decoder) on N(0, 1)."""
    if b == 0:
        return 1.0
    half = 2 ** (b - 1)
    if b <= 12:
        edges = (np.arange(1, 2 * half, dtype=float) - half) * t
        lo = np.concatenate([[-np.inf], edges])
        hi = np.concatenate([edges, [np.inf]])
        lm, mean = cell_stats(lo, hi)
        return float(1.0 - np.sum(np.exp(lm) * mean**2))
    # Granular cells at t^2/12 each; the two overload cells exactly (Var(y | y > L) Q(L)).
    edge = (half - 1) * t
    q = 0.5 * special.erfc(edge / math.sqrt(2.0))
    inv_mills = math.sqrt(2.0 / math.pi) / special.erfcx(edge / math.sqrt(2.0))
    var_tail = 1.0 + edge * inv_mills - inv_mills**2
    return t * t / 12.0 * (1.0 - 2.0 * q) + 2.0 * q * var_tail


@cache
def fixed_table() -> tuple[np.ndarray, np.ndarray]:
    """Optimal normalized step ``t_b`` and MSE ``d_b`` for ``b = 0 .. MAX_BITS_PER_DIM``."""
    steps = [np.inf, 1.0]
    mses = [1.0, _fixed_mse(1, 1.0)]
    for b in range(2, MAX_BITS_PER_DIM + 1):
        guess = math.log(4.0 * math.sqrt(b) / 2**b)
        res = optimize.minimize_scalar(
            lambda s, b=b: _fixed_mse(b, math.exp(s)),
            bounds=(guess - 1.5, guess + 1.5),
            method="bounded",
            options={"xatol": 1e-7},
        )
        steps.append(math.exp(res.x))
        mses.append(float(res.fun))
    return np.asarray(steps), np.asarray(mses)


# ---------------------------------------------------------------------------------------------
# Bit allocation (reverse water-filling on an operational curve)
# ---------------------------------------------------------------------------------------------
def waterfill(lam: np.ndarray, budget: np.ndarray, curve: Curve, iters: int = 18) -> np.ndarray:
    """Hull vertex per component maximizing distortion drop for ``sum rate <= budget``.

    ``lam``: ``(N, n)`` component variances; ``budget``: ``(N,)`` expected-rate target.
    Returns integer vertex indices ``(N, n)``. The bisection on ``log mu`` stops at a bracket of
    about ``1e-3`` (``iters = 18`` over a span of ~250): closer than one hull step, and the
    greedy slack fill absorbs the rest.
    """
    nv = curve.rate.size
    log_lam = np.log(lam)

    def vertices(log_mu: np.ndarray) -> np.ndarray:
        return curve.count_above(log_mu[:, None] - log_lam)  # vertex at nu = mu / lam

    lo = np.log(np.maximum(lam.min(axis=1) * curve.slope[-1], 1e-300)) - 1.0  # all at the top
    hi = np.log(lam.max(axis=1) * curve.slope[0]) + 1.0  # all uncoded: rate 0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        over = curve.rate[vertices(mid)].sum(axis=1) > budget
        lo = np.where(over, mid, lo)
        hi = np.where(over, hi, mid)
    idx = vertices(hi)
    # Spend the slack greedily: next hull step of the components with the best gain per bit.
    slack = budget - curve.rate[idx].sum(axis=1)
    up = np.minimum(idx + 1, nv - 1)
    extra = curve.rate[up] - curve.rate[idx]
    gain = np.where(up > idx, lam * curve.slope[np.minimum(idx, nv - 2)], -np.inf)
    order = np.argsort(-gain, axis=1, kind="stable")
    cum = np.cumsum(np.take_along_axis(extra, order, axis=1), axis=1)
    take = (cum <= slack[:, None]) & np.isfinite(np.take_along_axis(gain, order, axis=1))
    bump = np.zeros(idx.shape, dtype=bool)
    np.put_along_axis(bump, order, take, axis=1)
    return np.where(bump, up, idx)


def fixed_allocation(lam: np.ndarray, total: np.ndarray, iters: int = 40) -> np.ndarray:
    """Integer bits ``b_j in {0, 2, 3, ...}`` with ``sum_j b_j <= total`` minimizing
    ``sum_j lam_j d_{b_j}`` (greedy marginal allocation, vectorized).

    One bit alone is not allowed (a sign quantizer cannot tell overload, so it cannot zoom):
    the step ``0 -> 2`` is convexified as two half-steps of gain ``(1 - d_2) / 2`` each, the
    greedy runs on the per-bit gains (decreasing, so greedy is optimal) via a Lagrangian
    threshold found by bisection plus the remaining bits to the largest next gains, and the
    components left at one bit are paired up (half get 2 bits, half 0).
    """
    _, d = fixed_table()
    drop = np.concatenate([[(1.0 - d[2]) / 2.0] * 2, d[2:-1] - d[3:]])  # per-bit gains
    neg_drop = -drop
    log_lam = np.log(lam)

    def bits(log_mu: np.ndarray) -> np.ndarray:
        z = (log_mu[:, None] - log_lam).ravel()
        return np.searchsorted(neg_drop, -np.exp(z), side="left").reshape(lam.shape)

    lo = np.log(np.maximum(lam.min(axis=1) * drop[-1], 1e-300)) - 1.0
    hi = np.log(lam.max(axis=1) * drop[0]) + 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        over = bits(mid).sum(axis=1) > total
        lo = np.where(over, mid, lo)
        hi = np.where(over, hi, mid)
    b = bits(hi)
    for _ in range(3):  # remaining bits, one per component per pass, best next gain first
        left = total - b.sum(axis=1)
        can = b < MAX_BITS_PER_DIM
        gain = np.where(can, lam * drop[np.minimum(b, MAX_BITS_PER_DIM - 1)], -np.inf)
        b = b + ((stable_rank(-gain) < left[:, None]) & can)
    # Pair up single bits: the higher-variance half of them get a second bit, the rest none.
    one = b == 1
    n_one = one.sum(axis=1)
    rank_one = stable_rank(np.where(one, -lam, np.inf))
    return np.where(one, np.where(rank_one < n_one[:, None] // 2, 2, 0), b)


def stable_rank(key: np.ndarray) -> np.ndarray:
    """Rank of each entry along the last axis when sorted ascending by ``key`` (stable)."""
    order = np.argsort(key, axis=-1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.broadcast_to(np.arange(key.shape[-1]), key.shape), axis=-1)
    return rank
