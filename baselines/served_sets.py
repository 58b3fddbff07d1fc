"""The served-set choice of the joint optimum: requirements and start points of a served
set, its convex solve, exhaustive enumeration (the small-K reference), the bounds on giving
loops up, and the best-first branch and bound that proves the choice optimal."""

from __future__ import annotations

import heapq
from dataclasses import fields, replace

import numpy as np

from baselines.joint_dual import _maximize_dual
from baselines.joint_newton import (
    _BandwidthModel,
    _constraint_matrix,
    _evaluate,
    _gamma,
    _newton,
)
from baselines.joint_problem import JointProblem, JointSolution, _penalty_task_bits, _repeat_cells
from baselines.p3 import solve_p3
from baselines.requirement import (
    _Requirement,
    _requirement,
    _shared_cpu_requirement,
    _strictly_above,
)

# --------------------------------------------------------------------------------------
# The solver.
# --------------------------------------------------------------------------------------
MAX_SUBSETS = 1024
"""Branch and bound explores at most this many served sets per cell (see solve_joint). Was
256, which left `default` at K = 64, 200 kHz uncertified (gap 4e-4 of the objective;
proven with 1024 at +15% time); only cells not proven by then take longer."""
BB_BATCH = 32
"""Served sets that branch and bound solves together in one batched Newton call."""


def _split_point(prob: JointProblem, served: np.ndarray, w: np.ndarray, y: np.ndarray | None):
    """x for per-loop total bandwidths ``w`` (Hz), split optimally by (P3)."""
    b = prob.bandwidth_hz[:, None]
    sol = solve_p3(prob.c_ul_hz, prob.c_dl_hz, prob.rho, np.where(served, np.maximum(w, 1e-300), b))
    parts = [
        np.where(served, sol.bandwidth_ul_hz / b, 0.0),
        np.where(served, sol.bandwidth_dl_hz / b, 0.0),
    ]
    if prob.cpu_shared:
        parts.append(np.where(served, y, 0.0))
    return np.stack(parts, axis=-1)


def _required_bandwidth(prob: JointProblem, y: np.ndarray | None) -> _Requirement:
    """Bandwidth (and its split) each loop needs to beat its penalty, or to be stable
    without one, at CPU shares ``y`` (shared CPU) or its own CPU."""
    if prob.cpu_shared:
        gam = _gamma(prob, y)[0]
    else:  # (the same, without _gamma's derivatives)
        gam = prob.alpha_cycles_per_bit / (prob.rho * prob.cpu_hz)
    d_req = _strictly_above(_penalty_task_bits(prob))
    return _requirement(
        prob.c_ul_hz,
        prob.c_dl_hz,
        prob.rho,
        gam,
        prob.cycle_s,
        d_req,
        w_cap=prob.bandwidth_hz[:, None],
    )


def all_subsets(k: int) -> np.ndarray:
    """Every subset of ``k`` loops as a ``(2^k, k)`` boolean array (row ``i``: the bits of
    ``i``, loop ``j`` served iff bit ``j`` is set)."""
    return ((np.arange(2**k)[:, None] >> np.arange(k)) & 1).astype(bool)


def greedy_served(requirement_hz: np.ndarray, capacity_hz: np.ndarray | float) -> np.ndarray:
    """Serve loops by ascending requirement while their sum stays below ``capacity_hz``
    (per cell, ``(N,)`` or scalar): the most loops that fit. ``inf``: never served."""
    req = requirement_hz
    order = np.argsort(req, axis=1, kind="stable")
    sorted_req = np.take_along_axis(req, order, axis=1)
    fits = np.cumsum(sorted_req, axis=1) < np.reshape(capacity_hz, (-1, 1))
    served = np.zeros(req.shape, dtype=bool)
    np.put_along_axis(served, order, fits, axis=1)
    return served


