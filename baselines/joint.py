"""The joint multi-loop optimum: all loops' UL/DL bandwidths (and shared CPU) at once.

Problem (docs/model.md section 2), for K loops sharing a cell, per cycle::

    minimize_{B_u,k, B_d,k, f_k >= 0}   sum_k  cost_k(D_k)
    subject to                          sum_k (B_u,k + B_d,k) <= B_max
                                        sum_k f_k <= f_max          (shared CPU only)

where ``D_k = T_k / G_k``, ``G_k = 1/(rho_k R_u,k) + 1/R_d,k + alpha_k/(rho_k f_k)`` is the
task information of loop ``k`` under the closed-form times (Theorem 1, eqs. (16)-(17)), and

* stationary mode: ``cost_k = min(e_k(D_k), P_k)`` with the paper's excess cost
  ``e_k(D) = s_k / (2^(2 (D - a_k)/n_k) - 1)`` (eq. (9) less its floor; ``inf`` for
  ``D <= a_k``) and a finite penalty ``P_k`` (the env's cap on an unstable or nearly unstable
  loop-cycle);
* dynamic mode: the myopic next-cycle excess of the entropy-power recursion,
  ``cost_k = n_k |det M_k|^(1/n_k) |det A_k|^(2/n_k) N_k 2^(-2 D_k / n_k)``
  (docs/model.md section 4), written ``exp(log_coef_k - beta_k D_k)``.

Convexity. ``D_k`` is jointly CONCAVE in ``(B_u,k, B_d,k, f_k)``: ``R_u``, ``R_d`` are concave,
``f`` is linear, and ``(x, y, z) -> 1 / (1/x + 1/y + 1/z)`` is concave and nondecreasing.
Both ``e(D)`` and ``exp(-beta D)`` are convex and decreasing in ``D``, so each uncapped cost
is convex in the loop's resources. (In ``G`` the dynamic cost ``exp(-beta T / G)`` is not
convex where ``D < n / ln 2``, but the composition with the concave ``D`` is: we never
optimize over ``G``.) Hence the dynamic problem, and the stationary one for a fixed set of
served loops, are convex with one or two linear coupling constraints.

Method. For a fixed served set, a feasible-start primal-dual Newton method on the KKT system
(Boyd & Vandenberghe, Alg. 10.2), vectorized over loops and over a batch of cells: each loop
contributes a 2x2 (3x3 with CPU) Hessian block; the coupling enters through a 1x1 (2x2)
Schur complement whose solution is the bandwidth (CPU) price. Backtracking keeps every
iterate in the stable domain. It stops at Newton decrement ``lambda^2/2 <= 1e-10 f``, then
takes one polishing step (which squares the residual: the objective is exact to rounding).
With per-loop CPU the 2x2 blocks are inverted in closed form
(:class:`_BandwidthModel`), otherwise by batched linear algebra (:class:`_BlockModel`), in
one iteration (:func:`_newton`). The start gives each served loop the bandwidth it needs to
beat its penalty plus an equal part of the rest, which lies strictly inside the domain
(shared CPU: at equal CPU shares, or where the set fits only with unequal shares at the
split that needs the least bandwidth, :func:`baselines.served_sets._shared_start`);
with per-loop CPU two closed-form steps on exponential models of the loops' marginal costs
(:func:`baselines.joint_newton._marginal_start`) then bring it close to the optimum.
That requirement is the convex problem ``min B_u + B_d`` s.t.
``1/(rho R_u) + 1/R_d <= T/D - alpha/(rho f)``, whose KKT system (equal marginals, target
met) is solved by a 2-D Newton method in ``(log B_u, log B_d)`` (:func:`_requirement_newton`,
a few iterations; a bracketing fallback covers the rest).

The penalty makes the problem non-convex: which loops to give up is a choice, and in a
congested cell (one that cannot serve every loop) it is the whole problem. Each loop's capped
cost as a function of its resources is flat at ``P_k`` below its requirement ``r_k`` and
convex above it; the served set is chosen exactly, with a certificate:

1. Root: serve every loop that can beat its penalty (``allowed``) if they fit together,
   else the most that fit. Its convex optimum and price ``nu`` give the tangent bound, which
   proves the root optimal at once in the common, uncongested case. (When no cell fits
   with per-loop CPU the root is skipped: it would be neither the answer nor a start.)
2. Otherwise the Lagrangian dual of the coupling constraint(s),
   ``d(lam) = sum_k min(P_k, psi_k(lam)) - lam B`` with ``psi_k(lam) = min_{x >= r_k}
   c_k(x) + lam x``, is a lower bound on the optimum at ANY price. It is concave in ``lam``,
   smooth between the per-loop thresholds ``t_k`` (``psi_k(t_k) = P_k``) and kinked at them.
   Along the bandwidth price it is maximized by a bracketed search on exact evaluations:
   each refits every loop's use and threshold at the current price and steps to the
   maximizer of the modelled dual, a smooth zero or a kink (three evaluations, typically;
   :func:`baselines.joint_dual._maximize_dual_price`); with a shared CPU the CPU price
   follows, by the same search (coordinate ascent, :func:`_maximize_dual`).
   The per-loop minima are one- or two-dimensional Newton solves, vectorized over loops.
3. From the dual at its best price, any served set ``S`` costs at least ``d(lam) +
   sum_{k in S xor S(lam)} |psi_k(lam) - P_k|``. Sets are explored in increasing order of
   that bound (best first), each solved exactly as a convex problem (started from the
   dual's per-loop minimizers), until the next bound reaches the incumbent: optimality is
   then proven. The dual's own served set ``S(lam)`` comes first; only loops whose choice
   is nearly indifferent at the price are ever flipped.
   Cells of at most ``ENUMERATE_MAX_K`` loops are settled by enumerating every set instead.

``optimality_gap`` is the proven distance of ``objective`` to the true optimum: 0 (to
rounding) when the search finished, else (``MAX_SUBSETS`` sets tried) the incumbent less the
least bound not yet explored. A starved cell, where no loop can beat its penalty, costs the
sum of penalties whatever it does; it gets the equal share of the cell split by (P3).
Independent checks (tests/test_joint_congested.py): exhaustive enumeration of the served
sets (:func:`enumerate_served_sets`) and a knapsack dynamic programme over a bandwidth grid.
"""

