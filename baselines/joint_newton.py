"""Convex part of the joint optimum: per-loop cost, task bits and their derivatives in the
normalized resources, and the feasible-start Newton method for a fixed served set
(Boyd & Vandenberghe, Alg. 10.2): the generic path (per-loop blocks, batched linear
algebra; shared CPU) and the closed-form 2x2 path for per-loop CPU."""

from __future__ import annotations

import numpy as np

from baselines.joint_problem import JointProblem
from baselines.p3 import inverse_rate_derivatives

_LN2 = float(np.log(2.0))
_ARMIJO = 0.1
_NEWTON_TOL = 1e-15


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


def _in_domain(prob: JointProblem, x: np.ndarray, served: np.ndarray) -> np.ndarray:
    pos = np.all(x > 0, axis=-1)
    return np.where(served, pos, True)


def _newton(
    prob: JointProblem, x: np.ndarray, served: np.ndarray, max_iter: int = 100
) -> tuple[np.ndarray, np.ndarray, int]:
    """Feasible-start equality-constrained Newton over the served loops of each cell.

    ``x`` must satisfy the coupling constraints with equality over served loops and lie in
    the domain. Returns the optimum, the prices (N, m) in normalized units and the
    iteration count.
    """
    p = x.shape[-1]
    e = _constraint_matrix(p)
    m = e.shape[0]
    n_cells = x.shape[0]
    nu = np.zeros((n_cells, m))
    active = np.any(served, axis=1)
    done = ~active
    eye = np.eye(p)
    it = 0
    while it < max_iter:
        it += 1
        c, _, grad, hess = _evaluate(prob, x)
        sm = served[..., None]
        grad = np.where(sm, grad, 0.0)
        hess = np.where(sm[..., None], hess, eye)
        # A loop whose cost underflowed (margins of thousands of bits) has a zero Hessian:
        # a relative-plus-tiny ridge keeps the block invertible (it then yields bandwidth).
        ridge = 1e-12 * np.trace(hess, axis1=-2, axis2=-1) + 1e-300
        hess = hess + ridge[..., None, None] * eye
        hess = np.where(np.isfinite(hess).all(axis=(-2, -1))[..., None, None], hess, eye)
        hinv = np.linalg.inv(hess)
        hinv_et = hinv @ e.T  # (N, K, p, m)
        schur = np.einsum("ip,nkpj->nkij", e, hinv_et)
        schur = np.where(served[..., None, None], schur, 0.0).sum(axis=1)  # (N, m, m)
        rhs = np.einsum("nkpj,nkp->nkj", hinv_et, grad)
        rhs = np.where(served[..., None], rhs, 0.0).sum(axis=1)  # (N, m)
        # Cells without any served loop have a zero Schur block: keep them inert.
        schur = np.where(active[:, None, None], schur, np.eye(m))
        nu_new = -np.linalg.solve(schur, rhs[..., None])[..., 0]
        step = -np.einsum("nkpq,nkq->nkp", hinv, grad + nu_new[:, None, :] @ e)
        step = np.where(sm, step, 0.0)
        decrement = -np.einsum("nkp,nkp->n", grad, step)
        f0 = np.where(served, c, 0.0).sum(axis=1)
        # A start outside the domain (a served set that does not fit) cannot move: stop it.
        newly = ((decrement <= 2.0 * _NEWTON_TOL * np.abs(f0)) | ~np.isfinite(f0)) & ~done
        if np.any(newly):
            # Polish: one more full Newton step squares the (already tiny) KKT residual;
            # keep it where it stays in the domain and does not raise f beyond rounding.
            x_pol = x + step
            c_pol, _ = _evaluate(prob, x_pol, derivatives=False)
            f_pol = np.where(served, c_pol, 0.0).sum(axis=1)
            ok_pol = (
                newly
                & np.all(_in_domain(prob, x_pol, served), axis=1)
                & (f_pol <= f0 + 1e-14 * np.abs(f0))
            )
            x = np.where(ok_pol[:, None, None], x_pol, x)
            nu = np.where(newly[:, None], nu_new, nu)
            done |= newly
        if np.all(done):
            break
        t = np.where(done, 0.0, 1.0)
        for _ in range(60):
            x_try = x + t[:, None, None] * step
            c_try, _ = _evaluate(prob, x_try, derivatives=False)
            ok_dom = np.all(_in_domain(prob, x_try, served), axis=1)
            f_try = np.where(served, c_try, 0.0).sum(axis=1)
            # Near the optimum f changes at rounding level, where Armijo cannot tell: take
            # the full (quadratically convergent) step if f does not rise beyond rounding.
            near = decrement <= 1e-10 * np.abs(f0)
            armijo = f_try <= f0 - _ARMIJO * t * decrement
            rounding = near & (f_try <= f0 + 1e-13 * np.abs(f0))
            ok = ok_dom & np.isfinite(f_try) & (armijo | rounding)
            ok |= t == 0
            if np.all(ok):
                break
            t = np.where(ok, t, 0.5 * t)
        # No acceptable step at all: the cell is at its optimum to rounding.
        stalled = ~ok | (t == 0)
        nu = np.where((stalled & ~done)[:, None], nu_new, nu)
        done |= stalled
        t = np.where(ok, t, 0.0)
        x = x + t[:, None, None] * step
    else:
        nu = np.where(done[:, None], nu, nu_new)
    return x, nu, it


