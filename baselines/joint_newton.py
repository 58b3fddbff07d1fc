"""Convex part of the joint optimum: per-loop cost, task bits and their derivatives in the
normalized resources, and the feasible-start Newton method for a fixed served set
(Boyd & Vandenberghe, Alg. 10.2): one iteration, whose direction comes from the per-loop
blocks by batched linear algebra (shared CPU) or from the 2x2 blocks in closed form
(per-loop CPU)."""

from __future__ import annotations

import numpy as np

from baselines.joint_problem import JointProblem
from baselines.p3 import inverse_rate_derivatives

_LN2 = float(np.log(2.0))
_ARMIJO = 0.1
_NEWTON_TOL = 1e-10


# --------------------------------------------------------------------------------------
# Per-loop evaluation in normalized variables x = (B_u / B_max, B_d / B_max[, f / f_max]).
# --------------------------------------------------------------------------------------
class _CostOfBits:
    """A loop's cost and its first two derivatives in the task bits D (``inf`` where the
    loop is unstable), with the per-loop constants computed once per problem."""

    def __init__(self, prob: JointProblem) -> None:
        self.dynamic = prob.cost_mode == "dynamic"
        self.beta = beta = 2.0 * _LN2 / prob.n_state
        self.log2_det_a = prob.log2_det_a
        self.log_coef = prob.dynamic_log_coef
        s = prob.lqr_scale
        self.s, self.sb, self.sb2 = s, s * beta, s * beta * beta

    def __call__(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Call under ``np.errstate(all="ignore")``."""
        if self.dynamic:
            c = np.exp(self.log_coef - self.beta * d)
            return c, -self.beta * c, self.beta * self.beta * c
        margin = d - self.log2_det_a
        # Written in r = 1/(e^z - 1) so that huge margins give 0, not inf/inf.
        r = 1.0 / np.expm1(self.beta * np.maximum(margin, 0.0))
        c = np.where(margin > 0, self.s * r, np.inf)  # also where D is undefined (NaN)
        r1 = 1.0 + r
        return c, -self.sb * r1 * r, self.sb2 * r1 * (r1 + r) * r


def _cost_of_d(prob: JointProblem, d: np.ndarray) -> tuple[np.ndarray, ...]:
    """Cost and its first two derivatives in D (inf where the loop is unstable)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _CostOfBits(prob)(d)


def _gamma(prob: JointProblem, y: np.ndarray | None) -> tuple[np.ndarray, ...]:
    """Compute time per task bit ``alpha / (rho f)`` and (shared CPU) its y-derivatives."""
    if not prob.cpu_shared:
        g = prob.alpha_cycles_per_bit / (prob.rho * prob.cpu_hz)
        return g, np.zeros_like(g), np.zeros_like(g)
    f_tot = prob.cpu_hz[:, None]
    k = prob.alpha_cycles_per_bit / (prob.rho * f_tot)
    with np.errstate(divide="ignore"):
        return k / y, -k / (y * y), 2.0 * k / y**3


def _evaluate(prob: JointProblem, x: np.ndarray, *, derivatives: bool = True):
    """Per-loop (cost, D, grad, Hess) at x of shape (N, K, p)."""
    b = prob.bandwidth_hz[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, u1, u2 = inverse_rate_derivatives(x[..., 0] * b, prob.c_ul_hz, 1.0 / prob.rho)
        v, v1, v2 = inverse_rate_derivatives(x[..., 1] * b, prob.c_dl_hz)
    gam, gam1, gam2 = _gamma(prob, x[..., 2] if prob.cpu_shared else None)
    g_tot = u + v + gam
    t = prob.cycle_s
    d = t / g_tot
    c, c1, c2 = _cost_of_d(prob, d)
    if not derivatives:
        return c, d
    grad_g = [u1 * b, v1 * b]
    diag_g = [u2 * b * b, v2 * b * b]
    if prob.cpu_shared:
        grad_g.append(gam1)
        diag_g.append(gam2)
    grad_g = np.stack(grad_g, axis=-1)
    diag_g = np.stack(diag_g, axis=-1)
    # D = T/G: grad D = -T/G^2 grad G; Hess D = 2T/G^3 gG gG^T - T/G^2 diag(G'').
    dd = -t / g_tot**2
    grad = (c1 * dd)[..., None] * grad_g
    coef_outer = c2 * (t * t / g_tot**4) + c1 * (2.0 * t / g_tot**3)
    hess = coef_outer[..., None, None] * (grad_g[..., :, None] * grad_g[..., None, :])
    p = grad_g.shape[-1]
    idx = np.arange(p)
    hess[..., idx, idx] += (-c1 * t / g_tot**2)[..., None] * diag_g
    return c, d, grad, hess


def _constraint_matrix(p: int) -> np.ndarray:
    if p == 2:
        return np.array([[1.0, 1.0]])
    return np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


class _BlockModel:
    """The Newton direction of :func:`_newton` from :func:`_evaluate`: per-loop ``p x p``
    Hessian blocks inverted by batched linear algebra and an ``m x m`` Schur complement
    (any p; the shared-CPU path)."""

    def __init__(self, prob: JointProblem) -> None:
        self.prob = prob
        self.p = 3 if prob.cpu_shared else 2
        self.e = _constraint_matrix(self.p)

    def evaluate(self, *x: np.ndarray, derivatives: bool):
        """:func:`_evaluate` at the coordinates ``x`` (each ``(N, K)``)."""
        return _evaluate(self.prob, np.stack(x, axis=-1), derivatives=derivatives)

    def direction(self, ev, served: np.ndarray | None, active: np.ndarray):
        """Newton step (per coordinate), prices ``(N, m)`` and decrement at evaluation
        ``ev``; ``served`` masks the unserved loops (None: every loop is served)."""
        _, _, grad, hess = ev
        p, e = self.p, self.e
        eye = np.eye(p)
        if served is not None:
            grad = np.where(served[..., None], grad, 0.0)
            hess = np.where(served[..., None, None], hess, eye)
        # A loop whose cost underflowed (margins of thousands of bits) has a zero Hessian:
        # a relative-plus-tiny ridge keeps the block invertible (it then yields bandwidth).
        ridge = 1e-12 * np.trace(hess, axis1=-2, axis2=-1) + 1e-300
        hess = hess + ridge[..., None, None] * eye
        hess = np.where(np.isfinite(hess).all(axis=(-2, -1))[..., None, None], hess, eye)
        hinv = np.linalg.inv(hess)
        hinv_et = hinv @ e.T  # (N, K, p, m)
        schur = np.einsum("ip,nkpj->nkij", e, hinv_et)
        rhs = np.einsum("nkpj,nkp->nkj", hinv_et, grad)
        if served is not None:
            schur = np.where(served[..., None, None], schur, 0.0)
            rhs = np.where(served[..., None], rhs, 0.0)
        # Cells without any served loop have a zero Schur block: keep them inert.
        m = e.shape[0]
        schur = np.where(active[:, None, None], schur.sum(axis=1), np.eye(m))
        nu = -np.linalg.solve(schur, rhs.sum(axis=1)[..., None])[..., 0]
        step = -np.einsum("nkpq,nkq->nkp", hinv, grad + nu[:, None, :] @ e)
        if served is not None:
            step = np.where(served[..., None], step, 0.0)
        decrement = -np.einsum("nkp,nkp->n", grad, step)
        return tuple(np.moveaxis(step, -1, 0)), nu, decrement


class _BandwidthModel:
    """:func:`_evaluate` for per-loop CPU (p = 2) over separate UL/DL arrays ``(N, K)``,
    the same formulas with the 2x2 Hessian written out and the per-loop constants
    precomputed, and the Newton direction of :func:`_newton` in closed form (no stacking,
    no batched linear algebra: the K = 1024 hot path)."""

    def __init__(self, prob: JointProblem) -> None:
        b = prob.bandwidth_hz[:, None]
        # In x = B / B_max: R_u ln 2 / B_max = x_u log1p(k_u / x_u) with k_u = c_u / B_max.
        self.k_u, self.k_d = prob.c_ul_hz / b, prob.c_dl_hz / b
        self.w_u = _LN2 / (prob.rho * b)
        self.w_d = _LN2 / b
        self.gam = prob.alpha_cycles_per_bit / (prob.rho * prob.cpu_hz)  # _gamma's
        self.t = prob.cycle_s
        self.cost = _CostOfBits(prob)

    @classmethod
    def of(cls, prob: JointProblem) -> _BandwidthModel:
        """The model of ``prob``, built once per problem (its arrays are never written;
        a solve builds it for the same problem several times)."""
        model = prob.__dict__.get("_bandwidth_model")
        if model is None:
            model = cls(prob)
            object.__setattr__(prob, "_bandwidth_model", model)
        return model

    def evaluate(self, xu: np.ndarray, xd: np.ndarray, derivatives: bool):
        """``(c, d)`` or ``(c, d, g_u, g_d, h_uu, h_ud, h_dd)`` at ``x = (xu, xd)``."""
        k_u, k_d = self.k_u, self.k_d
        lg_u, lg_d = np.log1p(k_u / xu), np.log1p(k_d / xd)
        inv_u = 1.0 / (xu * lg_u)  # B_max / (R_u ln 2)
        inv_d = 1.0 / (xd * lg_d)
        u = self.w_u * inv_u
        v = self.w_d * inv_d
        g_tot = u + v
        g_tot += self.gam
        d = self.t / g_tot
        c, c1, c2 = self.cost(d)
        if not derivatives:
            return c, d
        q_u, q_d = k_u / (xu + k_u), k_d / (xd + k_d)
        r1_u, r1_d = lg_u - q_u, lg_d - q_d  # R' ln 2
        # -du/dx = u R'/R, d2u/dx2 = u (2 R'^2 - R R'')/R^2 (R'' ln 2 = -q^2/B), in x.
        ui, vi = u * inv_u, v * inv_d
        gu = ui * r1_u
        gv = vi * r1_d
        hu = (2.0 * r1_u * r1_u + lg_u * q_u * q_u) * ui * inv_u
        hv = (2.0 * r1_d * r1_d + lg_d * q_d * q_d) * vi * inv_d
        # D = T/G: dD = -(T/G^2) dG, d2D = 2 T/G^3 dG dG^T - (T/G^2) d2G.
        inv_g = 1.0 / g_tot
        td = d * inv_g  # T / G^2
        c1td = c1 * td
        outer = (c2 * td + 2.0 * c1 * inv_g) * td
        ogu = outer * gu
        ogv = outer * gv
        return c, d, c1td * gu, c1td * gv, ogu * gu - c1td * hu, ogu * gv, ogv * gv - c1td * hv

    @staticmethod
    def direction(ev, served: np.ndarray | None, active: np.ndarray):
        """:meth:`_BlockModel.direction` with the 2x2 blocks inverted in closed form."""
        _, _, g1, g2, h11, h12, h22 = ev
        ridge = 1e-12 * (h11 + h22) + 1e-300
        h11 = h11 + ridge
        h22 = h22 + ridge
        # A block that is not finite (an unserved loop, an overflow) is replaced by I.
        ok_h = np.isfinite(h11 + h12 + h22)
        if served is not None:
            ok_h &= served
            g1 = np.where(served, g1, 0.0)
            g2 = np.where(served, g2, 0.0)
        if not ok_h.all():
            h11 = np.where(ok_h, h11, 1.0)
            h22 = np.where(ok_h, h22, 1.0)
            h12 = np.where(ok_h, h12, 0.0)
        # H^-1 = adj(H) / det(H), with det taken of H / tr(H) (a cost that underflowed
        # has a Hessian of ~1e-300, whose plain determinant would underflow to 0).
        inv_tr = 1.0 / (h11 + h22)
        h11, h12, h22 = h11 * inv_tr, h12 * inv_tr, h22 * inv_tr
        inv_det = inv_tr / (h11 * h22 - h12 * h12)
        a1 = (h22 - h12) * inv_det  # H^-1 1
        a2 = (h11 - h12) * inv_det
        schur, rhs = a1 + a2, a1 * g1 + a2 * g2
        if served is not None:
            schur = np.where(served, schur, 0.0)
            rhs = np.where(served, rhs, 0.0)
        if active.all():
            nu = -rhs.sum(axis=1) / schur.sum(axis=1)
        else:
            nu = np.where(active, -rhs.sum(axis=1) / np.where(active, schur.sum(axis=1), 1.0), 0.0)
        p1 = g1 + nu[:, None]
        p2 = g2 + nu[:, None]
        s1 = (h12 * p2 - h22 * p1) * inv_det
        s2 = (h12 * p1 - h11 * p2) * inv_det
        if served is not None:
            s1 = np.where(served, s1, 0.0)
            s2 = np.where(served, s2, 0.0)
        return (s1, s2), nu[:, None], -(g1 * s1 + g2 * s2).sum(axis=1)


def _marginal_start(model: _BandwidthModel, xs: tuple[np.ndarray, ...], ev, mask):
    """A better start for :func:`_newton` (every loop served, per-loop CPU): each loop's
    marginal cost along its total bandwidth ``w`` (at its split) modelled as exponential,
    ``m(w) = m0 exp(-kappa (w - w0))`` (exact for the dynamic cost at fixed spectral
    efficiency, far closer than Newton's quadratic model for the stationary one), and the
    price equalizing the modelled marginals with the bandwidths summing to the cell, in
    closed form. Kept per cell where it lowers a finite cost; else the given start. ``mask``:
    the served loops (None: all); the others stay at 0."""
    xu, xd = xs
    c, _, g1, g2, h11, h12, h22 = ev
    w = xu + xd
    phi = xu / w
    psi = 1.0 - phi
    m0 = -(g1 * phi + g2 * psi)
    ik = m0 / ((h11 * phi + 2.0 * h12 * psi) * phi + h22 * psi * psi)  # 1 / kappa
    lm = np.log(m0)
    if mask is not None:
        ik = np.where(mask, ik, 0.0)
        lm = np.where(mask, lm, 0.0)
    price = ((w + lm * ik).sum(axis=1) - 1.0) / ik.sum(axis=1)
    w_new = w + (lm - price[:, None]) * ik
    w_new *= 1.0 / w_new.sum(axis=1, keepdims=True)
    x_new = (w_new * phi, w_new * psi)
    if mask is not None:
        x_new = tuple(np.where(mask, a, 0.0) for a in x_new)
    ev_new = model.evaluate(*x_new, derivatives=True)
    if mask is None:
        f0, f1 = c.sum(axis=1), ev_new[0].sum(axis=1)
        pos = (w_new > 0).all(axis=1)
    else:
        f0 = np.where(mask, c, 0.0).sum(axis=1)
        f1 = np.where(mask, ev_new[0], 0.0).sum(axis=1)
        pos = ((w_new > 0) | ~mask).all(axis=1)
    # A start outside the domain (f0 = inf: a served set that does not fit) stays put.
    ok = (f1 < f0) & np.isfinite(f0) & np.isfinite(f1) & pos
    if ok.all():
        return x_new, ev_new
    if not ok.any():
        return xs, ev
    okc = ok[:, None]
    return (
        tuple(np.where(okc, a, b) for a, b in zip(x_new, xs, strict=True)),
        tuple(np.where(okc, a, b) for a, b in zip(ev_new, ev, strict=True)),
    )


def _newton(
    prob: JointProblem,
    x: np.ndarray,
    served: np.ndarray,
    max_iter: int = 100,
    model: _BlockModel | _BandwidthModel | None = None,
    *,
    return_eval: bool = False,
    model_steps: int = 2,
) -> tuple:
    """Feasible-start equality-constrained Newton over the served loops of each cell.

    ``x`` (N, K, p) must satisfy the coupling constraints with equality over served loops
    and lie in the domain. Returns the optimum, the prices (N, m) in normalized units and
    the iteration count. ``model`` computes the direction: by default the closed form for
    per-loop CPU (:class:`_BandwidthModel`), else the batched blocks (:class:`_BlockModel`).
    The coordinates are kept as separate ``(N, K)`` arrays (no stacking in the loop).
    ``return_eval``: also return the per-loop ``(cost, D)`` at the returned optimum (as
    ``model.evaluate`` gives them there, so the caller need not evaluate again).
    ``model_steps``: steps of :func:`_marginal_start` first (per-loop CPU, every cell active).
    """
    if model is None:
        model = _BlockModel(prob) if prob.cpu_shared else _BandwidthModel.of(prob)
    # Masks only where some loop is not served (usually every loop is).
    mask = None if served.all() else served

    def sel(a: np.ndarray) -> np.ndarray:
        return a if mask is None else np.where(mask, a, 0.0)

    def cell_cost(c_: np.ndarray, x_: tuple[np.ndarray, ...]):
        pos = x_[0] > 0
        for a in x_[1:]:
            pos &= a > 0
        if mask is not None:
            pos |= ~mask
        return sel(c_).sum(axis=1), pos.all(axis=1)

    xs = tuple(sel(x[..., i]) for i in range(x.shape[-1]))
    active = served.any(axis=1)
    done = ~active
    nu = nu_new = np.zeros((x.shape[0], _constraint_matrix(x.shape[-1]).shape[0]))
    it = 0
    ev = model.evaluate(*xs, derivatives=True)
    ev_final = None
    if isinstance(model, _BandwidthModel) and active.all():
        # Two model steps bring the start from ~15% above the optimum to a Newton decrement
        # ~1e-4 of f: about 3 Newton iterations instead of 7.
        for _ in range(model_steps):
            xs, ev = _marginal_start(model, xs, ev, mask)
    while it < max_iter:
        it += 1
        step, nu_new, decrement = model.direction(ev, mask, active)
        finite = np.isfinite(decrement)
        if not finite.all():
            # A start outside the domain (a served set that does not fit): it stays put.
            stuck = ~finite
            step = tuple(np.where(stuck[:, None], 0.0, s) for s in step)
            decrement = np.where(stuck, 0.0, decrement)
        f0 = sel(ev[0]).sum(axis=1)
        newly = ((decrement <= 2.0 * _NEWTON_TOL * np.abs(f0)) | ~np.isfinite(f0)) & ~done
        if newly.any():
            # Polish: one more full Newton step squares the (already tiny) KKT residual;
            # keep it where it stays in the domain and does not raise f beyond rounding.
            x_p = tuple(a + s for a, s in zip(xs, step, strict=True))
            ev_p = model.evaluate(*x_p, derivatives=False)
            f_pol, dom = cell_cost(ev_p[0], x_p)
            ok_pol = (newly & dom & (f_pol <= f0 + 1e-14 * np.abs(f0)))[:, None]
            xs = tuple(np.where(ok_pol, a, b) for a, b in zip(x_p, xs, strict=True))
            if return_eval and (done | newly).all():
                # (cost, D) at the final iterate: the polished one where kept (a cell done
                # before has not moved since, so ev is at its iterate).
                ev_final = tuple(np.where(ok_pol, a, b) for a, b in zip(ev_p, ev[:2], strict=True))
            nu = np.where(newly[:, None], nu_new, nu)
            done |= newly
        if done.all():
            break
        # Backtracking from the full step, evaluated with derivatives: when it is accepted
        # (nearly always) that evaluation is the next iteration's.
        none_done = not done.any()
        t = np.where(done, 0.0, 1.0)
        near = decrement <= 1e-10 * np.abs(f0)
        if none_done:  # the same as below with t = 1
            x_t = tuple(a + s for a, s in zip(xs, step, strict=True))
        else:
            x_t = tuple(a + t[:, None] * s for a, s in zip(xs, step, strict=True))
        ev_t = model.evaluate(*x_t, derivatives=True)
        c_t = ev_t[0]
        for _ in range(60):
            f_try, dom = cell_cost(c_t, x_t)
            # Near the optimum f changes at rounding level, where Armijo cannot tell: take
            # the full (quadratically convergent) step if f does not rise beyond rounding.
            armijo = f_try <= f0 - _ARMIJO * t * decrement
            rounding = near & (f_try <= f0 + 1e-13 * np.abs(f0))
            ok = (dom & np.isfinite(f_try) & (armijo | rounding)) | (t == 0)
            if ok.all():
                break
            none_done = False  # (the shortcut below is for a full step everywhere)
            t = np.where(ok, t, 0.5 * t)
            x_t = tuple(a + t[:, None] * s for a, s in zip(xs, step, strict=True))
            c_t = model.evaluate(*x_t, derivatives=False)[0]
            ev_t = None
        if none_done:
            # Full step accepted everywhere (the common case): what follows reduces to this.
            xs, ev = x_t, ev_t
            continue
        # No acceptable step at all: the cell is at its optimum to rounding.
        stalled = ~ok | (t == 0)
        nu = np.where((stalled & ~done)[:, None], nu_new, nu)
        done |= stalled
        t = np.where(ok, t, 0.0)[:, None]
        xs = tuple(a + t * s for a, s in zip(xs, step, strict=True))
        ev = ev_t if ev_t is not None else model.evaluate(*xs, derivatives=True)
    else:
        nu = np.where(done[:, None], nu, nu_new)
    if return_eval:
        return np.stack(xs, axis=-1), nu, it, ev[:2] if ev_final is None else ev_final
    return np.stack(xs, axis=-1), nu, it
