"""The Lagrangian dual of the served-set choice (congested cells): per-loop price responses,
their penalty thresholds, and the exact maximization of the dual over the price(s)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from baselines.joint_newton import _ARMIJO, _BandwidthModel, _constraint_matrix, _evaluate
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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-loop ``argmin_x c_k(x) + lam_k . E x`` by damped Newton from ``x0`` (inside the
    domain), loops independent; ``lam`` (N, K, m). Returns ``(x, value, slope)`` with
    ``slope = -E H^-1 E^T``; ``value`` is a lower estimate (less the Newton decrement) of the
    minimum, ``inf`` off ``mask``."""
    p = x0.shape[-1]
    e = _constraint_matrix(p)
    lin = lam @ e  # (N, K, p): the price of each coordinate
    model = None if prob.cpu_shared else _BandwidthModel(prob)
    x = np.where(mask[..., None], x0, 0.5)
    done = ~mask
    dec = np.zeros(mask.shape)

    def newton_step(x_):
        if model is None:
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
        c_, _, g1, g2, h11, h12, h22 = model.evaluate(x_[..., 0], x_[..., 1], True)
        ridge = 1e-12 * (h11 + h22) + 1e-300
        h11, h22 = h11 + ridge, h22 + ridge
        # Inverse through H / tr(H): an underflowed cost has a Hessian of ~1e-300.
        inv_tr = 1.0 / (h11 + h22)
        a11, a12, a22 = h11 * inv_tr, h12 * inv_tr, h22 * inv_tr
        inv_det = inv_tr / (a11 * a22 - a12 * a12)
        p1, p2 = g1 + lin[..., 0], g2 + lin[..., 1]
        s1 = (a12 * p2 - a22 * p1) * inv_det
        s2 = (a12 * p1 - a11 * p2) * inv_det
        slope = (-(a11 + a22 - 2.0 * a12) * inv_det)[..., None, None]
        good = np.isfinite(s1 + s2 + slope[..., 0, 0]) & np.isfinite(c_)
        step = np.stack([np.where(good, s1, 0.0), np.where(good, s2, 0.0)], axis=-1)
        return c_, step, -(p1 * step[..., 0] + p2 * step[..., 1]), slope, good

    def value(x_: np.ndarray) -> np.ndarray:
        if model is None:
            c_ = _evaluate(prob, x_, derivatives=False)[0]
        else:
            c_ = model.evaluate(x_[..., 0], x_[..., 1], False)[0]
        return c_ + np.einsum("nkp,nkp->nk", x_, lin)

    for _ in range(max_iter):
        c, step, dec, slope, good = newton_step(x)
        f0 = c + np.einsum("nkp,nkp->nk", x, lin)
        done |= (dec <= 1e-15 * np.abs(f0) + 1e-300) | ~good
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
    return x, np.where(mask, val, np.inf), np.where(mask[..., None, None], slope, 0.0)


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
    e = _constraint_matrix(x0.shape[-1])
    lam_k = np.broadcast_to(lam[:, None, :], (*prob.shape, lam.shape[1]))
    x, psi, slope = _price_response(prob, lam_k, x0, allowed, max_iter)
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