class _BandwidthModel:
    """:func:`_evaluate` for per-loop CPU (p = 2) over separate UL/DL arrays ``(N, K)``,
    the same formulas with the 2x2 Hessian written out and the per-loop constants
    precomputed (no stacking, no batched linear algebra: the K = 1024 hot path)."""

    def __init__(self, prob: JointProblem) -> None:
        self.b = prob.bandwidth_hz[:, None]
        self.b2 = self.b * self.b
        self.c_u, self.c_d = prob.c_ul_hz, prob.c_dl_hz
        self.w_u = _LN2 / prob.rho
        self.gam = _gamma(prob, None)[0]
        self.t = prob.cycle_s
        self.cost = _CostOfBits(prob)

    def evaluate(self, xu: np.ndarray, xd: np.ndarray, derivatives: bool):
        """``(c, d)`` or ``(c, d, g_u, g_d, h_uu, h_ud, h_dd)`` at ``x = (xu, xd)``."""
        b = self.b
        bu, bd = xu * b, xd * b
        c_u, c_d = self.c_u, self.c_d
        lg_u, lg_d = np.log1p(c_u / bu), np.log1p(c_d / bd)
        inv_u = 1.0 / (bu * lg_u)  # 1 / (R_u ln 2)
        inv_d = 1.0 / (bd * lg_d)
        u = self.w_u * inv_u
        v = _LN2 * inv_d
        g_tot = u + v
        g_tot += self.gam
        t = self.t
        d = t / g_tot
        c, c1, c2 = self.cost(d)
        if not derivatives:
            return c, d
        q_u, q_d = c_u / (bu + c_u), c_d / (bd + c_d)
        r1_u, r1_d = lg_u - q_u, lg_d - q_d  # R' ln 2
        # u' b = -u R'/R b, u'' b^2 = u (2 R'^2 - R R'')/R^2 b^2 (R'' ln 2 = -q^2/B).
        ui, vi = u * inv_u, v * inv_d
        gu = -ui * r1_u * b
        gv = -vi * r1_d * b
        hu = (2.0 * r1_u * r1_u + lg_u * q_u * q_u) * ui * inv_u * self.b2
        hv = (2.0 * r1_d * r1_d + lg_d * q_d * q_d) * vi * inv_d * self.b2
        inv_g = 1.0 / g_tot
        td = t * inv_g * inv_g  # T / G^2
        scale = -c1 * td
        outer = (c2 * td + 2.0 * c1 * inv_g) * td
        ogu = outer * gu
        ogv = outer * gv
        return c, d, scale * gu, scale * gv, ogu * gu + scale * hu, ogu * gv, ogv * gv + scale * hv


