"""Simulated quantized control loops: a real code-controller measured against the paper's bound.

The paper's LQR cost (eq. (9)) is a *lower bound* from rate-cost theory (Kostina & Hassibi,
"Rate-cost tradeoffs in control", IEEE TAC 2019):

    l(D) = n N(v) |det M|^(1/n) / (2^(2 (D - log2|det A|)/n) - 1) + tr(Sigma_v S).

This module runs actual loops behind it, so that the bound can be checked and its gap
measured. Each loop is ``x_{i+1} = A x_i + B u_i + v_i`` with ``v_i ~ N(0, Sigma_v)``, and
each cycle ``i`` the sensor may send at most ``D_i`` bits (the cycle's task bits) to the
actuator.

The code-controller (the same for every code below)
----------------------------------------------------
* **Prediction.** Encoder and decoder share the decoder's prediction
  ``xp_i = A xh_{i-1} + B u_{i-1}`` and a *model* covariance ``P_i`` of the prediction error
  ``z_i = x_i - xp_i`` (the encoder can run the decoder). Whatever the control law,
  ``z_{i+1} = A (x_i - xh_i) + v_i``, so ``P_{i+1} = A E_i A^T + Sigma_v`` with ``E_i`` the
  model covariance of the decoder's error after cycle ``i`` (the "innovation" recursion).
* **Transform.** The error is weighted by ``W = A^T M A`` (plus ``1e-9 tr(W)/n I`` to keep it
  invertible), the exact per-cycle weight of the decoder's error in the LQR separation
  identity ``J = tr(Sigma S) + lim avg E[e_i^T A^T M A e_i]``. With ``W = G^T G`` the encoder
  codes ``y = V^T G z``, where ``V`` holds the eigenvectors of ``G P G^T`` (eigenvalues
  ``lam_j``): independent-looking components of known variance, and an unweighted MSE.
  For diagonal plants (``A, B, Q, R, Sigma_v`` all diagonal) this is the identity basis and
  the simulator takes a fast elementwise path.
* **Bit allocation.** Reverse water-filling over the components on the code's operational
  rate-distortion curve (below): minimize ``sum_j lam_j d(t_j)`` subject to
  ``sum_j r(t_j) <= budget``, with ``t_j = Delta_j / sqrt(lam_j)`` the normalized step. On the
  lower convex hull of the curve, a Lagrange multiplier ``mu`` picks for each component the
  hull vertex where the slope ``-dd/dr`` falls below ``mu / lam_j`` (at high rate: equal
  steps ``Delta_j``, the classical water level; components with ``lam_j`` below the level get
  no bits). ``mu`` is found by bisection and the rate left over is spent greedily, one hull
  step at a time, on the components with the best distortion drop per bit. For ``A = a I``
  every component gets the same step.
* **Decoder and controller.** ``xh_i = xp_i + G^{-1} V yh``; certainty-equivalent LQR
  ``u_i = -L xh_i`` with ``L = (R + B^T S B)^+ B^T S A`` from the Riccati pair of
  :func:`sc3env.control.riccati_pair` (for ``R = 0`` and ``B`` invertible, the deadbeat
  ``u = -B^{-1} A xh``).
* **Cost.** The cycle's empirical cost is ``c_i = u_i^T R u_i + x_{i+1}^T Q x_{i+1}``: the
  stage cost that cycle ``i``'s message influences. Summed over cycles it differs from the
  paper's ``sum_i x_i^T Q x_i + u_i^T R u_i`` only by the first and last terms, so the
  long-run averages agree; and ``c_i`` depends on ``D_i`` the way the dynamic model of
  :func:`sc3env.control.dynamic_cost` does (through ``N_{i+1}``).

The codes (``code=``)
---------------------
All quantizers use the Gaussian model ``y_j ~ N(0, lam_j)`` for their decisions and their
entropy coder; the model is only approximate for the true (non-Gaussian) error, which costs
rate or distortion but never decodability, and never the bit budget.

``"ecsq"``: entropy-coded *uniform scalar quantizer*, mid-tread (index ``k = round(y/Delta)``),
    reconstruction at the model centroid of the cell: close to the rate-distortion function
    at low rate, 0.254 bits/dimension (1.53 dB) above it at high rate.
``"ecdq"``: entropy-coded *subtractively dithered* uniform quantizer (Zamir & Feder 1992):
    ``k = round((y + u) / Delta)``, ``yh = k Delta - u`` with shared dither
    ``u ~ U(-Delta/2, Delta/2)``; its error is exactly uniform and independent of the state,
    so the model covariance is exact (``Delta^2 / 12``). Poorer than ECSQ at low rate.
``"fixed"``: fixed-rate midrise uniform quantizer with ``2^b_j`` cells, ``b_j in {0, 2, 3, ..}``
    bits per component (greedy integer water-filling), step optimal for a Gaussian (Max
    1960), centroid reconstruction, and *zooming*: an index in an overload cell keeps the
    component's model variance (``ZOOM``), so the range catches up with outliers. Uses
    ``sum_j b_j <= floor(D_i)`` bits: no header, no entropy code.
``"auto"`` (default): ``"ecsq"`` for ``n >= AUTO_ENTROPY_MIN_DIM`` (32), ``"fixed"`` below. With a
    hard per-cycle budget an entropy code pays off only when many components average out its
    length; on small plants the fixed-rate code is better and more robust.

For the entropy codes, ``min_rate="auto"`` (see :func:`auto_min_rate`) makes small budgets
code fewer components at a higher rate, in turn: that is what brings the measured stability
threshold of the paper's plant within 0.07 bits per dimension of ``log2|det A|``.

Bits counted for the entropy codes (precisely)
----------------------------------------------
The base layer is one arithmetic (Shannon-Fano-Elias) codeword for (mode, scale, indices): the
mode and a global step scale ``2^(q / steps)`` are coded with ``P(q = 0) = (1 - eps)(1 - eps_q)``,
``P(q) = (1 - eps) eps_q 2^-q`` for ``q >= 1`` (``eps_q = 1/4``) and ``P(fixed) = eps``; then the
indices of the allocated components under the model pmf ``p_j(k_j)`` (for ECDQ conditioned on
the shared dither). Its length is

    L = ceil(-log2 P(mode, q) - sum_j log2 p_j(k_j)) + 1   bits,

the Shannon-Fano-Elias length of a prefix-free code (finite-precision arithmetic coding adds
at most about one more bit, not counted). The allocation aims at an expected
``L ~ floor(D_i) - 1.9 - margin_sd * sd(L)`` (``margin_sd`` 1, or 2 for ``n < 32``).
**Overflow (rate control):** if the nominal ``L`` exceeds ``D_i``, every step is coarsened by
the scale ``2^(q / steps)`` with the smallest ``q >= 1`` that fits (predicted from the
overshoot, then checked; ``steps`` per octave is a function of the model, about ``sd(L) / 2``
bits a step at high rate); if none does within eight tries, the ``fixed`` mode sends the
fixed-rate zooming code in the bits left after the mode symbol (``ceil(-log2 eps) + 1``);
with too few for that, nothing is sent (an empty
packet: 0 bits, told apart by its absence). **Refinement layer:** the whole bits left after
the base layer (the decoder knows ``D_i`` and, the codeword being self-delimiting, ``L``)
refine the sent components round-robin in priority order (largest ``lam_j`` first), each bit
halving a component's cell; concentrated refinement bits are worth less MSE than spread rate
but as much log-variance, which is what stability needs. So the bits used are ``<= D_i`` *every
cycle* for every code (the simulator checks it each step and raises if not), and the decoder's
model covariance always knows what was sent: encoder and decoder stay in step.

Vectorization: loops of equal state dimension are stacked; a step is a few dozen numpy
calls over arrays ``(batch..., loops, n)`` (plus one batched ``eigh`` for non-diagonal
plants), with no Python loop over loops or replicas. A loop whose state (or model covariance)
exceeds ``diverge_limit * tr(Sigma_v)`` in squared norm (trace) is declared diverged: frozen,
its cost reported as ``inf`` (no floating-point warnings on the way).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy import optimize, special

from sc3env.config import LoopConfig
from sc3env.control import Plant, lqr_cost_bound

__all__ = [
    "CODES",
    "SimulatedCost",
    "auto_min_rate",
    "diagonal_plant",
    "isotropic_plant",
    "plant_from_loop",
    "random_plant",
    "resolve_code",
    "scalar_plant",
]

CODES = ("auto", "ecsq", "ecdq", "fixed")
AUTO_ENTROPY_MIN_DIM = 32
"""``code="auto"`` uses ``"ecsq"`` for state dimensions ``n >= 32`` and ``"fixed"`` below: with a
hard per-cycle budget an entropy code pays off only when many components average out its
length (``evaluate.py bound`` measures both)."""


def resolve_code(code: str, n_state: int) -> str:
    """The code a loop of dimension ``n_state`` actually runs (resolves ``"auto"``)."""
    if code not in CODES:
        raise ValueError(f"code must be one of {CODES}, got {code!r}")
    if code == "auto":
        return "ecsq" if n_state >= AUTO_ENTROPY_MIN_DIM else "fixed"
    return code


MAX_BITS_PER_DIM = 40
"""Highest rate a component can get (bits per cycle); beyond it doubles carry no precision."""

_LN2 = math.log(2.0)
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_H_GAUSS_BITS = 0.5 * math.log2(2.0 * math.pi * math.e)
_EXACT_T_MIN = 0.05  # below this normalized step the high-resolution formulas are exact to 1e-12


# ---------------------------------------------------------------------------------------------
# Plants
# ---------------------------------------------------------------------------------------------
def isotropic_plant(
    n: int, log2_det_a: float, sigma2: float = 0.01, *, q: float = 1.0, r: float = 0.0
) -> Plant:
    """``A = 2^(log2_det_a / n) I``, ``B = I``, ``Q = q I``, ``R = r I``, ``Sigma_v = sigma2 I``.

    ``isotropic_plant(100, 50, 0.01)`` is the paper's plant (``Plant.paper()``).
    """
    _check_dim("n", n)
    eye = np.eye(n)
    return Plant(
        a=2.0 ** (float(log2_det_a) / n) * eye,
        b=eye,
        q=q * eye,
        r=r * eye,
        sigma_v=sigma2 * eye,
    )


def scalar_plant(a: float = 2.0, sigma2: float = 1.0, *, q: float = 1.0, r: float = 0.0) -> Plant:
    """``x' = a x + u + v``, ``v ~ N(0, sigma2)``: intrinsic rate ``log2|a|`` bits per cycle."""
    return Plant.scalar(a, b=1.0, q=q, r=r, sigma_v=sigma2)