def _greedy_served(w_req: np.ndarray, bandwidth: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Serve the allowed loops by ascending required bandwidth while they fit."""
    return greedy_served(np.where(allowed, w_req, np.inf), bandwidth * (1.0 - 1e-9))


def _cpu_share(prob: JointProblem, served: np.ndarray) -> np.ndarray | None:
    if not prob.cpu_shared:
        return None
    return np.where(served, 1.0 / np.maximum(served.sum(axis=1, keepdims=True), 1), 0.0)


def _shared_start(prob: JointProblem, served: np.ndarray) -> tuple[np.ndarray, _Requirement]:
    """Shared CPU: CPU shares (summing to 1) where the served set fits and the requirements
    at them. The equal split where it fits (the common case, cheapest); else the split that
    needs the least total bandwidth: a set may fit only with unequal shares (issue 11).
    Cells where no split fits keep the equal split."""
    y = _cpu_share(prob, served)
    req = _required_bandwidth(prob, y)
    w_eq = np.where(served & np.isfinite(req.w), req.w, np.inf).sum(axis=1, where=served)
    redo = np.flatnonzero(~(w_eq < prob.bandwidth_hz * (1.0 - 1e-9)) & served.any(axis=1))
    if not redo.size:
        return y, req
    sub, sv = _repeat_cells(prob, redo), served[redo]
    gam = sub.alpha_cycles_per_bit / (sub.rho * sub.cpu_hz[:, None])
    target = sub.cycle_s / _strictly_above(_penalty_task_bits(sub))
    bu, bd, y_r = _shared_cpu_requirement(sub.c_ul_hz, sub.c_dl_hz, sub.rho, gam, target, sv)
    ok = ~np.isnan(y_r).any(axis=1)
    rows = redo[ok]
    if not rows.size:
        return y, req
    w, req_bu, req_bd = req.w.copy(), req.bu.copy(), req.bd.copy()
    # The rest of the pool in proportion: more CPU only eases each loop's constraint.
    y = y.copy()
    y[rows] = y_r[ok] / y_r[ok].sum(axis=1, keepdims=True)
    req_bu[rows], req_bd[rows] = bu[ok], bd[ok]
    w[rows] = bu[ok] + bd[ok]
    return y, _Requirement(w, req_bu, req_bd)


def _solve_served(
    prob: JointProblem,
    served: np.ndarray,
    req: _Requirement | None = None,
    *,
    return_eval: bool = False,
) -> tuple:
    """Convex solve for given served sets from :func:`_start_point` (``req``: requirements
    at the served set's CPU shares, computed here unless given; ``return_eval``: also the
    per-loop ``(cost, D)`` at the optimum, see :func:`_newton`)."""
    return _newton(prob, _start_point(prob, served, req), served, return_eval=return_eval)


def _start_point(
    prob: JointProblem, served: np.ndarray, req: _Requirement | None = None
) -> np.ndarray:
    """Each served loop's requirement plus an equal part of the spare bandwidth, split in
    the requirement's UL/DL ratio: strictly inside every served loop's domain (where the
    set fits), since D grows with both bandwidths. Shared CPU: at the CPU shares of
    :func:`_shared_start` (equal where the set fits so; ``req`` is then ignored)."""
    if prob.cpu_shared:
        y, req = _shared_start(prob, served)
    else:
        y = None
        if req is None:
            req = _required_bandwidth(prob, y)
    b = prob.bandwidth_hz[:, None]
    n_served = np.maximum(served.sum(axis=1, keepdims=True), 1)
    finite = np.isfinite(req.w)
    w_req = np.where(served & finite, req.w, 0.0)
    total = w_req.sum(axis=1, keepdims=True)
    fit = total < b
    spare = np.where(fit, (b - total) / n_served, 0.0)
    # A set that does not fit (explored by the served-set search): shrink the requirements
    # to fit. That start is outside the domain, the Newton method stops there, and the set
    # is valued as what it is, a feasible allocation with some loops at their penalty.
    shrink = np.where(fit, 1.0, b / np.maximum(total, 1e-300))
    with np.errstate(invalid="ignore", divide="ignore"):
        phi = req.bu / req.w
    has_req = req.w > 0
    if not has_req.all():
        with np.errstate(invalid="ignore", divide="ignore"):
            # No requirement (dynamic mode without a cap): the linear-rate split of solve_p3.
            lu = np.log1p(2.0 * prob.c_ul_hz / spare)
            ld = np.log1p(2.0 * prob.c_dl_hz / spare)
            ratio = np.sqrt(ld / (prob.rho * lu))
        phi = np.where(has_req, phi, np.where(np.isfinite(ratio), ratio / (1.0 + ratio), 0.5))
    if finite.all():
        # Every requirement finite (the common case): the same point, fewer passes.
        bu = req.bu * shrink + phi * spare
        bd = req.bd * shrink + (1.0 - phi) * spare
    else:
        tiny = np.where(finite, 0.0, 1e-300)
        bu = np.where(finite, req.bu, 0.0) * shrink + phi * spare + tiny
        bd = np.where(finite, req.bd, 0.0) * shrink + (1.0 - phi) * spare + tiny
    parts = [np.where(served, bu / b, 0.0), np.where(served, bd / b, 0.0)]
    if prob.cpu_shared:
        parts.append(np.where(served, y, 0.0))
    return np.stack(parts, axis=-1)


def _solve_from_hint(
    prob: JointProblem, served: np.ndarray, hint: np.ndarray, req: _Requirement | None
) -> tuple:
    """:func:`_solve_served` (with ``return_eval``) from per-loop points ``hint``, the dual's
    minimizers at its best price, where the dual's own served set is at or next to its KKT
    point: the served loops' hints, scaled up to use the whole cell (and CPU) where they
    use less; where they use more, moved towards the requirement points ``req`` (per-loop
    CPU; hints below their requirement taken at it) to use it exactly, which stays in the
    domain (convex, D being concave), else scaled down. A set whose start leaves a served
    loop outside its domain (there Newton stays put, with a cost that is not finite) is
    solved again from :func:`_start_point`."""
    x = np.where(served[..., None], hint, 0.0)
    w = x[..., 0] + x[..., 1]
    total = w.sum(axis=1)
    if req is not None:
        b = prob.bandwidth_hz[:, None]
        r = np.stack([np.where(served, req.bu / b, 0.0), np.where(served, req.bd / b, 0.0)], -1)
        w_r = r[..., 0] + r[..., 1]
        x = np.where((w < w_r)[..., None], r, x)
        w = x[..., 0] + x[..., 1]
        total, total_r = w.sum(axis=1), w_r.sum(axis=1)
        over = (total > 1.0) & (total_r < 1.0)
        theta = np.where(over, (1.0 - total_r) / np.where(over, total - total_r, 1.0), 1.0)
        x = r + theta[:, None, None] * (x - r)
        total = np.where(over, 1.0, total)
    x[..., :2] *= 1.0 / np.maximum(total, 1e-300)[:, None, None]
    if prob.cpu_shared:
        x[..., 2] *= 1.0 / np.maximum(x[..., 2].sum(axis=1), 1e-300)[:, None]
    # One model step: the start is near the optimum already (measured: as few iterations).
    x, nu, it, (c, d) = _newton(prob, x, served, return_eval=True, model_steps=1)
    bad = np.flatnonzero(~np.all(~served | np.isfinite(c), axis=1))
    if bad.size:
        sub = _repeat_cells(prob, bad)
        xb, nub, itb, (cb, db) = _solve_served(
            sub, served[bad], None if req is None else req[bad], return_eval=True
        )
        x[bad], nu[bad], c[bad], d[bad] = xb, nub, cb, db
        it += itb
    return x, nu, it, (c, d)


def _cost_and_bits(prob: JointProblem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-loop cost and task bits at x (the closed-form path for per-loop CPU)."""
    if prob.cpu_shared:
        return _evaluate(prob, x, derivatives=False)
    return _BandwidthModel.of(prob).evaluate(x[..., 0], x[..., 1], False)


def _objective(
    prob: JointProblem, x: np.ndarray, served: np.ndarray, cd: tuple | None = None
) -> tuple[np.ndarray, ...]:
    """Per-loop capped cost and task bits at x (``cd``: :func:`_cost_and_bits` at x, if
    known)."""
    c, d = _cost_and_bits(prob, x) if cd is None else cd
    if np.all(np.isfinite(prob.penalty)):
        cost = np.where(served, np.minimum(c, prob.penalty), prob.penalty)
    else:
        # Without a cap the objective is over the served loops (the most that fit).
        cost = np.where(served, c, 0.0)
    return cost, np.where(served, d, 0.0)


def enumerate_served_sets(prob: JointProblem) -> JointSolution:
    """The reference of :func:`solve_joint` for small K: every served set of the loops that
    can beat their penalty (2^K convex problems in one batched solve), the best kept. It
    shares the convex solver but none of the dual bounds or the search."""
    with np.errstate(all="ignore"):
        req = _required_bandwidth(prob, np.ones(prob.shape) if prob.cpu_shared else None)
        allowed = (req.w < prob.bandwidth_hz[:, None]) & (prob.penalty > 0)
        x, nu, served, it = _enumerate_served(prob, allowed, None if prob.cpu_shared else req)
        return _solution(prob, x, nu, served, np.zeros(prob.shape[0]), it)


def _enumerate_served(
    prob: JointProblem, allowed: np.ndarray, req: _Requirement | None
) -> tuple[np.ndarray, ...]:
    """Exact served set by exhaustion over the subsets of the allowed loops (``req``: the
    requirements, when they do not depend on the served set, i.e. per-loop CPU)."""
    n, k = prob.shape
    subsets = all_subsets(k)  # (S, K)
    cells = np.repeat(np.arange(n), len(subsets))
    served = np.tile(subsets, (n, 1)) & allowed[cells]
    big = _repeat_cells(prob, cells)
    x, nu, it = _solve_served(big, served, None if req is None else req[cells])
    cost, _ = _objective(big, x, served)
    val = cost.sum(axis=1).reshape(n, len(subsets))
    pick = np.arange(n) * len(subsets) + np.argmin(val, axis=1)
    return x[pick], nu[pick], served[pick], it


def _drop_bounds(
    prob: JointProblem,
    x: np.ndarray,
    nu: np.ndarray,
    served: np.ndarray,
    c: np.ndarray | None = None,
) -> np.ndarray:
    """``d`` with: where the root serves every allowed loop (``served``), any solution that
    gives up the set ``Z`` of them costs at least ``best + sum_{j in Z} d_j`` (tangent bound).

    Each cost is convex in its resources, so ``c_k(r_k) >= c_k(r*_k) - nu^T (r_k - r*_k)``
    at the root optimum ``r*``, whose gradients are ``-nu`` (KKT). Giving up ``Z`` frees
    ``sum_{j in Z} r*_j``, so the others cost at least their root cost minus ``nu^T`` that:
    ``d_j = P_j - c*_j - nu^T r*_j`` (may be negative; ``inf`` for unserved loops). Other
    cells get their bounds from the dual (:func:`_dual_drop_bounds`). ``c``: the per-loop
    cost at x, if known.
    """
    if c is None:
        c, _ = _cost_and_bits(prob, x)
    e = _constraint_matrix(x.shape[-1])
    priced = np.where(served, c, 0.0) + np.einsum("nkp,mp,nm->nk", x, e, np.maximum(nu, 0.0))
    return np.where(served, prob.penalty - priced, np.inf)


def _dual_drop_bounds(
    prob: JointProblem,
    allowed: np.ndarray,
    req: _Requirement,
    nu: np.ndarray,
    *,
    return_x: bool = False,
    warm: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, ...]:
    """``(base, d)`` with: any solution that gives up the set ``Z`` of allowed loops costs at
    least ``base + sum_{j in Z} d_j``, from the dual at its best price: a solution that gives
    up ``Z`` costs at least ``d(lam) + sum_{j served at lam, in Z}
    (P_j - psi_j) + sum_{j not served at lam, not in Z} (psi_j - P_j)``, which is
    ``base + sum_{j in Z} d_j`` with ``d_j = P_j - psi_j`` and ``base = d(lam) +
    sum_{not served} (psi_j - P_j)`` (every term is a per-loop minimum of the Lagrangian
    restricted to that loop's choice, so the bound holds at any price). ``return_x``: also
    the per-loop minimizers at that price (starts for the sets' solves, see
    :func:`_solve_from_hint`). ``warm``: see :func:`_maximize_dual`."""
    b = prob.bandwidth_hz[:, None]
    parts = [np.where(allowed, req.bu / b, 0.0), np.where(allowed, req.bd / b, 0.0)]
    if prob.cpu_shared:
        parts.append(np.ones(prob.shape))
    req_x = np.stack(parts, axis=-1)
    lam0 = np.maximum(nu, 1e-12 * np.abs(nu).max(initial=1.0))
    dual = _maximize_dual(prob, allowed, req_x, lam0, warm)
    psi = np.where(allowed, dual.psi, np.inf)
    out = allowed & (psi >= prob.penalty)
    base = dual.value + np.where(out, psi - prob.penalty, 0.0).sum(axis=1)
    d = np.where(allowed, prob.penalty - psi, np.inf)
    if return_x:
        return base, d, np.where(allowed[..., None], dual.x, 0.0)
    return base, d


def _branch_and_bound(
    prob: JointProblem,
    allowed: np.ndarray,
    base: np.ndarray,
    d: np.ndarray,
    x: np.ndarray,
    nu: np.ndarray,
    served: np.ndarray,
    best: np.ndarray,
    it: int,
    req: _Requirement | None = None,
    hint: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """Best-first search over the set ``Z`` of given-up loops, per open cell.

    With the bound ``base + sum_{j in Z} d_j`` (:func:`_dual_drop_bounds`, or the tangent
    bound of :func:`_drop_bounds` with ``base`` the root's cost; ``d`` may be negative),
    write ``Z = T xor F`` with ``F = {d < 0}``: the bound is ``base + sum_F d + sum_T |d|``,
    and sets ``T`` are generated in increasing order of ``sum_T |d|`` (the classic successor
    rule on sorted weights). Each set is solved exactly (convex) until the next bound
    reaches the incumbent, which proves optimality, or ``MAX_SUBSETS`` sets have been tried,
    in which case ``best - next bound`` is the proven gap. ``hint``: per-loop start points
    of the sets' solves (:func:`_solve_from_hint`), else :func:`_start_point`.
    """
    n = prob.shape[0]
    gap = np.zeros(n)
    for cell in range(n):
        dc = d[cell]
        finite = np.isfinite(dc)
        flip = finite & (dc < 0)
        w_all = np.where(finite, np.abs(dc), np.inf)
        order = np.argsort(w_all)
        w = w_all[order]
        m = int(finite.sum())
        if m == 0:
            continue
        root_bound = base[cell] + dc[flip].sum()
        sub = _repeat_cells(prob, np.array([cell]))
        sub_req = None if req is None else req[np.array([cell])]
        b_cell = float(prob.bandwidth_hz[cell]) * (1.0 + 1e-9)
        solved = served[cell].tobytes()  # the incumbent's set (the root's, if any)
        # Heap of (bound, last index in `order`, indices of T).
        heap: list[tuple[float, int, tuple[int, ...]]] = [(root_bound, -1, ())]
        tried = popped = 0
        next_bound = np.inf
        batch_size = 2
        while heap and not np.isfinite(next_bound):
            # Pop up to batch_size sets below the incumbent and solve them in one batched
            # call; the proof is unchanged (the heap's least bound vs the incumbent). The
            # batch grows from 4 to BB_BATCH: most cells are settled by their first few sets
            # (measured: a first batch of 4 is 1.35x faster than 8 at K = 1024, even at 16).
            batch: list[np.ndarray] = []
            batch_size = min(2 * batch_size, BB_BATCH)
            while heap and len(batch) < batch_size:
                bound, last, chosen = heap[0]
                if (
                    bound >= best[cell] - 1e-12 * abs(best[cell])
                    or tried >= MAX_SUBSETS
                    or popped >= 64 * MAX_SUBSETS
                ):
                    next_bound = bound
                    break
                heapq.heappop(heap)
                if last + 1 < m:
                    heapq.heappush(heap, (bound + w[last + 1], last + 1, (*chosen, last + 1)))
                    if last >= 0:
                        swapped = (*chosen[:-1], last + 1)
                        heapq.heappush(heap, (bound - w[last] + w[last + 1], last + 1, swapped))
                dropped = flip.copy()
                dropped[order[list(chosen)]] ^= True
                cand = allowed[cell] & ~dropped
                if cand.tobytes() == solved or not cand.any():
                    continue
                # An optimum serves only loops that beat their penalty, so its served set
                # fits: a set whose requirements exceed the cell needs no solve.
                popped += 1
                if sub_req is not None and sub_req.w[0][cand].sum() >= b_cell:
                    continue
                tried += 1
                batch.append(cand)
            if not batch:
                continue
            cands = np.array(batch)
            rows = np.zeros(len(batch), dtype=int)
            big = _repeat_cells(sub, rows)
            big_req = None if sub_req is None else sub_req[rows]
            if hint is None:
                xc, nuc, itc, cd = _solve_served(big, cands, big_req, return_eval=True)
            else:
                xc, nuc, itc, cd = _solve_from_hint(big, cands, hint[rows + cell], big_req)
            it += itc
            cost, _ = _objective(big, xc, cands, cd)
            val = np.where(np.all(np.isfinite(cost), axis=1), cost.sum(axis=1), np.inf)
            i = int(np.argmin(val))
            if val[i] < best[cell]:
                best[cell] = val[i]
                x[cell], nu[cell], served[cell] = xc[i], nuc[i], cands[i]
        # A bound within rounding of the incumbent proves it (the stopping rule above).
        if next_bound < best[cell] - 1e-12 * abs(best[cell]):
            gap[cell] = best[cell] - next_bound
    return x, nu, served, gap, it


def _solution(
    prob: JointProblem,
    x: np.ndarray,
    nu: np.ndarray,
    served: np.ndarray,
    gap,
    it: int,
    cd: tuple | None = None,
) -> JointSolution:
    """The :class:`JointSolution` of normalized ``x``. A cell that serves no loop (a starved
    cell: no loop can beat its penalty with the whole cell) costs its penalties whatever it
    does, so every allocation is optimal there; it gets the equal share of bandwidth (and
    CPU), each share split by (P3), which is what the env can realize. ``cd``: the
    per-loop ``(cost, D)`` at x, if known."""
    n, k = prob.shape
    starved = ~np.any(served, axis=1)
    if np.any(starved):
        x = x.copy()
        eq = np.full((int(starved.sum()), k), 1.0 / k)
        sub = _repeat_cells(prob, np.flatnonzero(starved))
        every = np.ones(eq.shape, dtype=bool)
        x[starved] = _split_point(sub, every, eq * sub.bandwidth_hz[:, None], eq)
        nu = np.where(starved[:, None], 0.0, nu)
        cd = None
    cost, d = _objective(prob, x, served, cd)
    obj = cost.sum(axis=1)
    b = prob.bandwidth_hz[:, None]
    if prob.cpu_shared:
        cpu = np.where(served | starved[:, None], x[..., 2], 0.0) * prob.cpu_hz[:, None]
        price_cpu = nu[:, 1] / prob.cpu_hz
    else:
        cpu = prob.cpu_hz.copy()
        price_cpu = np.zeros(n)
    sol = JointSolution(
        bandwidth_ul_hz=x[..., 0] * b,
        bandwidth_dl_hz=x[..., 1] * b,
        cpu_hz=cpu,
        task_bits=d,
        cost=cost,
        served=served,
        objective=obj,
        price_bandwidth_per_hz=nu[:, 0] / prob.bandwidth_hz,
        price_cpu_per_hz=price_cpu,
        optimality_gap=np.asarray(gap, dtype=float),
        newton_iterations=it,
    )
    if not prob._batched:
        sol = replace(
            sol,
            **{
                f.name: getattr(sol, f.name)[0]
                for f in fields(sol)
                if isinstance(getattr(sol, f.name), np.ndarray)
            },
        )
    return sol