def _newton_bandwidth(
    prob: JointProblem, x: np.ndarray, served: np.ndarray, max_iter: int = 100
) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`_newton` for per-loop CPU (one coupling constraint, 2x2 blocks in closed
    form): the same iteration, step rule, stopping rule and polish."""
    model = _BandwidthModel(prob)
    # Masks only where some loop is not served (usually every loop is).
    masked = not bool(np.all(served))

    def sel(a: np.ndarray, fill: float) -> np.ndarray:
        return np.where(served, a, fill) if masked else a

    xu = sel(x[..., 0], 0.0)
    xd = sel(x[..., 1], 0.0)
    n_cells = x.shape[0]
    nu = np.zeros(n_cells)
    nu_new = nu
    active = np.any(served, axis=1)
    done = ~active
    it = 0

    def cell_cost(c_: np.ndarray, xu_: np.ndarray, xd_: np.ndarray):
        pos = (xu_ > 0) & (xd_ > 0)
        dom = np.all(~served | pos, axis=1) if masked else np.all(pos, axis=1)
        return sel(c_, 0.0).sum(axis=1), dom

    ev = model.evaluate(xu, xd, True)
    while it < max_iter:
        it += 1
        c, _, g1, g2, h11, h12, h22 = ev
        ridge = 1e-12 * (h11 + h22) + 1e-300
        h11 = h11 + ridge
        h22 = h22 + ridge
        # A block that is not finite (an unserved loop, an overflow) is replaced by I.
        ok_h = np.isfinite(h11 + h12 + h22)
        if masked:
            ok_h &= served
        if not np.all(ok_h):
            h11 = np.where(ok_h, h11, 1.0)
            h22 = np.where(ok_h, h22, 1.0)
            h12 = np.where(ok_h, h12, 0.0)
        g1 = sel(g1, 0.0)
        g2 = sel(g2, 0.0)
        # H^-1 = adj(H) / det(H), with det taken of H / tr(H) (a cost that underflowed
        # has a Hessian of ~1e-300, whose plain determinant would underflow to 0).
        inv_tr = 1.0 / (h11 + h22)
        h11, h12, h22 = h11 * inv_tr, h12 * inv_tr, h22 * inv_tr
        inv_det = inv_tr / (h11 * h22 - h12 * h12)
        a1 = (h22 - h12) * inv_det  # H^-1 1
        a2 = (h11 - h12) * inv_det
        schur = sel(a1 + a2, 0.0).sum(axis=1)
        rhs = sel(a1 * g1 + a2 * g2, 0.0).sum(axis=1)
        nu_new = np.where(active, -rhs / np.where(active, schur, 1.0), 0.0)
        p1 = g1 + nu_new[:, None]
        p2 = g2 + nu_new[:, None]
        s1 = sel((h12 * p2 - h22 * p1) * inv_det, 0.0)
        s2 = sel((h12 * p1 - h11 * p2) * inv_det, 0.0)
        decrement = -(g1 * s1 + g2 * s2).sum(axis=1)
        stuck = ~np.isfinite(decrement)
        if np.any(stuck):
            # A start outside the domain (a served set that does not fit): it stays put.
            s1 = np.where(stuck[:, None], 0.0, s1)
            s2 = np.where(stuck[:, None], 0.0, s2)
            decrement = np.where(stuck, 0.0, decrement)
        f0 = sel(c, 0.0).sum(axis=1)
        newly = ((decrement <= 2.0 * _NEWTON_TOL * np.abs(f0)) | ~np.isfinite(f0)) & ~done
        if np.any(newly):
            xu_p, xd_p = xu + s1, xd + s2
            f_pol, dom = cell_cost(model.evaluate(xu_p, xd_p, False)[0], xu_p, xd_p)
            ok_pol = (newly & dom & (f_pol <= f0 + 1e-14 * np.abs(f0)))[:, None]
            xu = np.where(ok_pol, xu_p, xu)
            xd = np.where(ok_pol, xd_p, xd)
            nu = np.where(newly, nu_new, nu)
            done |= newly
        if np.all(done):
            break
        # The full step is evaluated with derivatives: when it is accepted (nearly always)
        # that evaluation is the next iteration's.
        t = np.where(done, 0.0, 1.0)
        near = decrement <= 1e-10 * np.abs(f0)
        xu_t, xd_t = xu + t[:, None] * s1, xd + t[:, None] * s2
        ev_t = model.evaluate(xu_t, xd_t, True)
        c_t = ev_t[0]
        for _ in range(60):
            f_try, dom = cell_cost(c_t, xu_t, xd_t)
            armijo = f_try <= f0 - _ARMIJO * t * decrement
            rounding = near & (f_try <= f0 + 1e-13 * np.abs(f0))
            ok = (dom & np.isfinite(f_try) & (armijo | rounding)) | (t == 0)
            if np.all(ok):
                break
            t = np.where(ok, t, 0.5 * t)
            xu_t, xd_t = xu + t[:, None] * s1, xd + t[:, None] * s2
            c_t = model.evaluate(xu_t, xd_t, False)[0]
            ev_t = None
        stalled = ~ok | (t == 0)
        nu = np.where(stalled & ~done, nu_new, nu)
        done |= stalled
        t = np.where(ok, t, 0.0)[:, None]
        xu = xu + t * s1
        xd = xd + t * s2
        ev = ev_t if ev_t is not None else model.evaluate(xu, xd, True)
    else:
        nu = np.where(done, nu, nu_new)
    return np.stack([xu, xd], axis=-1), nu[:, None], it