def diagonal_plant(
    a_diag: np.ndarray | Sequence[float], sigma2: float = 0.01, *, q: float = 1.0, r: float = 0.0
) -> Plant:
    """``A = diag(a_diag)``, ``B = I``, ``Q = q I``, ``R = r I``, ``Sigma_v = sigma2 I``."""
    a = np.asarray(a_diag, dtype=float)
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a == 0):
        raise ValueError("a_diag must be a non-empty 1-D array of finite nonzero numbers")
    n = a.size
    eye = np.eye(n)
    return Plant(a=np.diag(a), b=eye, q=q * eye, r=r * eye, sigma_v=sigma2 * eye)


def random_plant(
    n: int,
    log2_det_a: float,
    rng: np.random.Generator | int | None = None,
    *,
    sigma2: float = 0.01,
    coupling: float = 0.5,
    q: float = 1.0,
    r: float = 0.0,
) -> Plant:
    """A random real ``A`` with ``log2|det A| = log2_det_a`` and every eigenvalue unstable.

    ``A = U T U^T`` with ``U`` Haar-orthogonal and ``T`` upper triangular: diagonal
    ``+-2^(a_k)`` with ``a = log2_det_a * Dirichlet(1, ..., 1)`` (so every ``|lambda| > 1`` and
    the data-rate theorem's intrinsic rate ``sum_k log2+|lambda_k|`` equals ``log2|det A|``),
    strictly upper part i.i.d. ``N(0, coupling^2)`` (a non-normal coupling). ``B = I``,
    ``Q = q I``, ``R = r I``, ``Sigma_v = sigma2 I``.
    """
    _check_dim("n", n)
    if not (math.isfinite(log2_det_a) and log2_det_a > 0):
        raise ValueError(f"log2_det_a must be a finite number > 0, got {log2_det_a!r}")
    if not (math.isfinite(coupling) and coupling >= 0):
        raise ValueError(f"coupling must be a finite number >= 0, got {coupling!r}")
    gen = np.random.default_rng(rng)
    logs = log2_det_a * gen.dirichlet(np.ones(n)) if n > 1 else np.array([log2_det_a])
    signs = gen.choice([-1.0, 1.0], size=n)
    t = np.diag(signs * np.exp2(logs)) + np.triu(coupling * gen.standard_normal((n, n)), 1)
    u, rr = np.linalg.qr(gen.standard_normal((n, n)))
    u = u * np.sign(np.diag(rr))
    eye = np.eye(n)
    return Plant(a=u @ t @ u.T, b=eye, q=q * eye, r=r * eye, sigma_v=sigma2 * eye)