from __future__ import annotations

import numpy as np

from baselines.joint_problem import (
    JointProblem,
    JointSolution,
    _repeat_cells,
    loop_parameter_arrays,
)
from baselines.requirement import bandwidth_for_task_bits, penalty_task_bits
from baselines.served_sets import (
    _branch_and_bound,
    _cpu_share,
    _drop_bounds,
    _dual_drop_bounds,
    _enumerate_served,
    _greedy_served,
    _objective,
    _required_bandwidth,
    _solution,
    _solve_served,
    enumerate_served_sets,
)

__all__ = [
    "JointProblem",
    "JointSolution",
    "bandwidth_for_task_bits",
    "enumerate_served_sets",
    "loop_parameter_arrays",
    "penalty_task_bits",
    "solve_joint",
]

ENUMERATE_MAX_K = 4
"""Cells of at most this many loops whose root is not proven optimal are settled by
enumerating every served set in one batched solve (2^K convex problems: cheaper than the
dual-bounded search at this size); larger ones by the search."""


def solve_joint(prob: JointProblem) -> JointSolution:
    # Unserved loops are evaluated at zero bandwidth (inf/nan there are masked out) and
    # huge margins underflow: silence those, then check the served results are finite.
    with np.errstate(all="ignore"):
        sol = _solve_joint(prob)
    bad = sol.served & ~(np.isfinite(sol.bandwidth_ul_hz) & np.isfinite(sol.bandwidth_dl_hz))
    if np.any(bad) or not np.all(np.isfinite(sol.objective)):
        raise RuntimeError("joint solver produced a non-finite allocation; please report")
    return sol


