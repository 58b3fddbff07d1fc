"""The Lagrangian dual of the served-set choice (congested cells): per-loop price responses
and the maximization of the dual over the price(s), by a search on exact evaluations."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from baselines.joint_newton import (
    _ARMIJO,
    _LN2,
    _BandwidthModel,
    _constraint_matrix,
    _cost_of_d,
    _evaluate,
)
from baselines.joint_problem import JointProblem, _repeat_cells


# --------------------------------------------------------------------------------------
# The Lagrangian dual of the served-set choice (congested cells).
# --------------------------------------------------------------------------------------
# With prices lam >= 0 on the coupling constraints (normalized units: cost per unit of x),
#   d(lam) = sum_k min(P_k, psi_k(lam)) - lam . 1,   psi_k(lam) = min_{x_k} c_k(x_k) + lam . E x_k
# is a lower bound on the optimum at ANY lam (weak duality; c_k uncapped and convex, the cap
# only enters through min(P_k, .)). A loop served at all gets at least its requirement r_k
# (below it, its capped cost is P_k and its resources are better given back), so on its
# served branch the inner minimum may be taken over x_k >= r_k: psi^S_k >= psi_k, and
# psi^S_k = P_k + lam . E r_k when the free minimizer lies below r_k (convexity).
# psi_k is concave and increasing in lam, with d psi_k / d lam = E x_k (envelope theorem).
@dataclass(frozen=True)
class _Dual:
    """The dual at prices ``lam`` (N, m): per-loop served-branch values ``psi`` (N, K),
    resources ``use`` (N, K, m) at the per-loop minimizers, the per-loop minimizers ``x``,
    ``slope = d use / d lam`` (N, K, m, m) and the bound ``value`` (N,)."""

    lam: np.ndarray
    psi: np.ndarray
    use: np.ndarray
    value: np.ndarray
    x: np.ndarray
    slope: np.ndarray

    def where(self, pick: np.ndarray, other: _Dual) -> _Dual:
        """Per cell: ``self`` where ``pick``, else ``other``."""
        out = {}
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            out[f.name] = np.where(pick.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        return _Dual(**out)


def _price_response(
    prob: JointProblem,
    lam: np.ndarray,
    x0: np.ndarray,
    mask: np.ndarray,
    max_iter: int = 100,
    tol: float = 1e-15,
    info: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-loop ``argmin_x c_k(x) + lam_k . E x`` by damped Newton from ``x0`` (inside the
    domain), loops independent; ``lam`` (N, K, m). Returns ``(x, value, slope)`` with
    ``slope = -E H^-1 E^T``; ``value`` is a lower estimate (less the Newton decrement) of the
    minimum, ``inf`` off ``mask``. A loop stops at a decrement ``<= tol |f|`` (``info``, if
    given, receives those that did as ``info["done"]``)."""
    if not prob.cpu_shared:
        return _price_response_bandwidth(prob, lam[..., 0], x0, mask, max_iter, tol, info)
    # Shared CPU (p = 3): the blocks by batched linear algebra.
    p = x0.shape[-1]
    e = _constraint_matrix(p)
    lin = lam @ e  # (N, K, p): the price of each coordinate
    x = np.where(mask[..., None], x0, 0.5)
    done = ~mask
    dec = np.zeros(mask.shape)

    def newton_step(x_):
        c_, _, grad, hess = _evaluate(prob, x_)
        eye = np.eye(p)
        ridge = 1e-12 * np.trace(hess, axis1=-2, axis2=-1) + 1e-300
        hess = hess + ridge[..., None, None] * eye
        good = np.isfinite(hess).all(axis=(-2, -1)) & np.isfinite(c_)
        hinv = np.linalg.inv(np.where(good[..., None, None], hess, eye))
        gl = grad + lin
        step = -np.einsum("nkpq,nkq->nkp", hinv, gl)
        slope = -np.einsum("ip,nkpq,jq->nkij", e, hinv, e)
        return c_, step, -np.einsum("nkp,nkp->nk", gl, step), slope, good

    def value(x_: np.ndarray) -> np.ndarray:
        return _evaluate(prob, x_, derivatives=False)[0] + np.einsum("nkp,nkp->nk", x_, lin)

    for _ in range(max_iter):
        c, step, dec, slope, good = newton_step(x)
        f0 = c + np.einsum("nkp,nkp->nk", x, lin)
        done |= (dec <= tol * np.abs(f0) + 1e-300) | ~good
        if np.all(done):
            break
        t = np.where(done, 0.0, 1.0)
        near = dec <= 1e-10 * np.abs(f0)
        for _ in range(60):
            xt = x + t[..., None] * step
            ft = value(xt)
            dom = np.all(xt > 0, axis=-1) & np.isfinite(ft)
            # Near the minimum f changes at rounding level: accept what does not rise.
            ok = dom & ((ft <= f0 - _ARMIJO * t * dec) | (near & (ft <= f0 + 1e-13 * np.abs(f0))))
            ok |= t == 0
            if np.all(ok):
                break
            t = np.where(ok, t, 0.5 * t)
        t = np.where(ok, t, 0.0)
        done |= t == 0
        x = x + t[..., None] * step
    val = value(x) - np.maximum(dec, 0.0)
    if info is not None:
        info["done"] = done
    return x, np.where(mask, val, np.inf), np.where(mask[..., None, None], slope, 0.0)