def plant_from_loop(loop: LoopConfig | Plant) -> Plant:
    """The plant behind a :class:`~sc3env.config.LoopConfig`.

    Its attached plant if any; otherwise the isotropic plant with the loop's four control
    numbers: ``A = 2^(a/n) I``, ``B = Q = I``, ``R = 0``, ``Sigma_v = (lqr_floor / n) I``. That
    plant has ``lqr_scale = lqr_floor``, so a loop without a plant whose two constants differ
    is refused (attach one with ``LoopConfig.with_plant``).
    """
    if isinstance(loop, Plant):
        return loop
    if not isinstance(loop, LoopConfig):
        raise ValueError(f"plants must be Plant or LoopConfig objects, got {type(loop)!r}")
    if loop.plant is not None:
        return loop.plant
    if not math.isclose(loop.lqr_scale, loop.lqr_floor, rel_tol=1e-9) or loop.lqr_floor <= 0:
        raise ValueError(
            "loop.plant: a loop without a plant needs lqr_scale == lqr_floor > 0 to define the "
            f"isotropic plant (got {loop.lqr_scale!r}, {loop.lqr_floor!r}); attach one with "
            "LoopConfig.with_plant"
        )
    return isotropic_plant(loop.n_state, loop.log2_det_a, loop.lqr_floor / loop.n_state)


def _check_dim(name: str, n: object) -> None:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"{name} must be a positive integer, got {n!r}")


