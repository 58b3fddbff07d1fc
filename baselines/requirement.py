"""The bandwidth a loop needs: least total bandwidth whose optimal UL/DL split carries a
task-bit target, and the task bits at which a loop's cost equals its penalty.

Used by the joint optimum (requirements, start points, the served-set choice) and by the
agents' requirement map (:mod:`agents.structured`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from baselines.p3 import solve_p3

__all__ = ["bandwidth_for_task_bits", "penalty_task_bits"]

_LN2 = float(np.log(2.0))


# --------------------------------------------------------------------------------------
# Bandwidth needed for a task-bit target.
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Requirement:
    """Least total bandwidth ``w`` (Hz) reaching a task-bit target, and its optimal split
    ``(bu, bd)``; ``inf`` where no bandwidth suffices, 0 where none is needed."""

    w: np.ndarray
    bu: np.ndarray
    bd: np.ndarray

    def __getitem__(self, idx) -> _Requirement:
        return _Requirement(self.w[idx], self.bu[idx], self.bd[idx])


def _inverse_rate_log_derivatives(b: np.ndarray, c: np.ndarray, weight_ln2: np.ndarray | float):
    """``f = weight/R(B)``, ``f'`` and ``B f''/f'`` (the log-log slope of ``-f'``), given
    ``weight_ln2 = weight ln 2``."""
    lg = np.log1p(c / b)
    q = c / (b + c)
    rr = b * lg  # R ln 2
    r1 = lg - q  # R' ln 2
    inv = 1.0 / rr
    f = weight_ln2 * inv
    f1 = -f * r1 * inv
    # B f''/f' = -B (2 R'^2 - R R'')/(R R') with R'' ln 2 = -q^2 / B.
    slope = -(2.0 * r1 * r1 + lg * q * q) / (lg * r1)
    return f, f1, slope


def _requirement_newton(
    c_u: np.ndarray, c_d: np.ndarray, rho: np.ndarray, target: np.ndarray, *, max_iter: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(B_u, B_d, converged)`` minimizing ``B_u + B_d`` s.t. ``u(B_u) + v(B_d) = target``.

    The KKT system of this convex problem is equal marginals and the target met:
    ``log(u'/v') = 0``, ``log(u + v) = log(target)``. Newton in ``(log B_u, log B_d)``, where
    both equations are close to linear across scales (steps capped at a factor e^2), from
    the optimum for rates linear in bandwidth at fixed spectral efficiencies
    (``B_u ~ sqrt(a)(sqrt(a) + sqrt(b))/target`` with ``a = ln2/(rho L_u)``, ``b = ln2/L_d``),
    the efficiencies ``L`` refined by two fixed-point passes. Inputs of one shape.
    """
    shape = np.shape(target)
    c_u, c_d, rho, target = (np.ravel(a) for a in (c_u, c_d, rho, target))
    wu = 1.0 / rho
    wu_ln2 = _LN2 * wu
    lu = np.full(c_u.shape, 10.0)
    ld = lu
    for _ in range(2):
        a = np.sqrt(wu / lu)
        b = np.sqrt(1.0 / ld)
        scale = _LN2 * (a + b) / target
        bu, bd = a * scale, b * scale
        lu, ld = np.log1p(c_u / bu), np.log1p(c_d / bd)
    log_target = np.log(target)
    out_u, out_d = bu, bd
    converged = np.zeros(bu.shape, dtype=bool)
    # Iterate on the unconverged instances only (gathered when some converge).
    idx = np.arange(bu.size)
    s, t = np.log(bu), np.log(bd)
    for _ in range(max_iter):
        u, u1, su = _inverse_rate_log_derivatives(bu, c_u, wu_ln2)
        v, v1, sd = _inverse_rate_log_derivatives(bd, c_d, _LN2)
        g = u + v
        e1 = np.log(u1 / v1)
        e2 = np.log(g) - log_target
        # Jacobian in (s, t) = (log B_u, log B_d): [[su, -sd], [B_u u'/g, B_d v'/g]].
        a21 = bu * u1 / g
        a22 = bd * v1 / g
        det = su * a22 + sd * a21
        ds = -(a22 * e1 + sd * e2) / det
        dt = -(su * e2 - a21 * e1) / det
        m = np.maximum(np.abs(ds), np.abs(dt))
        if m.max() <= 2.0:  # no step capped (the cap below is then 1)
            s = s + ds
            t = t + dt
        else:
            cap = np.minimum(1.0, 2.0 / np.maximum(m, 1e-300))
            s = s + cap * ds
            t = t + cap * dt
        bu, bd = np.exp(s), np.exp(t)
        # Quadratic convergence: a step of 1e-7 leaves an error of order 1e-15 (measured:
        # the next step is at most ~1e-15 there), i.e. rounding. (s + t is finite iff both
        # are, log-bandwidths being far from overflow.)
        conv = (m <= 1e-7) & np.isfinite(s + t)
        if conv.all() and idx.size == converged.size:
            # All at once (nothing gathered yet): the common case.
            out_u, out_d = bu, bd
            converged[:] = True
            break
        if np.any(conv):
            out_u[idx[conv]], out_d[idx[conv]] = bu[conv], bd[conv]
            converged[idx[conv]] = True
            keep = ~conv
            if not np.any(keep):
                break
            idx, s, t, bu, bd = idx[keep], s[keep], t[keep], bu[keep], bd[keep]
            c_u, c_d, wu_ln2, log_target = c_u[keep], c_d[keep], wu_ln2[keep], log_target[keep]
    return out_u.reshape(shape), out_d.reshape(shape), converged.reshape(shape)


def _requirement(
    c_u: np.ndarray,
    c_d: np.ndarray,
    rho: np.ndarray,
    gamma_s_per_bit: np.ndarray,
    cycle_s: np.ndarray,
    task_bits: np.ndarray,
    *,
    max_iter: int = 40,
    w_cap: np.ndarray | None = None,
) -> _Requirement:
    """:func:`bandwidth_for_task_bits` with the optimal split (same broadcast shape).

    ``w_cap`` (broadcastable): where the fast method does not converge, a requirement
    above the cap is reported as ``inf`` without computing it (the joint solver only needs
    to know that the loop does not fit in the cell)."""
    c_u, c_d, rho, gam, t, d = np.broadcast_arrays(
        *(np.asarray(a, dtype=float) for a in (c_u, c_d, rho, gamma_s_per_bit, cycle_s, task_bits))
    )
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        target = t / np.maximum(d, 0.0) - gam
    limit = _LN2 * (1.0 / (rho * c_u) + 1.0 / c_d)
    none_needed = ~(d > 0)
    possible = (target > limit * (1.0 + 1e-12)) & ~none_needed
    w = np.where(none_needed, 0.0, np.inf)
    bu, bd = w.copy(), w.copy()
    every = possible.size > 0 and bool(possible.all())
    if every or np.any(possible):
        # (Every instance possible, the common case: no gather and scatter.)
        args = [a.ravel() if every else a[possible] for a in (c_u, c_d, rho, target)]
        with np.errstate(all="ignore"):
            bu_p, bd_p, ok = _requirement_newton(*args, max_iter=max_iter)
        if not np.all(ok):
            bad = np.flatnonzero(~ok)
            redo = [a[bad] for a in args]
            if w_cap is not None:
                cap = np.broadcast_to(w_cap, c_u.shape)[possible][bad]
                over = solve_p3(*redo[:3], cap).objective_s_per_bit >= redo[3]
                bu_p[bad[over]] = bd_p[bad[over]] = np.inf
                bad, redo = bad[~over], [a[~over] for a in redo]
            if bad.size:
                # Safeguarded fallback: bracketing Newton on W over exact (P3) splits.
                w_r = _bandwidth_nested(*redo)
                sol = solve_p3(redo[0], redo[1], redo[2], w_r)
                bu_p[bad], bd_p[bad] = sol.bandwidth_ul_hz, sol.bandwidth_dl_hz
        if every:
            bu, bd = bu_p.reshape(w.shape), bd_p.reshape(w.shape)
            w = bu + bd
        else:
            bu[possible], bd[possible] = bu_p, bd_p
            w[possible] = bu_p + bd_p
    return _Requirement(w, bu, bd)


def bandwidth_for_task_bits(
    c_ul_hz: np.ndarray,
    c_dl_hz: np.ndarray,
    rho: np.ndarray,
    gamma_s_per_bit: np.ndarray,
    cycle_s: np.ndarray,
    task_bits: np.ndarray,
    *,
    max_iter: int = 40,
) -> np.ndarray:
    """Smallest total bandwidth ``W`` whose optimal split gives ``D*(W) >= task_bits``.

    With ``u = 1/(rho R_u)``, ``v = 1/R_d`` (eq. (4)) and the closed-form times (Theorem 1),
    ``D*(W) >= D`` iff ``min_{B_u + B_d = W} u + v <= T/D - gamma``, so ``W`` solves the
    convex problem ``min B_u + B_d`` s.t. ``u(B_u) + v(B_d) <= T/D - gamma``; see
    :func:`_requirement_newton`. ``inf`` where the target is at or below the limit
    ``ln 2 (1/(rho c_u) + 1/c_d)`` of infinite bandwidth; 0 where ``task_bits <= 0``.
    """
    return _requirement(
        c_ul_hz, c_dl_hz, rho, gamma_s_per_bit, cycle_s, task_bits, max_iter=max_iter
    ).w


def _bandwidth_nested(
    c_u: np.ndarray, c_d: np.ndarray, rho: np.ndarray, target: np.ndarray, max_iter: int = 200
) -> np.ndarray:
    """Reference for :func:`_requirement_newton`: solve ``F*(W) = target`` for the (P3)
    value ``F*`` (convex, decreasing in ``W``) by safeguarded Newton on ``log F*`` in
    ``log W``, each step an exact (P3) solve. Slower, but globally convergent."""
    log_target = np.log(target)
    # Bracket in s = log W: F*(W) decreases from inf to the limit.
    s = np.log(np.maximum(c_u, c_d))
    lo = np.full(s.shape, -np.inf)
    hi = np.full(s.shape, np.inf)
    x0 = None
    for _ in range(max_iter):
        w = np.exp(s)
        sol = solve_p3(c_u, c_d, rho, w, x0=x0)
        x0 = sol.bandwidth_ul_hz / w
        psi = np.log(sol.objective_s_per_bit) - log_target
        lo = np.where(psi > 0, s, lo)
        hi = np.where(psi < 0, s, hi)
        dpsi = w * sol.marginal_s_per_bit_per_hz / sol.objective_s_per_bit
        # Newton in log W, at most a factor e^4 per step (keeps W finite while bracketing).
        s_new = s - np.clip(psi / dpsi, -4.0, 4.0)
        bracketed = np.isfinite(lo) & np.isfinite(hi)
        bisect = 0.5 * (lo + hi)
        outside = ~((s_new > lo) & (s_new < hi)) | ~np.isfinite(s_new)
        s_new = np.where(
            outside, np.where(bracketed, bisect, np.where(np.isfinite(lo), s + 2.0, s - 2.0)), s_new
        )
        done = np.abs(s_new - s) <= 1e-13 * np.maximum(1.0, np.abs(s))
        s = s_new
        if np.all(done):
            break
    return np.exp(s)


def penalty_task_bits(
    log2_det_a: np.ndarray,
    n_state: np.ndarray,
    lqr_scale: np.ndarray,
    penalty: np.ndarray,
    *,
    strict: bool = False,
) -> np.ndarray:
    """Stationary mode: the task bits at which a loop's excess cost ``s / (2^(2 (D - a)/n)
    - 1)`` (eq. (9)) equals its penalty ``P``, ``a + n/(2 ln 2) log(1 + s/P)`` (``a``, the
    stability edge, for ``P = inf``). A loop beats its penalty iff ``D`` exceeds this, so
    :func:`bandwidth_for_task_bits` at it is the bandwidth the loop needs. ``strict``: nudged
    up by 1e-9 relative, strictly inside (the stable domain is open; the cap is tight)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.log1p(np.asarray(lqr_scale, dtype=float) / penalty)
    d = log2_det_a + np.asarray(n_state, dtype=float) / (2.0 * _LN2) * z
    return _strictly_above(d) if strict else d


def _strictly_above(d: np.ndarray) -> np.ndarray:
    return d + 1e-9 * np.maximum(1.0, np.abs(d))


# --------------------------------------------------------------------------------------
# Shared CPU: the least total bandwidth of a served set, over every split of the pool.
# --------------------------------------------------------------------------------------
def _shared_cpu_requirement(
    c_u: np.ndarray,
    c_d: np.ndarray,
    rho: np.ndarray,
    g: np.ndarray,
    target: np.ndarray,
    served: np.ndarray,
    *,
    outer_iter: int = 64,
    inner_iter: int = 30,
) -> tuple[np.ndarray, ...]:
    """``(bu, bd, y)`` (N, K) minimizing the served loops' total bandwidth ``sum B_u + B_d``
    s.t. ``u(B_u) + v(B_d) + g/y <= target`` per loop and ``sum y <= 1`` (CPU shares),
    i.e. the requirements at the best unequal CPU split; ``nan`` in cells where no split
    fits (``sum`` of the least shares, with infinite bandwidth, ``>= 1``).

    Separable and convex: at a CPU price ``mu`` each loop minimizes ``B_u + B_d + mu y``,
    whose KKT point has equal marginals ``u' = v'`` and, ``y = sqrt(g/(mu |u'|))``, the
    constraint ``u + v + sqrt(g mu |u'|) = target`` (solved by Newton in the log
    bandwidths as :func:`_requirement_newton`, warm-started); ``mu`` is bisected (in log)
    for ``sum y = 1``. The shares returned are those of the bracket's side with ``sum y <=
    1`` (so the constraints hold at them); the rest of the pool is left to the caller."""
    wu_ln2 = _LN2 / rho
    limit = _LN2 * (1.0 / (rho * c_u) + 1.0 / c_d)
    with np.errstate(divide="ignore", invalid="ignore"):
        y_min = np.where(served, g / (target - limit), 0.0)
    ok = served & (target > limit * (1.0 + 1e-12))
    fits = np.all(ok | ~served, axis=1) & (y_min.sum(axis=1) < 1.0)
    cell = served & fits[:, None]
    tgt = np.where(cell, target, 1.0)
    # Start: the requirement with the whole pool (finite where the loop can be served).
    req = _requirement(c_u, c_d, rho, np.where(cell, g, 0.0), 1.0, 1.0 / tgt)
    s = np.log(np.where(cell & np.isfinite(req.bu), req.bu, 1.0))
    t = np.log(np.where(cell & np.isfinite(req.bd), req.bd, 1.0))
    log_tgt = np.log(tgt)
    gg = np.where(cell, g, 0.0)

    def inner(log_mu: np.ndarray, s: np.ndarray, t: np.ndarray):
        mu = np.exp(log_mu)[:, None]
        for _ in range(inner_iter):
            bu, bd = np.exp(s), np.exp(t)
            u, u1, su = _inverse_rate_log_derivatives(bu, c_u, wu_ln2)
            v, v1, sd = _inverse_rate_log_derivatives(bd, c_d, _LN2)
            c = np.sqrt(gg * mu * -u1)
            gt = u + v + c
            e1 = np.log(u1 / v1)
            e2 = np.log(gt) - log_tgt
            a21 = (bu * u1 + 0.5 * c * su) / gt
            a22 = bd * v1 / gt
            det = su * a22 + sd * a21
            ds = -(a22 * e1 + sd * e2) / det
            dt = -(su * e2 - a21 * e1) / det
            m = np.where(cell, np.maximum(np.abs(ds), np.abs(dt)), 0.0)
            cap = np.minimum(1.0, 2.0 / np.maximum(m, 1e-300))
            s = np.where(cell, s + cap * ds, s)
            t = np.where(cell, t + cap * dt, t)
            if not m.max(initial=0.0) > 1e-10:
                break
        bu, bd = np.exp(s), np.exp(t)
        u1 = _inverse_rate_log_derivatives(bu, c_u, wu_ln2)[1]
        y = np.where(cell, np.sqrt(gg / (mu * -u1)), 0.0)
        return s, t, y

    with np.errstate(all="ignore"):
        # mu in Hz per unit share: bracket around the scale of the requirements.
        scale = np.log(np.maximum(np.where(cell, np.exp(s) + np.exp(t), 0.0).sum(axis=1), 1.0))
        lo, hi = scale - 40.0, scale + 40.0
        s_hi, t_hi, y_hi = inner(hi, s, t)
        for _ in range(outer_iter):
            mid = 0.5 * (lo + hi)
            s, t, y = inner(mid, s_hi, t_hi)
            over = y.sum(axis=1) > 1.0
            lo = np.where(over, mid, lo)
            hi = np.where(over, hi, mid)
            keep = ~over[:, None]
            s_hi, t_hi, y_hi = (
                np.where(keep, s, s_hi),
                np.where(keep, t, t_hi),
                np.where(keep, y, y_hi),
            )
            if np.all(hi - lo <= 1e-12 * np.maximum(1.0, np.abs(hi))):
                break
    nan = np.nan
    bu = np.where(served, np.where(fits[:, None], np.exp(s_hi), nan), 0.0)
    bd = np.where(served, np.where(fits[:, None], np.exp(t_hi), nan), 0.0)
    return bu, bd, np.where(served, np.where(fits[:, None], y_hi, nan), 0.0)