def _thresholds(
    prob: JointProblem,
    allowed: np.ndarray,
    lam0: np.ndarray,
    j: int,
    x0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-loop price ``t_k`` of resource ``j`` (the other prices fixed at ``lam0``) at
    which ``psi_k = P_k``: served in the dual iff ``lam_j < t_k``, with the per-loop
    minimizer there.

    One Newton method per loop on ``(x_k, lam_kj)`` for the system ``grad c_k(x) + E^T lam
    = 0`` (``x`` minimizes the Lagrangian) and ``c_k(x) + lam . E x = P_k`` (at the
    threshold): the Jacobian is ``H`` bordered by ``E_j`` and the residual ``q = grad c_k
    + E^T lam``, solved through ``H^-1`` (closed form for the 2x2 blocks). Steps that leave
    the domain are halved; ``lam`` stays positive. The thresholds only order the loops and
    place the search (the bound is evaluated exactly at the end), so a loop left
    unconverged costs no validity."""
    p = x0.shape[-1]
    e = _constraint_matrix(p)
    lam = np.broadcast_to(lam0[:, None, :], (*prob.shape, lam0.shape[1])).copy()
    model = None if prob.cpu_shared else _BandwidthModel(prob)
    x = np.where(allowed[..., None], x0, 0.5)
    if j > 0:
        # Along the CPU price (shared CPU) the thresholds stay at the start price: resolved,
        # they place the coordinate search where the served-set search is weaker (measured
        # on `dense` shared at 200 kHz: a cycle left 18% uncertified); the search along the
        # CPU price is then the Newton of the piece alone.
        return np.where(allowed, lam[..., j], 0.0), x

    def evaluate(x_: np.ndarray):
        if model is None:
            return _evaluate(prob, x_)
        c_, d_, g1, g2, h11, h12, h22 = model.evaluate(x_[..., 0], x_[..., 1], True)
        return c_, d_, (g1, g2), (h11, h12, h22)

    def newton_step(ev, lam_: np.ndarray):
        """``(dx, dlam_j, E_j H^-1 E_j^T)`` of the bordered system at evaluation ``ev``."""
        c_, _, grad, hess = ev
        use = np.einsum("mp,nkp->nkm", e, x)
        f3 = c_ + np.einsum("nkm,nkm->nk", lam_, use) - prob.penalty
        if model is not None:
            # 2x2 blocks (E = [1 1]): H^-1 through H / tr(H), as in the Newton direction.
            h11, h12, h22 = hess
            ridge = 1e-12 * (h11 + h22) + 1e-300
            h11, h22 = h11 + ridge, h22 + ridge
            inv_tr = 1.0 / (h11 + h22)
            a11, a12, a22 = h11 * inv_tr, h12 * inv_tr, h22 * inv_tr
            inv_det = inv_tr / (a11 * a22 - a12 * a12)
            q1, q2 = grad[0] + lam_[..., 0], grad[1] + lam_[..., 0]
            s1, s2 = (a22 * q1 - a12 * q2) * inv_det, (a11 * q2 - a12 * q1) * inv_det
            b1, b2 = (a22 - a12) * inv_det, (a11 - a12) * inv_det  # H^-1 E_j
            dl = (q1 * s1 + q2 * s2 - f3) / (use[..., 0] - q1 * b1 - q2 * b2)
            return np.stack([-s1 - dl * b1, -s2 - dl * b2], axis=-1), dl, b1 + b2
        eye = np.eye(p)
        ridge = 1e-12 * np.trace(hess, axis1=-2, axis2=-1) + 1e-300
        hess = hess + ridge[..., None, None] * eye
        good = np.isfinite(hess).all(axis=(-2, -1))
        hinv = np.linalg.inv(np.where(good[..., None, None], hess, eye))
        q = grad + lam_ @ e
        s_ = np.einsum("nkpq,nkq->nkp", hinv, q)
        b_ = hinv @ e[j]
        dl = (np.einsum("nkp,nkp->nk", q, s_) - f3) / (
            use[..., j] - np.einsum("nkp,nkp->nk", q, b_)
        )
        return -s_ - dl[..., None] * b_, dl, b_ @ e[j]

    # Start: the tangent from (0, P_k) to an exponential fit c0 exp(-beta (w - w0)) of the
    # loop's cost along resource j at x0 (slope -g_j, curvature 1 / (E_j H^-1 E_j^T)):
    # z = beta w solves z - log(1 + z) = beta w0 + log(c0 / P), the tangent's slope is
    # P beta / (1 + z). From the root's price instead, Newton creeps up by doublings.
    ev = evaluate(x)
    _, _, hj = newton_step(ev, lam)
    ej = e[j]
    slope = -(ev[2] @ ej if model is None else ev[2][0]) / (ej @ ej)
    w0 = x @ ej
    beta = 1.0 / (hj * slope)
    rhs = beta * w0 + np.log(ev[0] / prob.penalty)
    z = rhs + np.log1p(rhs) + 1.0  # right of the root: Newton descends monotonically
    for _ in range(20):
        z = z - (z - np.log1p(z) - rhs) * (1.0 + z) / z
    good = allowed & (slope > 0) & (rhs > 0) & np.isfinite(z) & (beta > 0)
    lam[..., j] = np.where(good, prob.penalty * beta / (1.0 + z), lam[..., j])
    scale = np.where(good, z / (beta * w0), 1.0)
    x = x + ((scale - 1.0)[..., None] * ej) * x
    ev = evaluate(x)
    conv = ~allowed
    for _ in range(40):
        dx, dl, _ = newton_step(ev, lam)
        cur = lam[..., j]
        ok_step = np.isfinite(dl) & np.isfinite(dx).all(axis=-1) & ~conv
        dl = np.where(ok_step, dl, 0.0)
        dx = np.where(ok_step[..., None], dx, 0.0)
        conv |= ~ok_step | (np.abs(dl) <= 1e-7 * cur)
        # Halve a step that leaves the domain or changes the price by more than a factor 4.
        t = np.where(conv, 0.0, 1.0)
        for _ in range(30):
            xt = x + t[..., None] * dx
            ev_t = evaluate(xt)
            new = cur + t * dl
            within = (new >= 0.25 * cur) & (new <= 4.0 * cur)
            ok = (np.all(xt > 0, axis=-1) & np.isfinite(ev_t[0]) & within) | (t == 0)
            if ok.all():
                break
            t = np.where(ok, t, 0.5 * t)
        if not ok.all():
            t = np.where(ok, t, 0.0)
            xt = x + t[..., None] * dx
            ev_t = evaluate(xt)
            new = cur + t * dl
        conv |= t == 0
        # Where t = 0, xt is x: the evaluation at xt is the next iteration's.
        x, ev = xt, ev_t
        lam[..., j] = new
        if conv.all():
            break
    return np.where(allowed, lam[..., j], 0.0), x


PROBE_ALL_MAX_K = 32
"""Up to this many loops the dual search probes every threshold in one batched solve."""


def _maximize_dual(
    prob: JointProblem, allowed: np.ndarray, req_x: np.ndarray, lam0: np.ndarray
) -> _Dual:
    """Maximize the concave dual; every evaluation is a valid bound, the best is kept.

    Along one price (the others fixed), ``d`` is smooth between the loops' thresholds
    ``t_k`` and has a kink at each; its supergradient ``sum_{t_k > lam} use_k - 1`` decreases
    in ``lam``. A binary search over the sorted thresholds finds the piece where it changes
    sign, then Newton (fixed served set) finds the smooth maximum if it lies inside that
    piece; else the maximum is the kink. With a shared CPU the two prices are searched in
    turn, once each from the root's prices: coordinate ascent, which may stop short of the
    joint maximum (the search then explores more sets), but any prices give a bound."""
    lam = np.maximum(lam0, 1e-300)
    x0 = np.where(allowed[..., None], req_x, 0.5)
    m = lam.shape[1]
    best = None
    for _round in range(1):
        for j in range(m):
            cur = _maximize_dual_along(prob, allowed, req_x, lam, j, x0)
            best = cur if best is None else cur.where(cur.value > best.value, best)
            lam, x0 = best.lam, np.where(allowed[..., None], best.x, x0)
    return best


def _maximize_dual_along(
    prob: JointProblem,
    allowed: np.ndarray,
    req_x: np.ndarray,
    lam0: np.ndarray,
    j: int,
    x0: np.ndarray,
) -> _Dual:
    """:func:`_maximize_dual` along price ``j``: returns the dual at the maximizer found,
    evaluated exactly (converged per-loop minima)."""
    n, k = prob.shape
    thr, x_thr = _thresholds(prob, allowed, lam0, j, x0)
    order = np.argsort(-np.where(allowed, thr, -np.inf), axis=1)
    t_sorted = np.take_along_axis(thr, order, axis=1)
    m = allowed.sum(axis=1)
    rows = np.arange(n)

    def at(lam_j: np.ndarray, start: np.ndarray, max_iter: int = 3) -> _Dual:
        lam = lam0.copy()
        lam[:, j] = np.maximum(lam_j, 1e-300)
        return _dual_at(prob, lam, allowed, req_x, start, max_iter)

    # Smallest i (largest threshold) with s^-(t_i) >= 0, the loop at t_i counted in.
    lo = np.zeros(n, dtype=int)
    hi = m.copy()  # i = m means: no threshold qualifies (every allowed loop served)
    x_start = x_thr
    if k <= PROBE_ALL_MAX_K:
        # Few loops: every threshold probed at once (one batched solve, not log2 K).
        cells = np.repeat(rows, k)
        lam_all = lam0[cells].copy()
        lam_all[:, j] = np.maximum(t_sorted.ravel(), 1e-300)
        dl = _dual_at(
            _repeat_cells(prob, cells), lam_all, allowed[cells], req_x[cells], x_thr[cells], 3
        )
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.arange(k)[None, :].repeat(n, 0), axis=1)
        incl = rank[cells] <= np.tile(np.arange(k), n)[:, None]
        s_all = np.where(incl & allowed[cells], dl.use[..., j], 0.0).sum(axis=1) - 1.0
        ok = (s_all.reshape(n, k) >= 0) & (np.arange(k)[None, :] < m[:, None])
        lo = np.where(ok.any(axis=1), np.argmax(ok, axis=1), m)
        hi = lo
    while np.any(lo < hi):
        mid = np.where(lo < hi, (lo + hi) // 2, np.minimum(lo, m - 1))
        dl = at(t_sorted[rows, np.maximum(mid, 0)], x_start)
        x_start = np.where(allowed[..., None], dl.x, x_start)
        # Counted by rank, not by psi <= P: the loop at its own threshold is included.
        incl = np.zeros_like(allowed)
        np.put_along_axis(incl, order, np.arange(k)[None, :] <= mid[:, None], axis=1)
        s_minus = np.where(incl & allowed, dl.use[..., j], 0.0).sum(axis=1) - 1.0
        active = lo < hi
        lo = np.where(active & (s_minus < 0), mid + 1, lo)
        hi = np.where(active & (s_minus >= 0), mid, hi)
    # The piece above t_i serves the i loops of larger thresholds: s > 0 at its bottom
    # means the smooth maximum lies inside it (s < 0 at its top, where the search failed);
    # else the maximum is the kink t_i. Newton with that served set, kept in the bracket.
    i = lo
    fixed = np.zeros_like(allowed)
    np.put_along_axis(fixed, order, np.arange(k)[None, :] < i[:, None], axis=1)
    fixed &= allowed
    lam_lo = np.where(i < m, t_sorted[rows, np.minimum(i, k - 1)], 0.0)
    lam_hi = np.where(i > 0, t_sorted[rows, np.maximum(i - 1, 0)], lam_lo)
    lam_c = lam_lo.copy()
    settled = i == 0
    for it_ in range(60):
        dl = at(lam_c, x_start)
        x_start = np.where(allowed[..., None], dl.x, x_start)
        s = np.where(fixed, dl.use[..., j], 0.0).sum(axis=1) - 1.0
        ds = np.where(fixed, dl.slope[..., j, j], 0.0).sum(axis=1)
        if it_ == 0:
            settled |= s <= 0  # the kink at t_i (or lam = 0 when everything fits)
        lam_lo = np.where(s > 0, lam_c, lam_lo)
        lam_hi = np.where(s < 0, lam_c, lam_hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            new = lam_c - s / ds
        out = ~((new > lam_lo) & (new < lam_hi)) | ~np.isfinite(new)
        new = np.where(out, 0.5 * (lam_lo + lam_hi), new)
        settled |= np.abs(new - lam_c) <= 1e-12 * np.maximum(lam_c, 1e-300)
        settled |= lam_hi - lam_lo <= 1e-11 * lam_hi
        lam_c = np.where(settled, lam_c, new)
        if np.all(settled):
            break
    return at(lam_c, x_start, 100)