# ---------------------------------------------------------------------------------------------
# Gaussian cells (standard normal units), robust in the tails and for narrow cells
# ---------------------------------------------------------------------------------------------
def _cell_stats(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
class _Curve:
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
    lm, mean = _cell_stats(lo, hi)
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
    lm, _ = _cell_stats(lo, hi)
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
def _entropy_points(code: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
def _entropy_curve(code: str, min_rate: float = 0.0) -> _Curve:
    """Lower convex hull of "not coded" ``(0, 1)`` and the points of rate ``>= min_rate``.

    A positive ``min_rate`` makes the allocation code fewer components at a higher rate when
    the budget is small (time-sharing, see :class:`SimulatedCost`'s ``min_rate``).
    """
    t, rate, dist, var = _entropy_points(code)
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
    return _Curve(t=t, rate=rate, dist=dist, var=var, slope=slope, count_above=_CountAbove(slope))


@cache
def _midrise_table() -> tuple[np.ndarray, np.ndarray]:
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
        lm, mean = _cell_stats(lo, hi)
        m_ex.append(1.0 - np.sum(np.exp(lm) * mean**2))
    s_all = np.concatenate([s_hr, s_ex])
    m_all = np.concatenate([s_hr**2 / 12.0, m_ex])
    return np.log(s_all), np.log(m_all)


def _midrise_mse(s: np.ndarray) -> np.ndarray:
    log_s, log_m = _midrise_table()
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
        lm, mean = _cell_stats(lo, hi)
        return float(1.0 - np.sum(np.exp(lm) * mean**2))
    # Granular cells at t^2/12 each; the two overload cells exactly (Var(y | y > L) Q(L)).
    edge = (half - 1) * t
    q = 0.5 * special.erfc(edge / math.sqrt(2.0))
    inv_mills = math.sqrt(2.0 / math.pi) / special.erfcx(edge / math.sqrt(2.0))
    var_tail = 1.0 + edge * inv_mills - inv_mills**2
    return t * t / 12.0 * (1.0 - 2.0 * q) + 2.0 * q * var_tail


@cache
def _fixed_table() -> tuple[np.ndarray, np.ndarray]:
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
def _waterfill(lam: np.ndarray, budget: np.ndarray, curve: _Curve, iters: int = 18) -> np.ndarray:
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


def _fixed_allocation(lam: np.ndarray, total: np.ndarray, iters: int = 40) -> np.ndarray:
    """Integer bits ``b_j in {0, 2, 3, ...}`` with ``sum_j b_j <= total`` minimizing
    ``sum_j lam_j d_{b_j}`` (greedy marginal allocation, vectorized).

    One bit alone is not allowed (a sign quantizer cannot tell overload, so it cannot zoom):
    the step ``0 -> 2`` is convexified as two half-steps of gain ``(1 - d_2) / 2`` each, the
    greedy runs on the per-bit gains (decreasing, so greedy is optimal) via a Lagrangian
    threshold found by bisection plus the remaining bits to the largest next gains, and the
    components left at one bit are paired up (half get 2 bits, half 0).
    """
    _, d = _fixed_table()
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
        b = b + ((_rank(-gain) < left[:, None]) & can)
    # Pair up single bits: the higher-variance half of them get a second bit, the rest none.
    one = b == 1
    n_one = one.sum(axis=1)
    rank_one = _rank(np.where(one, -lam, np.inf))
    return np.where(one, np.where(rank_one < n_one[:, None] // 2, 2, 0), b)


def _rank(key: np.ndarray) -> np.ndarray:
    """Rank of each entry along the last axis when sorted ascending by ``key`` (stable)."""
    order = np.argsort(key, axis=-1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.broadcast_to(np.arange(key.shape[-1]), key.shape), axis=-1)
    return rank


# ---------------------------------------------------------------------------------------------
# Encoders: (y, lam, budget) -> (decoded y, model posterior variance, bits used)
# ---------------------------------------------------------------------------------------------
_MAX_REFINE = 30  # refinement bits per component and cycle
STEPS_PER_SD = 2.0  # rate control: scale steps per standard deviation of the code length
_AUTO_MIN_RATES = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def auto_min_rate(
    task_bits: np.ndarray, n_state: int | np.ndarray, log2_det_a: np.ndarray | float
) -> np.ndarray:
    """Default lowest rate (bits) at which an entropy code codes a component this cycle.

    ``clip(0.6 n / (D - log2|det A|), 0, 3)`` rounded to half bits (``3`` when
    ``D <= log2|det A|``). Reverse water-filling is MSE-optimal for one cycle but spreads a
    small budget thinly, where a scalar quantizer reduces the log-variance by only about 1.5
    bits per bit (2 at high rate): too little to beat the plant's growth. Coding fewer
    components at a higher rate, in turn (those not coded grow and come first next cycle),
    stabilizes closer to the intrinsic rate. The constant 0.6 is an empirical choice on the
    paper's plant (``evaluate.py bound`` reports the resulting thresholds).
    """
    margin = np.asarray(task_bits, dtype=float) - np.asarray(log2_det_a, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(margin > 0, 0.6 * np.asarray(n_state, dtype=float) / margin, np.inf)
    return np.round(2.0 * np.clip(r, 0.0, 3.0)) / 2.0


def _entropy_dist_of_step(code: str, t: np.ndarray) -> np.ndarray:
    """Normalized MSE ``d(t)`` of the entropy code's quantizer at any step (log-log interp)."""
    tt, _, dd, _ = _entropy_points(code)
    order = np.argsort(tt)
    return np.exp(np.interp(np.log(t), np.log(tt[order]), np.log(dd[order])))


def _encode_entropy(
    y: np.ndarray,
    lam: np.ndarray,
    budget: np.ndarray,
    dither_unit: np.ndarray | None,
    *,
    dither: bool,
    margin_sd: float,
    escape_prob: float,
    min_rate: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entropy-coded (dithered or not) uniform quantizer + refinement bits; see module doc."""
    code = "ecdq" if dither else "ecsq"
    n_rows = y.shape[0]
    eps = escape_prob
    # Expected overhead: the mode code, ceil() (about 1/2 bit) and the SFE bit.
    # Expected overhead: ceil() (1/2 bit on average), the SFE bit and the nominal mode symbol;
    # lengths are whole bits, so the budget is floor(D).
    target = np.floor(budget) - 1.5 + math.log2(1.0 - eps) + math.log2(0.75)
    t = np.ones(y.shape)
    coded = np.zeros(y.shape, dtype=bool)
    len_sd = np.zeros(n_rows)  # model standard deviation of the codeword length
    for level in np.unique(min_rate):  # a handful of hulls at most; rows grouped by hull
        rows = min_rate == level
        curve = _entropy_curve(code, float(level))
        lam_r, target_r = lam[rows], target[rows]
        idx = _waterfill(lam_r, target_r, curve)
        if margin_sd > 0:
            sd = np.sqrt(curve.var[idx].sum(axis=1))
            idx = _waterfill(lam_r, target_r - margin_sd * sd, curve)
        coded[rows] = idx > 0
        t[rows] = np.where(idx > 0, curve.t[idx], 1.0)
        len_sd[rows] = np.sqrt(curve.var[idx].sum(axis=1))
    sigma = np.sqrt(lam)
    # Shared dither in units of a cell, U(-1/2, 1/2) (encoder and decoder draw it alike).
    dither_unit = dither_unit - 0.5 if dither and dither_unit is not None else np.zeros(y.shape)
    n_c = coded.sum(axis=1)
    rank = _rank(np.where(coded, -lam, np.inf))  # priority: largest variance first
    order = np.argsort(rank, axis=1)

    def layer(scale: float | np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell lower edges (normalized) and cumulative code lengths (priority order)."""
        tt, yy = np.reshape(scale, (-1, 1)) * t[rows], y[rows] / sigma[rows]
        u = dither_unit[rows] * tt  # dither (shared randomness), uniform over one cell
        with np.errstate(invalid="ignore"):
            lo = (np.round(yy / tt + dither_unit[rows]) - 0.5) * tt - u
            lm, _ = _cell_stats(lo, lo + tt)
        length = np.where(coded[rows], -lm / _LN2, 0.0)
        return lo, np.cumsum(np.take_along_axis(length, order[rows], axis=1), axis=1)

    def total_at(cum: np.ndarray, k: np.ndarray) -> np.ndarray:
        return np.take_along_axis(cum, np.maximum(k - 1, 0)[:, None], axis=1)[:, 0]

    # Rate control: if the nominal codeword does not fit, one global step scale 2^(q / steps),
    # q >= 1 sent in the codeword, coarsens every component; q is predicted from the overshoot
    # and checked (``steps`` per octave follows from the model: about sd(L) / 2 bits a step at
    # high rate). Mode code: P(q = 0) = (1 - eps)(1 - eps_q), P(q) = (1 - eps) eps_q 2^-q for
    # q >= 1, P(fixed) = eps.
    eps_q = 0.25
    cost_nominal = -math.log2(1.0 - eps) - math.log2(1.0 - eps_q)
    cost_scaled = -math.log2(1.0 - eps) - math.log2(eps_q)  # + q bits
    cost_fixed = -math.log2(eps)
    steps = np.maximum(1.0, np.round(STEPS_PER_SD * n_c / np.maximum(len_sd, 1.0)))
    active = n_c > 0
    lo = np.zeros(y.shape)
    lo[active], cum = layer(1.0, active)
    length = np.zeros(n_rows)
    length[active] = total_at(cum, n_c[active])
    bits = np.where(active, np.ceil(length + cost_nominal) + 1.0, 0.0)
    done = active & (bits <= budget)
    todo = active & ~done
    q = np.zeros(n_rows)
    with np.errstate(divide="ignore", invalid="ignore"):
        over = (np.ceil(length + cost_scaled + 1.0) + 1.0 - budget) / np.maximum(n_c, 1)
    q[todo] = np.maximum(1.0, np.ceil(steps[todo] * over[todo]))
    scale = np.exp2(q / steps)
    for _ in range(8):
        if not np.any(todo):
            break
        lo_q, cum_q = layer(scale[todo], todo)
        length_q = total_at(cum_q, n_c[todo])
        bits_q = np.ceil(length_q + cost_scaled + q[todo]) + 1.0
        ok = bits_q <= budget[todo]
        rows = np.flatnonzero(todo)
        lo[rows[ok]] = lo_q[ok]
        bits[rows[ok]] = bits_q[ok]
        done[rows[ok]] = True
        todo[rows[ok]] = False
        # Still too long: coarsen by the predicted shortfall (at least one step).
        miss = rows[~ok]
        short = (bits_q[~ok] - budget[miss]) / n_c[miss]
        q[miss] = np.minimum(
            q[miss] + np.maximum(1.0, np.ceil(steps[miss] * short)), 8 * steps[miss]
        )
        scale[miss] = np.exp2(q[miss] / steps[miss])
    # Rows that never fit: the fixed-rate zooming code in the bits left after the mode symbol.
    fallback = active & ~done
    bits[fallback] = 0.0
    scale[fallback] = 1.0
    # A budget too small for the entropy code to code anything goes to the fixed-rate code.
    fallback |= (n_c == 0) & (budget >= math.ceil(cost_fixed) + 3.0)
    k_sent = np.where(fallback, 0, n_c)
    sent = coded & (rank < k_sent[:, None])

    # Refinement layer: the whole bits left, round-robin over the sent components in priority
    # order; rho bits split the component's cell into 2^rho equal sub-cells (the decoder
    # knows the budget and the base layer's length, hence how many bits follow).
    spare = np.floor(budget - bits)
    per = np.where(k_sent > 0, spare // np.maximum(k_sent, 1), 0.0)
    extra = spare - per * k_sent
    rho = np.where(sent, np.minimum(per[:, None] + (rank < extra[:, None]), _MAX_REFINE), 0.0)
    cell = scale[:, None] * t  # normalized cell width of the base layer
    sub = cell / np.exp2(rho)
    with np.errstate(invalid="ignore"):
        j = np.clip(np.floor((y / sigma - lo) / sub), 0.0, np.exp2(rho) - 1.0)
        lo_sub = lo + j * sub
    if dither:
        yq = sigma * (lo_sub + 0.5 * sub)
        post = lam * sub**2 / 12.0
    else:
        _, mean = _cell_stats(lo_sub, lo_sub + sub)
        yq = sigma * mean
        post = lam * np.where(rho > 0, _midrise_mse(sub), _entropy_dist_of_step(code, cell))
    bits = bits + rho.sum(axis=1)
    yq, post = np.where(sent, yq, 0.0), np.where(sent, post, lam)
    if np.any(fallback):
        head = math.ceil(cost_fixed) + 1.0  # mode symbol + the Shannon-Fano-Elias bit
        yq_f, post_f, bits_f = _encode_fixed(
            y[fallback], lam[fallback], np.maximum(budget[fallback] - head, 0.0)
        )
        yq[fallback], post[fallback] = yq_f, post_f
        bits[fallback] = np.where(bits_f > 0, bits_f + head, 0.0)
    return yq, post, bits


ZOOM = 1.0
"""Fixed-rate code: a component whose index falls in an outer (overload) cell keeps model
variance ``ZOOM * lam`` (no contraction: the quantizer zooms out relative to a granular hit),
so that its range catches up with an outlier (zooming quantizers: Brockett & Liberzon 2000;
Nair & Evans 2004). Without it, a Gaussian tail model of the overload cell lets outliers
diverge."""


def _encode_fixed(
    y: np.ndarray, lam: np.ndarray, budget: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-rate ``2^b``-cell midrise quantizer with zooming; ``sum b_j <= floor(budget)``."""
    steps, _ = _fixed_table()
    b = _fixed_allocation(lam, np.floor(budget))
    sigma = np.sqrt(lam)
    coded = b > 0
    half = np.exp2(np.maximum(b, 1) - 1.0)
    t = np.where(coded, steps[np.maximum(b, 1)], 1.0)
    cell = np.clip(np.floor(y / sigma / t) + half, 0.0, 2.0 * half - 1.0)
    outer = (cell == 0) | (cell == 2.0 * half - 1.0)
    lo = np.where(cell > 0, (cell - half) * t, -np.inf)
    hi = np.where(cell < 2.0 * half - 1.0, (cell + 1.0 - half) * t, np.inf)
    _, mean = _cell_stats(lo, hi)
    yq = np.where(coded, sigma * mean, 0.0)
    post = np.where(coded, np.where(outer, ZOOM * lam, lam * t**2 / 12.0), lam)
    return yq, post, b.sum(axis=1).astype(float)


# ---------------------------------------------------------------------------------------------
# The simulator
# ---------------------------------------------------------------------------------------------
def _is_diag(m: np.ndarray) -> bool:
    return m.shape[0] == m.shape[1] and not np.any(m - np.diag(np.diag(m)))


@dataclass(frozen=True, eq=False)
class _Group:
    """Loops of one state dimension (and one structure), stacked along axis 0."""

    index: np.ndarray  # positions of these loops among all loops
    n: int
    diag: bool
    a: np.ndarray  # diag: (k, n); general: (k, n, n)
    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    gain: np.ndarray  # L in u = -L xh
    sigma_v: np.ndarray  # diag: (k, n) variances; general: (k, n, n)
    noise_factor: np.ndarray  # diag: std devs; general: Cholesky factors
    g: np.ndarray  # weighting: diag (k, n) sqrt(w); general (k, n, n) G with W = G^T G
    g_inv: np.ndarray
    w: np.ndarray  # exact error weight A^T M A: diag (k, n); general (k, n, n)
    lam_floor: np.ndarray  # (k,) smallest eigenvalue of G Sigma_v G^T (general path)
    log2_det_a: np.ndarray  # (k,)


def _control_gain(p: Plant) -> np.ndarray:
    if np.allclose(p.r, 0.0) and p.n_input == p.n_state and np.linalg.matrix_rank(p.b) == p.n_state:
        return np.linalg.solve(p.b, p.a)  # deadbeat
    return np.linalg.pinv(p.r + p.b.T @ p.s @ p.b) @ p.b.T @ p.s @ p.a


def _error_weight(p: Plant) -> np.ndarray:
    w = p.a.T @ p.m @ p.a
    return 0.5 * (w + w.T)


def _weight(p: Plant) -> np.ndarray:
    w = _error_weight(p)
    scale = max(float(np.trace(w)) / p.n_state, 1e-300)
    return w + 1e-9 * scale * np.eye(p.n_state)


def _make_group(index: list[int], plants: list[Plant], diag: bool) -> _Group:
    n = plants[0].n_state
    gains = [_control_gain(p) for p in plants]
    weights = [_weight(p) for p in plants]
    if diag:
        a = np.stack([np.diag(p.a) for p in plants])
        w = np.stack([np.diag(x) for x in weights])
        sv = np.stack([np.diag(p.sigma_v) for p in plants])
        return _Group(
            index=np.asarray(index),
            n=n,
            diag=True,
            a=a,
            b=np.stack([np.diag(p.b) for p in plants]),
            q=np.stack([np.diag(p.q) for p in plants]),
            r=np.stack([np.diag(p.r) for p in plants]),
            gain=np.stack([np.diag(x) for x in gains]),
            sigma_v=sv,
            noise_factor=np.sqrt(sv),
            g=np.sqrt(w),
            g_inv=1.0 / np.sqrt(w),
            w=np.stack([np.diag(_error_weight(p)) for p in plants]),
            lam_floor=np.zeros(len(plants)),
            log2_det_a=np.array([p.log2_det_a for p in plants]),
        )
    gs, gis = [], []
    for w in weights:
        om, uw = np.linalg.eigh(w)
        om = np.maximum(om, 1e-300)
        gs.append(np.sqrt(om)[:, None] * uw.T)
        gis.append(uw / np.sqrt(om)[None, :])
    return _Group(
        index=np.asarray(index),
        n=n,
        diag=False,
        a=np.stack([p.a for p in plants]),
        b=np.stack([p.b for p in plants]),
        q=np.stack([p.q for p in plants]),
        r=np.stack([p.r for p in plants]),
        gain=np.stack(gains),
        sigma_v=np.stack([p.sigma_v for p in plants]),
        noise_factor=np.stack([np.linalg.cholesky(p.sigma_v) for p in plants]),
        g=np.stack(gs),
        g_inv=np.stack(gis),
        w=np.stack([_error_weight(p) for p in plants]),
        lam_floor=np.array(
            [np.linalg.eigvalsh(g @ p.sigma_v @ g.T).min() for g, p in zip(gs, plants, strict=True)]
        ),
        log2_det_a=np.array([p.log2_det_a for p in plants]),
    )


class SimulatedCost:
    """Real quantized control loops: the ``simulated`` cost mode (see the module docstring).

    Arguments:
        plants: one :class:`~sc3env.control.Plant` / :class:`~sc3env.config.LoopConfig`, or a
            sequence of them (``K`` loops; different state dimensions allowed).
        rng: seed or ``numpy.random.Generator``; fixes process noise, dither and initial
            states.
        batch_shape: leading shape of independent replicas (e.g. ``(n_envs,)`` or
            ``(n_rates, n_mc)``); every replica of every loop is an independent loop.
        code: ``"auto"`` (default: ``"ecsq"`` for ``n >= 32``, ``"fixed"`` below), ``"ecsq"``,
            ``"ecdq"`` or ``"fixed"`` (see the module docstring); resolved per state
            dimension in :attr:`codes`.
        margin_sd: entropy codes aim ``margin_sd`` standard deviations of the code length
            below the budget (fewer overflows; the bits left refine cells); ``None``: 1 for
            ``n >= 32``, 2 below (where an overflow costs relatively more); ignored for
            ``"fixed"``.
        escape_prob: probability of the two overflow modes in the mode code (``None``:
            ``2^-6`` for ``n >= 16``, ``2^-3`` below, where overflows are more frequent).
        min_rate: lowest rate (bits) at which an entropy code codes a component, or
            ``"auto"`` (:func:`auto_min_rate`, by the budget's margin over the intrinsic rate).
        diverge_limit: a loop with ``|x|^2`` (or the trace of its model covariance) above
            ``diverge_limit * tr(Sigma_v)`` is frozen and reports ``inf`` cost from then on
            (until :meth:`reset`).

    Example (the env's third cost mode)::

        sim = SimulatedCost(env.unwrapped.loops, rng)   # LoopConfig or Plant objects
        sim.reset(seed)
        cost = sim.step(info["task_bits"])             # per-loop cost of this cycle
        excess = sim.excess                             # cost - tr(Sigma_v S)

    Shapes: :meth:`step` takes task bits broadcastable to :attr:`shape` (``batch_shape + (K,)``,
    or ``batch_shape`` when a single plant was given) and returns the per-loop cost of the
    cycle, ``u_i^T R u_i + x_{i+1}^T Q x_{i+1}``. After a step, :attr:`cost`, :attr:`excess`
    (``cost - tr(Sigma_v S)``), :attr:`bits_used` (never above the task bits) and
    :attr:`diverged` hold that cycle's values.
    """

    def __init__(
        self,
        plants: Plant | LoopConfig | Sequence[Plant | LoopConfig],
        rng: np.random.Generator | int | None = None,
        *,
        batch_shape: tuple[int, ...] | int = (),
        code: str = "auto",
        margin_sd: float | None = None,
        escape_prob: float | None = None,
        min_rate: float | str = "auto",
        diverge_limit: float = 1e60,
    ) -> None:
        self._single = isinstance(plants, Plant | LoopConfig)
        seq = [plants] if self._single else list(plants)  # type: ignore[list-item]
        if not seq:
            raise ValueError("plants must contain at least one plant")
        self.plants: tuple[Plant, ...] = tuple(plant_from_loop(p) for p in seq)
        resolve_code(code, 1)  # validates
        if margin_sd is not None and not (math.isfinite(margin_sd) and margin_sd >= 0):
            raise ValueError(f"margin_sd must be None or a finite number >= 0, got {margin_sd!r}")
        if escape_prob is not None and not (0.0 < escape_prob < 1.0):
            raise ValueError(f"escape_prob must be None or in (0, 1), got {escape_prob!r}")
        if not (diverge_limit > 1.0):
            raise ValueError(f"diverge_limit must be > 1, got {diverge_limit!r}")
        bs = (batch_shape,) if isinstance(batch_shape, int | np.integer) else tuple(batch_shape)
        if any(isinstance(s, bool) or int(s) != s or s < 1 for s in bs):
            raise ValueError(f"batch_shape must hold positive integers, got {batch_shape!r}")
        self.batch_shape: tuple[int, ...] = tuple(int(s) for s in bs)
        self.code = code
        self.margin_sd = None if margin_sd is None else float(margin_sd)
        self.escape_prob = None if escape_prob is None else float(escape_prob)
        if min_rate != "auto" and not (
            isinstance(min_rate, int | float) and 0.0 <= min_rate <= MAX_BITS_PER_DIM / 2
        ):
            raise ValueError(f"min_rate must be 'auto' or in [0, 20] bits, got {min_rate!r}")
        self.min_rate: float | str = min_rate if min_rate == "auto" else float(min_rate)
        self.diverge_limit = float(diverge_limit)
        self.n_loops = len(self.plants)
        self.floor = np.array([p.lqr_floor for p in self.plants])
        """``tr(Sigma_v S)`` per loop: the full-information cost."""
        self.n_state = np.array([p.n_state for p in self.plants])
        self.log2_det_a = np.array([p.log2_det_a for p in self.plants])
        self.lqr_scale = np.array([p.lqr_scale for p in self.plants])
        keys: dict[tuple[int, bool], list[int]] = {}
        for i, p in enumerate(self.plants):
            diag = all(_is_diag(m) for m in (p.a, p.b, p.q, p.r, p.sigma_v))
            keys.setdefault((p.n_state, diag), []).append(i)
        self._groups = [
            _make_group(idx, [self.plants[i] for i in idx], diag) for (_, diag), idx in keys.items()
        ]
        self._m = int(np.prod(self.batch_shape, dtype=int))
        self.codes = tuple(resolve_code(code, g.n) for g in self._groups)
        """The code each group of loops runs (``"auto"`` resolved by state dimension)."""
        _fixed_table()  # build the tables up front (cached per process)
        for c in set(self.codes) - {"fixed"}:
            for level in _AUTO_MIN_RATES if min_rate == "auto" else (self.min_rate,):
                _entropy_curve(c, float(level))
            _midrise_table()
        self.reset(rng)

    # -- public API -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of task bits and costs: ``batch_shape + (K,)`` (``batch_shape`` if single)."""
        return self.batch_shape if self._single else (*self.batch_shape, self.n_loops)

    def reset(
        self,
        rng: np.random.Generator | int | Sequence[np.random.Generator] | None = None,
        *,
        initial_scale: float = 1.0,
    ) -> None:
        """Start every loop afresh: ``x_0 ~ N(0, s^2 Sigma_v)``, ``xp_0 = 0``,
        ``P_0 = s^2 Sigma_v`` with ``s = initial_scale`` (a large ``s`` starts far from the
        stationary regime, where the growth or decay of the state measures stability).

        ``rng`` (a seed or a Generator) reseeds; ``None`` keeps drawing from the current one;
        a sequence of one Generator per replica (``prod(batch_shape)`` of them, row-major)
        makes replica ``r`` draw only from ``rng[r]`` (so a batch of envs reproduces the
        single envs; the draws then loop over the replicas' generators).
        """
        if not (math.isfinite(initial_scale) and initial_scale > 0):
            raise ValueError(f"initial_scale must be a finite number > 0, got {initial_scale!r}")
        if isinstance(rng, Sequence) and not isinstance(rng, str):
            gens = list(rng)
            if len(gens) != self._m or not all(isinstance(r, np.random.Generator) for r in gens):
                raise ValueError(
                    f"rng: a sequence must hold one numpy Generator per replica ({self._m})"
                )
            self._gens: list[np.random.Generator] | None = gens
            self.rng = gens[0]
        elif rng is not None or not hasattr(self, "rng"):
            self._gens = None
            self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._x, self._xp, self._p = [], [], []
        m, s2 = self._m, float(initial_scale) ** 2
        for g in self._groups:
            k = g.index.size
            e = self._normal((k, g.n))
            if g.diag:
                self._x.append(initial_scale * g.noise_factor * e)
                self._p.append(np.broadcast_to(s2 * g.sigma_v, (m, k, g.n)).copy())
            else:
                self._x.append(initial_scale * np.einsum("kij,mkj->mki", g.noise_factor, e))
                self._p.append(np.broadcast_to(s2 * g.sigma_v, (m, k, g.n, g.n)).copy())
            self._xp.append(np.zeros((m, k, g.n)))
        flat = (m, self.n_loops)
        self._cost = np.full(flat, np.nan)
        self._err = np.full(flat, np.nan)
        self._bits = np.zeros(flat)
        self._diverged = np.zeros(flat, dtype=bool)
        self.cycle = 0

    def step(self, task_bits: np.ndarray | float) -> np.ndarray:
        """Run one cycle with ``task_bits`` bits allowed per loop; return the per-loop cost."""
        d = np.asarray(task_bits, dtype=float)
        try:
            d = np.broadcast_to(d, self.shape)
        except ValueError:
            raise ValueError(
                f"task_bits must broadcast to shape {self.shape}, got {np.shape(task_bits)}"
            ) from None
        if not np.all(np.isfinite(d)) or np.any(d < 0):
            raise ValueError("task_bits must be finite and >= 0")
        d = d.reshape(self._m, self.n_loops)
        for gi, g in enumerate(self._groups):
            self._step_group(gi, g, d[:, g.index])
        if np.any(self._bits > d + 1e-9):  # the codes guarantee this; never silently break it
            raise RuntimeError("internal error: a code used more bits than the budget")
        self.cycle += 1
        return self.cost

    def bound(self, task_bits: np.ndarray | float) -> np.ndarray:
        """The paper's lower bound ``l(D)`` (eq. (9)) for these loops, shaped like a cost."""
        d = np.broadcast_to(np.asarray(task_bits, dtype=float), self.shape)
        if self._single:
            p = self.plants[0]
            return lqr_cost_bound(d, p.n_state, p.log2_det_a, p.lqr_scale, p.lqr_floor)
        return lqr_cost_bound(d, self.n_state, self.log2_det_a, self.lqr_scale, self.floor)

    @property
    def cost(self) -> np.ndarray:
        """Last cycle's empirical cost ``u^T R u + x'^T Q x'`` (``inf`` once diverged)."""
        return self._shaped(self._cost)

    @property
    def excess(self) -> np.ndarray:
        """Last cycle's cost above the full-information floor ``tr(Sigma_v S)``."""
        return self._shaped(self._cost - self.floor)

    @property
    def error_cost(self) -> np.ndarray:
        """Last cycle's ``e_i^T A^T M A e_i``, ``e_i = x_i - xh_i`` the decoder's error.

        By the LQR separation identity (completing the square with the Riccati ``S``) the
        long-run mean of :attr:`cost` is ``tr(Sigma_v S) +`` the long-run mean of this, and this
        is free of the process-noise term, so it estimates the long-run excess with a far
        smaller variance (a control variate); it is the quantity the bound's first term bounds.
        """
        return self._shaped(self._err)

    @property
    def bits_used(self) -> np.ndarray:
        """Bits the encoder actually sent in the last cycle (``<= task_bits``)."""
        return self._shaped(self._bits)

    @property
    def diverged(self) -> np.ndarray:
        """Loops whose state passed ``diverge_limit`` (frozen, cost ``inf``)."""
        return self._shaped(self._diverged)

    def state_norm2(self) -> np.ndarray:
        """``|x_i|^2`` per loop (the current state)."""
        out = np.empty((self._m, self.n_loops))
        for g, x in zip(self._groups, self._x, strict=True):
            out[:, g.index] = np.sum(x * x, axis=-1)
        return self._shaped(out)

    # -- internals ------------------------------------------------------------------------
    def _normal(self, tail: tuple[int, ...]) -> np.ndarray:
        """Standard normals ``(m, *tail)``, replica by replica if each has its generator."""
        if self._gens is None:
            return self.rng.standard_normal((self._m, *tail))
        return np.stack([g.standard_normal(tail) for g in self._gens])

    def _uniform(self, k: int, n: int) -> np.ndarray:
        """Uniforms on [0, 1) for ``(m * k, n)`` encoder rows (replica-major)."""
        if self._gens is None:
            return self.rng.random((self._m * k, n))
        return np.concatenate([g.random((k, n)) for g in self._gens])

    def _shaped(self, a: np.ndarray) -> np.ndarray:
        return a.reshape(self.shape).copy()

    def _encode(
        self, gi: int, g: _Group, y: np.ndarray, lam: np.ndarray, budget: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        code = self.codes[gi]
        shp = y.shape
        y2, lam2, b2 = y.reshape(-1, shp[-1]), lam.reshape(-1, shp[-1]), budget.reshape(-1)
        if self.min_rate == "auto":
            min_rate = auto_min_rate(budget, g.n, g.log2_det_a).reshape(-1)
        else:
            min_rate = np.full(b2.shape, self.min_rate)
        if code == "fixed":
            yq, post, bits = _encode_fixed(y2, lam2, b2)
        else:
            yq, post, bits = _encode_entropy(
                y2,
                lam2,
                b2,
                self._uniform(shp[-2], shp[-1]) if code == "ecdq" else None,
                dither=code == "ecdq",
                margin_sd=self.margin_sd
                if self.margin_sd is not None
                else (1.0 if g.n >= AUTO_ENTROPY_MIN_DIM else 2.0),
                escape_prob=self.escape_prob
                if self.escape_prob is not None
                else (2.0**-6 if g.n >= 16 else 2.0**-3),
                min_rate=min_rate,
            )
        return yq.reshape(shp), post.reshape(shp), bits.reshape(shp[:-1])

    def _step_group(self, gi: int, g: _Group, budget: np.ndarray) -> None:
        x, xp, p = self._x[gi], self._xp[gi], self._p[gi]
        noise = self._normal(x.shape[1:])
        z = x - xp
        if g.diag:
            lam = g.g**2 * p
            yq, post, bits = self._encode(gi, g, g.g * z, lam, budget)
            xh = xp + yq * g.g_inv
            u = -g.gain * xh
            xn = g.a * x + g.b * u + g.noise_factor * noise
            cost = np.sum(g.q * xn**2 + g.r * u**2, axis=-1)
            err_cost = np.sum(g.w * (x - xh) ** 2, axis=-1)
            xp_n = g.a * xh + g.b * u
            p_n = g.a**2 * post * g.g_inv**2 + g.sigma_v
        else:
            c = g.g @ p @ g.g.swapaxes(-1, -2)
            lam, vecs = np.linalg.eigh(0.5 * (c + c.swapaxes(-1, -2)))
            lam = np.maximum(lam, g.lam_floor[:, None])  # G P G^T >= G Sigma G^T
            y = np.einsum("mkji,mkj->mki", vecs, np.einsum("kij,mkj->mki", g.g, z))
            yq, post, bits = self._encode(gi, g, y, lam, budget)
            h = g.g_inv @ vecs  # (m, k, n, n): decoded components back to state coordinates
            xh = xp + np.einsum("mkij,mkj->mki", h, yq)
            u = -np.einsum("kij,mkj->mki", g.gain, xh)
            xn = (
                np.einsum("kij,mkj->mki", g.a, x)
                + np.einsum("kij,mkj->mki", g.b, u)
                + np.einsum("kij,mkj->mki", g.noise_factor, noise)
            )
            cost = np.einsum("mki,kij,mkj->mk", xn, g.q, xn) + np.einsum(
                "mki,kij,mkj->mk", u, g.r, u
            )
            err_cost = np.einsum("mki,kij,mkj->mk", x - xh, g.w, x - xh)
            xp_n = np.einsum("kij,mkj->mki", g.a, xh) + np.einsum("kij,mkj->mki", g.b, u)
            e = (h * post[..., None, :]) @ h.swapaxes(-1, -2)
            p_n = g.a @ e @ g.a.swapaxes(-1, -2) + g.sigma_v
            p_n = 0.5 * (p_n + p_n.swapaxes(-1, -2))
        tr_sigma = np.sum(g.sigma_v, axis=-1) if g.diag else np.trace(g.sigma_v, axis1=-2, axis2=-1)
        tr_p = np.sum(p_n, axis=-1) if g.diag else np.trace(p_n, axis1=-2, axis2=-1)
        limit = self.diverge_limit * tr_sigma
        big = ~((np.sum(xn * xn, axis=-1) <= limit) & (tr_p <= limit))
        dead = self._diverged[:, g.index] | big
        keep = dead[..., None]
        self._x[gi] = np.where(keep, x, xn)
        self._xp[gi] = np.where(keep, xp, xp_n)
        self._p[gi] = np.where(keep if g.diag else keep[..., None], p, p_n)
        self._diverged[:, g.index] = dead
        self._cost[:, g.index] = np.where(dead, np.inf, cost)
        self._err[:, g.index] = np.where(dead, np.inf, err_cost)
        self._bits[:, g.index] = bits


# ---------------------------------------------------------------------------------------------
# The env's cost-model seam (sc3env.env.CostModel), built on first use
# ---------------------------------------------------------------------------------------------
def _cost_model_class() -> type:
    """``SimulatedCostModel``: :class:`SimulatedCost` behind :class:`sc3env.env.CostModel`.

    Built lazily (PEP 562 ``__getattr__``) so that this module does not import the env.
    Register with ``register_cost_mode("simulated", "sc3env.plant_sim:SimulatedCostModel")``.

    * Plants: the env passes only the loops' constants, so each loop runs the isotropic plant
      with its numbers (:func:`isotropic_plant`: ``A = 2^(a/n) I``, ``B = Q = I``, ``R = 0``,
      ``Sigma_v = (lqr_floor / n) I``), which needs ``lqr_scale == lqr_floor`` (true of the
      presets); code ``"auto"``.
    * :meth:`reset` gets one generator per env: each env draws from its own, so a batch of
      envs reproduces the single envs.
    * :meth:`step` returns the cycle's excess as ``e^T A^T M A e`` (:attr:`~SimulatedCost.
      error_cost`: finite, ``>= 0``, the same long-run mean as ``cost - tr(Sigma S)`` without
      the process-noise term), capped at the env's penalty; a diverged loop costs the
      penalty. ``info``: ``sim_cost`` (the raw ``u^T R u + x'^T Q x'``), ``sim_bits_used``,
      ``sim_diverged``.
    * Observation feature: ``log(tr(P) / tr(Sigma_v))`` of the decoder's prior covariance,
      scaled by ``log(1 + unstable_penalty)`` to ``[-1, 1]``.
    """
    from sc3env.env import CostModel, LoopConstants

    class SimulatedCostModel(CostModel):
        __doc__ = _cost_model_class.__doc__
        obs_features = 1

        def __init__(self, consts: LoopConstants, batch: tuple[int, ...]) -> None:
            super().__init__(consts, batch)
            plants = []
            for k, (n, a, scale, floor) in enumerate(
                zip(
                    consts.n_state,
                    consts.log2_det_a,
                    consts.lqr_scale,
                    consts.lqr_floor,
                    strict=True,
                )
            ):
                if not (floor > 0 and math.isclose(scale, floor, rel_tol=1e-9)):
                    raise ValueError(
                        f"cost_mode='simulated': loop {k} needs lqr_scale == lqr_floor > 0 "
                        f"(got {scale!r}, {floor!r}) to define its plant"
                    )
                plants.append(isotropic_plant(int(n), float(a), float(floor) / int(n)))
            self.sim = SimulatedCost(plants, 0, batch_shape=batch)
            self._cap = np.broadcast_to(np.asarray(consts.penalty, float), self.sim.shape)
            self._log_span = math.log1p(consts.unstable_penalty)
            self._tr_sigma = np.array([float(np.trace(p.sigma_v)) for p in plants])

        def reset(self, rngs: Sequence[np.random.Generator]) -> None:
            self.sim.reset(list(rngs) if self.batch else rngs[0])
            self.info = {}

        def step(self, task_bits: np.ndarray) -> np.ndarray:
            cost = self.sim.step(task_bits)
            err = self.sim.error_cost
            dead = self.sim.diverged
            excess = np.where(dead, self._cap, np.minimum(err, self._cap))
            self.info = {
                "sim_cost": cost,
                "sim_bits_used": self.sim.bits_used,
                "sim_diverged": dead,
            }
            return excess

        def observe(self) -> np.ndarray:
            tr = np.empty((self.sim._m, self.sim.n_loops))
            for g, p in zip(self.sim._groups, self.sim._p, strict=True):
                tr[:, g.index] = np.sum(p, axis=-1) if g.diag else np.trace(p, axis1=-2, axis2=-1)
            x = np.log(tr / self._tr_sigma) * (2.0 / self._log_span) - 1.0
            return np.clip(x, -1.0, 1.0).reshape(self.sim.shape).astype(np.float32)

    SimulatedCostModel.__module__ = __name__
    SimulatedCostModel.__qualname__ = "SimulatedCostModel"
    return SimulatedCostModel


def __getattr__(name: str) -> object:
    if name == "SimulatedCostModel":
        cls = _cost_model_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