def _price_response_bandwidth(
    prob: JointProblem,
    lam: np.ndarray,
    x0: np.ndarray,
    mask: np.ndarray,
    max_iter: int,
    tol: float,
    info: dict | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_price_response` for per-loop CPU (``lam`` (N, K), the bandwidth price): the
    same damped Newton on the closed-form 2x2 blocks (:class:`_BandwidthModel`), with the
    coordinates kept apart and the trial point evaluated with derivatives, which are the
    next iteration's when it is accepted (nearly always)."""
    model = _BandwidthModel.of(prob)
    xu = np.where(mask, x0[..., 0], 0.5)
    xd = np.where(mask, x0[..., 1], 0.5)
    done = ~mask
    dec = np.zeros(mask.shape)
    ev = model.evaluate(xu, xd, True)
    for _ in range(max_iter):
        c, _, g1, g2, h11, h12, h22 = ev
        ridge = 1e-12 * (h11 + h22) + 1e-300
        h11, h22 = h11 + ridge, h22 + ridge
        # Inverse through H / tr(H): an underflowed cost has a Hessian of ~1e-300.
        inv_tr = 1.0 / (h11 + h22)
        a11, a12, a22 = h11 * inv_tr, h12 * inv_tr, h22 * inv_tr
        inv_det = inv_tr / (a11 * a22 - a12 * a12)
        p1, p2 = g1 + lam, g2 + lam
        s1 = (a12 * p2 - a22 * p1) * inv_det
        s2 = (a12 * p1 - a11 * p2) * inv_det
        slope = -(a11 + a22 - 2.0 * a12) * inv_det
        good = np.isfinite(s1 + s2 + slope) & np.isfinite(c)
        if not good.all():
            s1, s2 = np.where(good, s1, 0.0), np.where(good, s2, 0.0)
        dec = -(p1 * s1 + p2 * s2)
        f0 = c + lam * (xu + xd)
        abs_f0 = np.abs(f0)
        done |= (dec <= tol * abs_f0 + 1e-300) | ~good
        if done.all():
            break
        t = np.where(done, 0.0, 1.0)
        near = dec <= 1e-10 * abs_f0
        for _ in range(60):
            xu_t, xd_t = xu + t * s1, xd + t * s2
            ev = model.evaluate(xu_t, xd_t, True)
            ft = ev[0] + lam * (xu_t + xd_t)
            dom = (xu_t > 0) & (xd_t > 0) & np.isfinite(ft)
            # Near the minimum f changes at rounding level: accept what does not rise.
            ok = dom & ((ft <= f0 - _ARMIJO * t * dec) | (near & (ft <= f0 + 1e-13 * abs_f0)))
            ok |= t == 0
            if ok.all():
                break
            t = np.where(ok, t, 0.5 * t)
        if ok.all():
            xu, xd = xu_t, xd_t  # ev is at this point
        else:
            t = np.where(ok, t, 0.0)
            xu, xd = xu + t * s1, xd + t * s2
            ev = model.evaluate(xu, xd, True)
        done |= t == 0
    val = ev[0] + lam * (xu + xd) - np.maximum(dec, 0.0)
    if info is not None:
        info["done"] = done
    slope = np.where(mask, slope, 0.0)[..., None, None]
    return np.stack([xu, xd], axis=-1), np.where(mask, val, np.inf), slope


def _dual_at(
    prob: JointProblem,
    lam: np.ndarray,
    allowed: np.ndarray,
    req_x: np.ndarray,
    x0: np.ndarray,
    max_iter: int = 100,
) -> _Dual:
    """The dual bound at prices ``lam`` (N, m). ``req_x``: each allowed loop's requirement
    point (normalized); ``x0``: starts of the per-loop Newton (inside the domain)."""
    lam_k = np.broadcast_to(lam[:, None, :], (*prob.shape, lam.shape[1]))
    x, psi, slope = _price_response(prob, lam_k, x0, allowed, max_iter)
    return _served_branch(prob, lam, allowed, req_x, x, psi, slope)


def _served_branch(
    prob: JointProblem,
    lam: np.ndarray,
    allowed: np.ndarray,
    req_x: np.ndarray,
    x: np.ndarray,
    psi: np.ndarray,
    slope: np.ndarray,
) -> _Dual:
    """:func:`_dual_at` from the per-loop free minima ``(x, psi, slope)`` at ``lam``."""
    e = _constraint_matrix(x.shape[-1])
    lam_k = np.broadcast_to(lam[:, None, :], (*prob.shape, lam.shape[1]))
    use = np.einsum("mp,nkp->nkm", e, x)
    if not prob.cpu_shared:
        # Served branch with x >= r: a free minimizer below the requirement means the
        # served optimum sits at the requirement, where the cost is (just under) P.
        use_req = np.einsum("mp,nkp->nkm", e, req_x)
        below = np.any(use < use_req * (1.0 - 1e-12), axis=-1) & allowed
        at_req = (1.0 - 1e-8) * (prob.penalty + np.einsum("nkm,nkm->nk", use_req, lam_k))
        psi = np.where(below, np.maximum(psi, at_req), psi)
        use = np.where(below[..., None], use_req, use)
        slope = np.where(below[..., None, None], 0.0, slope)
    psi = np.where(allowed, psi, np.inf)
    value = np.minimum(prob.penalty, psi).sum(axis=1)
    value = value - lam.sum(axis=1)
    return _Dual(lam, psi, use, value, x, slope)


def _maximize_dual(
    prob: JointProblem,
    allowed: np.ndarray,
    req_x: np.ndarray,
    lam0: np.ndarray,
    warm: tuple[np.ndarray, np.ndarray] | None = None,
) -> _Dual:
    """Maximize the concave dual; every evaluation is a valid bound, the best is kept.

    Along one price (the others fixed), ``d`` is smooth between the loops' thresholds
    ``t_k`` and has a kink at each; its supergradient ``sum_{t_k > lam} use_k - 1`` decreases
    in ``lam``. Each price is searched by :func:`_maximize_dual_price`; with a shared
    CPU the two in turn, once each (the CPU price from the root's): coordinate ascent,
    which may stop short of the joint maximum (the search then explores more sets), but
    any prices give a bound. (The CPU price was searched along the piece of a fixed
    served set before: measured 2.5x slower over 180 problems, and one cell at K = 256
    left uncertified that this proves.) ``warm``:
    ``(cells, x)``, cells whose root served every allowed loop, with its optimum ``x``:
    there ``lam0`` is the dual's price already if every loop is served at it."""
    lam = np.maximum(lam0, 1e-300)
    x0 = np.where(allowed[..., None], req_x, 0.5)
    m = lam.shape[1]
    best = None
    for _round in range(1):
        for j in range(m):
            cur = _maximize_dual_price(prob, allowed, req_x, lam, x0, warm, j)
            best = cur if best is None else cur.where(cur.value > best.value, best)
            lam, x0 = best.lam, np.where(allowed[..., None], best.x, x0)
    return best


# --------------------------------------------------------------------------------------
# Along a price: a bracketed search on exact evaluations, from a model guess.
# --------------------------------------------------------------------------------------
SEARCH_MAX_EVALS = 40
"""At most this many dual evaluations per cell in :func:`_maximize_dual_price`."""


def _exponential_model(prob: JointProblem, allowed: np.ndarray, x0: np.ndarray):
    """Per-loop model of the served branch along total bandwidth ``w`` (split and CPU kept):
    the cost ``c0 exp(-beta (w - w0))`` for ``w >= w0``, fitted at the requirement point
    ``x0`` (value, slope ``-m0`` and curvature ``beta m0`` along ``x0``'s own direction).
    Then the price response is ``w(lam) = w0 + log(m0 / lam) / beta`` and the threshold
    (``psi(t) = P``) is ``t = P beta / z`` with ``z - log z = 1 + beta w0 + log(c0 / P)``
    (``z = 1 + beta w(t)``). Returns ``(t, a, ib, ok)`` with
    ``w(lam) = a - ib log lam``; ``ok``: loops whose fit is usable; and ``(d0, slope_d)``,
    the task bits at ``x0`` and their slope in ``w`` (for :func:`_start_at_price`)."""
    w0 = x0[..., 0] + x0[..., 1]
    dirn = x0 / np.where(w0 > 0, w0, 1.0)[..., None]  # dw = 1 along dirn (CPU kept)
    if prob.cpu_shared:
        dirn[..., 2] = 0.0
        c0, d0, grad, hess = _evaluate(prob, x0)
        m0 = -np.einsum("nkp,nkp->nk", grad, dirn)
        curv = np.einsum("nkp,nkpq,nkq->nk", dirn, hess, dirn)
    else:  # (the same from the closed-form 2x2 blocks)
        c0, d0, g1, g2, h11, h12, h22 = _BandwidthModel.of(prob).evaluate(
            x0[..., 0], x0[..., 1], True
        )
        phi, psi = dirn[..., 0], dirn[..., 1]
        m0 = -(g1 * phi + g2 * psi)
        curv = (h11 * phi + 2.0 * h12 * psi) * phi + h22 * psi * psi
    slope_d = -m0 / _cost_of_d(prob, d0)[1]  # dD/dw = (dc/dw) / (dc/dD)
    beta = curv / m0
    rhs = 1.0 + beta * w0 + np.log(c0 / prob.penalty)
    ok = allowed & (w0 > 0) & (m0 > 0) & (beta > 0) & np.isfinite(beta * rhs) & (rhs > 1.0)
    rhs = np.where(ok, rhs, 2.0)
    z = 2.0 * rhs + 1.0  # right of the root of the convex z - log z - rhs: monotone descent
    for _ in range(30):
        z = z - (z - np.log(z) - rhs) * z / (z - 1.0)
    ib = np.where(ok, 1.0 / beta, 0.0)
    t = np.where(ok, prob.penalty * beta / z, 0.0)
    a = np.where(ok, w0 + np.log(np.where(ok, m0, 1.0)) * ib, 0.0)
    return t, a, ib, ok & (t > 0) & np.isfinite(t), (d0, slope_d)


def _start_at_price(
    prob: JointProblem, x0: np.ndarray, lam: float, d0: np.ndarray, slope_d: np.ndarray
) -> np.ndarray:
    """Starts for the per-loop minima at price ``lam`` from the requirement points ``x0``:
    the task bits taken linear in ``w`` (``D = d0 + slope_d (w - w0)``, split and CPU
    kept) and the cost in ``D`` exact, the minimizer ``-c'(D) slope_d = lam`` is closed
    form: stationary ``s beta r (1 + r) = mu`` with ``r = 1 / (2^(2 (D - a)/n) - 1)``,
    dynamic ``beta c = mu`` (``mu = lam / slope_d``, ``beta = 2 ln 2 / n``). Near the
    requirement the cost is a barrier in the margin, which the exponential model of
    :func:`_exponential_model` misses by ~10% in ``w`` (Newton then creeps there)."""
    beta = 2.0 * _LN2 / prob.n_state
    mu = lam / slope_d
    if prob.cost_mode == "dynamic":
        d = (prob.dynamic_log_coef - np.log(mu / beta)) / beta
    else:
        q = mu / (prob.lqr_scale * beta)
        r = 2.0 * q / (1.0 + np.sqrt(1.0 + 4.0 * q))  # the root of r^2 + r = q
        d = prob.log2_det_a + np.log1p(1.0 / r) / beta
    w0 = x0[..., 0] + x0[..., 1]
    scale = 1.0 + (d - d0) / (slope_d * np.where(w0 > 0, w0, 1.0))
    scale = np.where(np.isfinite(scale) & (scale > 1.0) & (slope_d > 0), scale, 1.0)
    x = x0.copy()
    x[..., :2] *= scale[..., None]
    return x


def _model_price(t: np.ndarray, a: np.ndarray, ib: np.ndarray, ok: np.ndarray) -> float:
    """Maximizer of the modelled dual (one cell): on the piece serving the loops of the
    ``i`` largest thresholds, ``sum (a - ib log lam) = 1`` in closed form; the piece is
    the first whose supergradient at its lower threshold is >= 0, else the kink there."""
    order = np.argsort(-np.where(ok, t, -np.inf))[: int(ok.sum())]
    if order.size == 0:
        return float("nan")
    ts, ca, cb = t[order], np.cumsum(a[order]), np.cumsum(ib[order])
    s_minus = ca - np.log(ts) * cb - 1.0  # the supergradient just below each threshold
    hit = np.flatnonzero(s_minus >= 0)
    i = int(hit[0]) if hit.size else order.size  # loops served on the piece above t_i
    if i == 0:
        return float(ts[0])
    smooth = np.exp((ca[i - 1] - 1.0) / cb[i - 1]) if cb[i - 1] > 0 else np.inf
    lower = ts[i] if i < order.size else 0.0
    return float(min(max(smooth, lower), ts[i - 1]))


def _local_model(lam: float, use: np.ndarray, psi: np.ndarray, slope: np.ndarray, pen, ok):
    """Refit of the per-loop models at an evaluation at ``lam`` (one cell, per-loop uses
    ``use`` of the priced resource at the free minimizers, values ``psi``, ``slope = d use
    / d lam``): the use linear in
    ``log lam`` (``w(lam') = a - ib log lam'``, exact to first order) and the threshold
    from a quadratic model of ``psi`` in ``log lam`` (``psi' = lam use``, ``psi'' = lam
    use + lam^2 slope``), the root nearest ``lam`` (to third order when it is near)."""
    g1 = lam * use
    g2 = g1 + lam * lam * slope
    r = pen - psi
    disc = g1 * g1 + 2.0 * g2 * r
    dl = np.where(disc >= 0.0, 2.0 * r / (g1 + np.sqrt(np.maximum(disc, 0.0))), r / g1)
    ib = -lam * slope
    ok = ok & (use > 0) & (ib >= 0) & np.isfinite(dl + ib + psi)
    t = np.where(ok, lam * np.exp(np.clip(np.where(ok, dl, 0.0), -5.0, 5.0)), 0.0)
    ib = np.where(ok, ib, 0.0)
    return t, np.where(ok, use + ib * np.log(lam), 0.0), ib, ok


def _maximize_dual_price(
    prob: JointProblem,
    allowed: np.ndarray,
    req_x: np.ndarray,
    lam0: np.ndarray,
    x0: np.ndarray,
    warm: tuple[np.ndarray, np.ndarray] | None = None,
    j: int = 0,
) -> _Dual:
    """:func:`_maximize_dual` along price ``j``, per cell (the search is scalar); the start
    below is the bandwidth price's (``j = 0``); along the CPU price, ``lam0`` and ``x0``.

    ``s(lam) = sum_{psi_k < P_k} use_k - 1`` is a supergradient of the concave ``d`` and
    decreasing: smooth between the loops' thresholds, with a downward jump at each. Each
    step evaluates the per-loop minima exactly at ``lam``, refits every loop's use and
    threshold there (:func:`_local_model`) and moves to the maximizer of the modelled dual
    (:func:`_model_price`: a smooth zero or a kink), kept inside the bracket ``s(lo) > 0 >
    s(hi)`` of the exact evaluations. Near ``lam`` the models are exact to second order,
    so the steps converge fast to a smooth maximum or to the threshold of a kink. The
    first price is the models' fitted at the requirement points
    (:func:`_exponential_model`), or, for ``warm`` cells (see :func:`_maximize_dual`), the
    root's price and optimum (measured: the models' price is far off, 1e-12 for 1349, in a
    `default` K = 1024 cycle that fits but whose root is not proven). Any price gives a
    valid bound (the last evaluation is converged tightly); the search only makes it tight.
    """
    n = prob.shape[0]
    if n > 1:
        parts = [
            _maximize_dual_price(
                _repeat_cells(prob, np.array([c])),
                allowed[c : c + 1],
                req_x[c : c + 1],
                lam0[c : c + 1],
                x0[c : c + 1],
                None
                if warm is None or not warm[0][c]
                else (warm[0][c : c + 1], warm[1][c : c + 1]),
                j,
            )
            for c in range(n)
        ]
        return _Dual(
            **{f.name: np.concatenate([getattr(d, f.name) for d in parts]) for f in fields(_Dual)}
        )
    pen = prob.penalty[0]
    e_j = _constraint_matrix(x0.shape[-1])[j]
    if j > 0:
        lam, x_start = float(lam0[0, j]), x0.copy()
    elif warm is not None and warm[0][0] and lam0[0, 0] > 1e-300:
        lam = float(lam0[0, 0])
        x_start = np.where(allowed[..., None] & (warm[1] > 0).all(axis=-1)[..., None], warm[1], x0)
    else:
        t, a, ib, ok, d_fit = _exponential_model(prob, allowed, x0)
        lam = _model_price(t[0], a[0], ib[0], ok[0])
        if not (np.isfinite(lam) and lam > 0):
            lam = float(lam0[0, 0])
        x_start = np.where(allowed[..., None], _start_at_price(prob, x0, lam, *d_fit), x0)
    lo, hi = 0.0, np.inf
    lam_v = lam0.copy()
    info: dict = {}
    for _ in range(SEARCH_MAX_EVALS):
        lam_v[0, j] = lam
        lam_k = np.broadcast_to(lam_v[:, None, :], (*prob.shape, lam_v.shape[1]))
        ev = _price_response(prob, lam_k, x_start, allowed, 12, tol=1e-12, info=info)
        x, psi, slope = ev
        x_start = np.where(allowed[..., None], x, x_start)
        use, sl, psi = x[0] @ e_j, slope[0, :, j, j], psi[0]
        served = allowed[0] & (psi < pen)
        s = float(use[served].sum()) - 1.0
        converged = bool(info["done"].all())
        if converged and s > 0.0:  # (only converged minima move the bracket)
            lo = lam
        elif converged and s < 0.0:
            hi = lam
        elif converged:
            break
        new = _model_price(*_local_model(lam, use, psi, sl, pen, allowed[0]))
        # By concavity d(lam*) <= d(lam) + s (lam* - lam): stop when the bound at lam is
        # within 1e-10 of its maximum (it holds at any price; the duality gap that the
        # served-set search closes is far larger), or lam is converged to rounding.
        value = float(np.minimum(pen, psi).sum() - lam_v.sum())
        small = abs(s * (new - lam)) <= 1e-10 * abs(value) or abs(new - lam) <= 1e-12 * lam
        if converged and (small or (np.isfinite(hi) and hi - lo <= 1e-12 * hi)):
            return _served_branch(prob, lam_v, allowed, req_x, *ev)
        if not lo < new < hi:
            new = (
                float(np.sqrt(lo * hi))
                if lo > 0.0 and np.isfinite(hi)
                else (4.0 * lam if s > 0.0 else 0.25 * lam)
            )
        lam = new
    lam_v[0, j] = lam
    return _dual_at(prob, lam_v, allowed, req_x, x_start, 100)