def _solve_joint(prob: JointProblem) -> JointSolution:
    """Joint optimum of the problem in the module docstring, with a proof of optimality.

    1. ``allowed``: loops whose cost with the whole cell (and all the CPU) to themselves is
       below their penalty; the others are never worth serving.
    2. Root: serve all allowed loops if they fit together, else the most that fit (ascending
       required bandwidth); solve that convex problem by Newton.
    3. Stationary mode with penalties: branch and bound over the dropped set, with the bound
       of :func:`_branch_and_bound`. In the common case (penalties large against the
       costs) the root bound already proves the root optimal and nothing more is solved.
       ``optimality_gap`` is 0 when proven, else the proven distance to the optimum.
    Both cost modes take this path (the env caps the dynamic excess at the same penalty);
    without penalties the problem is convex for the served set and step 2 is all.
    """
    n, k = prob.shape
    b = prob.bandwidth_hz
    # A loop is worth serving iff it beats its penalty with the whole cell (and all the
    # CPU) to itself, i.e. iff its requirement then is below the cell's bandwidth.
    req = req_alone = _required_bandwidth(prob, np.ones(prob.shape) if prob.cpu_shared else None)
    # A loop whose penalty is 0 (e.g. lqr_scale = 0) costs nothing unserved.
    allowed = (req_alone.w < b[:, None]) & (prob.penalty > 0)
    served = allowed.copy()
    if prob.cpu_shared:
        req = _required_bandwidth(prob, _cpu_share(prob, served))
    fits = np.where(served, req.w, 0.0).sum(axis=1) < b * (1.0 - 1e-9)
    capped = bool(np.all(np.isfinite(prob.penalty)))
    # Every cell congested (per-loop CPU): the root is skipped, see below.
    skip_root = capped and not prob.cpu_shared and not fits.any()
    if not np.all(fits) and not skip_root:
        # Not all fit: serve the most that do (ascending requirement).
        greedy = _greedy_served(req.w, b, allowed)
        served = np.where(fits[:, None], served, greedy)
        if prob.cpu_shared:
            # Fewer served loops get more CPU each: requirements only drop, all still fit.
            req = _required_bandwidth(prob, _cpu_share(prob, served))
    if skip_root:
        # Every cell congested: the served set is the search's (below), whose first sets
        # (the dual's) are far better than the greedy root, whose price is far from the
        # dual's (measured: 7-100x) and so no start for it either. The root is skipped;
        # with a shared CPU it stays (its CPU price starts the dual's).
        served = np.zeros_like(allowed)
        x, nu, it, cd = np.zeros((n, k, 2)), np.zeros((n, 1)), 0, None
        cost = np.full(prob.shape, np.inf)  # no incumbent yet
    else:
        x, nu, it, cd = _solve_served(prob, served, req, return_eval=True)
        cost, _ = _objective(prob, x, served, cd)
    gap = np.zeros(n)
    if capped:
        best = cost.sum(axis=1)
        # The tangent bound holds where the root serves every allowed loop.
        tangent = (served == allowed).all(axis=1)
        if served.any():
            d_drop = _drop_bounds(prob, x, nu, served, None if cd is None else cd[0])
        else:  # (no root: nothing to drop)
            d_drop = np.full(prob.shape, np.inf)
        # Proven when no set of given-up loops has a bound below the root's cost: the
        # lowest bound is best + (sum of the negative d_j), or best + min d if none is.
        finite = np.isfinite(d_drop)
        neg = np.where(finite, np.minimum(d_drop, 0.0), 0.0).sum(axis=1)
        d_min = np.where(finite, d_drop, np.inf).min(axis=1)
        lowest = best + np.where(neg < 0, neg, d_min)
        proven = tangent & (lowest >= best - 1e-12 * np.abs(best))
        open_cells = np.flatnonzero(~proven)
        if open_cells.size and k <= ENUMERATE_MAX_K:
            # Few loops: every served set in one batched solve is cheaper than any search.
            xs, nus, ss, it_e = _enumerate_served(
                _repeat_cells(prob, open_cells),
                allowed[open_cells],
                None if prob.cpu_shared else req[open_cells],
            )
            x[open_cells], nu[open_cells], served[open_cells] = xs, nus, ss
            it += it_e
            cd = None
        elif open_cells.size:
            # Best-first search over the served sets that a Lagrangian bound lets through:
            # the dual at its maximizing price (the tangent bounds above are the dual at the
            # root's price, far weaker when the served set is in question; kept where better).
            sub = _repeat_cells(prob, open_cells)
            base_o, d_o, x_dual = _dual_drop_bounds(
                sub,
                allowed[open_cells],
                req_alone[open_cells],
                nu[open_cells],
                return_x=True,
                warm=(tangent[open_cells], x[open_cells]),
            )
            root_dual = base_o + np.where(np.isfinite(d_o), np.minimum(d_o, 0.0), 0.0).sum(1)
            keep = tangent[open_cells] & (best[open_cells] + neg[open_cells] > root_dual)
            base_o = np.where(keep, best[open_cells], base_o)
            d_o = np.where(keep[:, None], d_drop[open_cells], d_o)
            xs, nus, ss, gs, it_bb = _branch_and_bound(
                sub,
                allowed[open_cells],
                base_o,
                d_o,
                x[open_cells].copy(),
                nu[open_cells].copy(),
                served[open_cells].copy(),
                best[open_cells].copy(),
                0,
                None if prob.cpu_shared else req[open_cells],
                x_dual,
            )
            x[open_cells], nu[open_cells], served[open_cells] = xs, nus, ss
            gap[open_cells] = gs
            it += it_bb
            cd = None
            if skip_root:
                # A loop that is allowed beats its penalty alone, so an optimum serves some
                # loop. Safety net (not met in the tests): a search that found no set to
                # serve takes the greedy root, its gap to the dual's bound reported.
                lost = open_cells[~ss.any(axis=1) & allowed[open_cells].any(axis=1)]
                if lost.size:
                    sub = _repeat_cells(prob, lost)
                    greedy = _greedy_served(req.w[lost], b[lost], allowed[lost])
                    x[lost], nu[lost], it_g = _solve_served(sub, greedy, req[lost])
                    served[lost] = greedy
                    value = _objective(sub, x[lost], greedy)[0].sum(axis=1)
                    lower = root_dual[np.searchsorted(open_cells, lost)]
                    gap[lost] = np.where(np.isfinite(lower), value - lower, np.inf)
                    it += it_g
    return _solution(prob, x, nu, served, gap, it, cd)
