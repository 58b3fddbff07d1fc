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
iterate in the stable domain. It stops at Newton decrement ``lambda^2/2 <= 1e-15 f``, then
takes one polishing step. With per-loop CPU the 2x2 blocks are inverted in closed form
(:class:`_BandwidthModel`, :func:`_newton_bandwidth`); the start gives each served loop the
bandwidth it needs to beat its penalty plus an equal part of the rest, which lies strictly
inside the domain. That requirement is the convex problem ``min B_u + B_d`` s.t.
``1/(rho R_u) + 1/R_d <= T/D - alpha/(rho f)``, whose KKT system (equal marginals, target
met) is solved by a 2-D Newton method in ``(log B_u, log B_d)`` (:func:`_requirement_newton`,
a few iterations; a bracketing fallback covers the rest).

The penalty makes the problem non-convex: which loops to give up is a choice, and in a
congested cell (one that cannot serve every loop) it is the whole problem. Each loop's capped
cost as a function of its resources is flat at ``P_k`` below its requirement ``r_k`` and
convex above it; the served set is chosen exactly, with a certificate:

1. Root: serve every loop that can beat its penalty (``allowed``) if they fit together,
   else the most that fit. Its convex optimum and price ``nu`` give the tangent bound, which
   proves the root optimal at once in the common, uncongested case.
2. Otherwise the Lagrangian dual of the coupling constraint(s),
   ``d(lam) = sum_k min(P_k, psi_k(lam)) - lam B`` with ``psi_k(lam) = min_{x >= r_k}
   c_k(x) + lam x``, is a lower bound on the optimum at ANY price. It is concave in ``lam``,
   smooth between the per-loop thresholds ``t_k`` (``psi_k(t_k) = P_k``) and kinked at them;
   it is maximized exactly by a binary search over the sorted thresholds and a Newton step
   within the piece (:func:`_maximize_dual`; with a shared CPU, the two prices in turn).
   The per-loop minima are one- or two-dimensional Newton solves, vectorized over loops.
3. From the dual at its best price, any served set ``S`` costs at least ``d(lam) +
   sum_{k in S xor S(lam)} |psi_k(lam) - P_k|``. Sets are explored in increasing order of
   that bound (best first), each solved exactly as a convex problem, until the next bound
   reaches the incumbent: optimality is then proven. The dual's own served set ``S(lam)``
   comes first; only loops whose choice is nearly indifferent at the price are ever flipped.
   Cells of at most ``ENUMERATE_MAX_K`` loops are settled by enumerating every set instead.

``optimality_gap`` is the proven distance of ``objective`` to the true optimum: 0 (to
rounding) when the search finished, else (``MAX_SUBSETS`` sets tried) the incumbent less the
least bound not yet explored. A starved cell, where no loop can beat its penalty, costs the
sum of penalties whatever it does; it gets the equal share of the cell split by (P3).
Independent checks (tests/test_joint_congested.py): exhaustive enumeration of the served
sets (:func:`enumerate_served_sets`) and a knapsack dynamic programme over a bandwidth grid.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from baselines.p3 import inverse_rate_derivatives, solve_p3
from sc3env.config import LoopConfig

__all__ = [
    "JointProblem",
    "JointSolution",
    "bandwidth_for_task_bits",
    "enumerate_served_sets",
    "loop_parameter_arrays",
    "penalty_task_bits",
    "solve_joint",
]

_LN2 = float(np.log(2.0))
_ARMIJO = 0.1
_NEWTON_TOL = 1e-15


_LOOP_FIELDS = (
    "power_ul_w",
    "power_dl_w",
    "noise_w_per_hz",
    "rho",
    "alpha_cycles_per_bit",
    "cycle_s",
    "n_state",
    "log2_det_a",
    "lqr_scale",
    "det_m_root",
    "noise_entropy_power",
    "gain_ul",
    "gain_dl",
    "cpu_hz",
)


def loop_parameter_arrays(loops: Sequence[LoopConfig]) -> dict[str, np.ndarray]:
    """The per-loop numbers the joint problem reads, as ``(K,)`` arrays (cacheable)."""
    return {f: np.array([getattr(lp, f) for lp in loops], dtype=float) for f in _LOOP_FIELDS}


@dataclass(frozen=True)
class JointProblem:
    """One or a batch of cells: per-loop arrays of shape ``(N, K)`` (or ``(K,)``).

    ``bandwidth_hz`` has shape ``(N,)`` (or scalar). ``cpu_hz`` is each loop's own CPU
    ``(N, K)`` when ``cpu_shared`` is False, and the pool ``(N,)`` when True.
    ``penalty`` (stationary) caps each loop's excess cost (``None``: no cap, ``inf``).
    ``dynamic_log_coef`` (dynamic) is ``log(n |det M|^(1/n) |det A|^(2/n) N_i)`` per loop.
    """

    c_ul_hz: np.ndarray
    c_dl_hz: np.ndarray
    rho: np.ndarray
    alpha_cycles_per_bit: np.ndarray
    cycle_s: np.ndarray
    n_state: np.ndarray
    log2_det_a: np.ndarray
    lqr_scale: np.ndarray
    bandwidth_hz: np.ndarray
    cpu_hz: np.ndarray
    cpu_shared: bool = False
    cost_mode: str = "stationary"
    penalty: np.ndarray | None = None
    dynamic_log_coef: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.cost_mode not in ("stationary", "dynamic"):
            raise ValueError(f"cost_mode must be 'stationary' or 'dynamic', got {self.cost_mode!r}")
        c_ul = np.atleast_1d(np.asarray(self.c_ul_hz, dtype=float))
        batch = c_ul.ndim == 2
        shape = c_ul.shape if batch else (1, c_ul.shape[0])
        n = shape[0]

        def per_loop(name: str, x: np.ndarray | float) -> np.ndarray:
            a = np.broadcast_to(np.asarray(x, dtype=float), shape if batch else shape[1:])
            a = a.reshape(shape).copy()
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite")
            return a

        def per_cell(name: str, x: np.ndarray | float) -> np.ndarray:
            a = np.asarray(x, dtype=float).reshape(-1)
            a = np.broadcast_to(a, (n,)).copy()
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"{name} must be finite and > 0")
            return a

        for name in ("c_ul_hz", "c_dl_hz", "rho", "alpha_cycles_per_bit", "cycle_s", "n_state"):
            a = per_loop(name, getattr(self, name))
            if np.any(a <= 0):
                raise ValueError(f"{name} must be > 0")
            object.__setattr__(self, name, a)
        object.__setattr__(self, "log2_det_a", per_loop("log2_det_a", self.log2_det_a))
        scale = per_loop("lqr_scale", self.lqr_scale)
        if np.any(scale < 0):
            raise ValueError("lqr_scale must be >= 0")
        object.__setattr__(self, "lqr_scale", scale)
        object.__setattr__(self, "bandwidth_hz", per_cell("bandwidth_hz", self.bandwidth_hz))
        if self.cpu_shared:
            object.__setattr__(self, "cpu_hz", per_cell("cpu_hz", self.cpu_hz))
        else:
            cpu = per_loop("cpu_hz", self.cpu_hz)
            if np.any(cpu <= 0):
                raise ValueError("cpu_hz must be > 0")
            object.__setattr__(self, "cpu_hz", cpu)
        pen = np.inf if self.penalty is None else np.asarray(self.penalty, float)
        pen = np.broadcast_to(pen, shape if batch else shape[1:]).reshape(shape).copy()
        if np.any(np.isnan(pen)) or np.any(pen < 0):
            raise ValueError("penalty must be >= 0 (inf for none)")
        object.__setattr__(self, "penalty", pen)
        if self.cost_mode == "dynamic":
            if self.dynamic_log_coef is None:
                raise ValueError("dynamic_log_coef is required in dynamic cost mode")
            object.__setattr__(
                self, "dynamic_log_coef", per_loop("dynamic_log_coef", self.dynamic_log_coef)
            )
        object.__setattr__(self, "_batched", batch)

    @property
    def shape(self) -> tuple[int, int]:
        return self.c_ul_hz.shape

    @classmethod
    def from_loops(
        cls,
        loops: Sequence[LoopConfig],
        *,
        bandwidth_hz: float,
        gain_ul: np.ndarray | None = None,
        gain_dl: np.ndarray | None = None,
        cpu_hz: float | np.ndarray | None = None,
        cpu_shared: bool = False,
        cost_mode: str = "stationary",
        penalty: np.ndarray | float | None = None,
        entropy_state: np.ndarray | None = None,
        params: dict[str, np.ndarray] | None = None,
    ) -> JointProblem:
        """Build the problem of one cell from loop configs and (optionally) current gains.

        ``gain_ul``/``gain_dl`` may carry leading batch dims ``(N, K)``; they default to the
        loops' path-loss gains. ``entropy_state`` (dynamic mode) is each loop's ``N_i``.
        ``params``: :func:`loop_parameter_arrays` of ``loops``, if the caller caches it.
        """
        arr = loop_parameter_arrays(loops) if params is None else params
        g_u = arr["gain_ul"] if gain_ul is None else np.asarray(gain_ul)
        g_d = arr["gain_dl"] if gain_dl is None else np.asarray(gain_dl)
        if cpu_hz is None:
            cpu_hz = arr["cpu_hz"]
        log_coef = None
        if cost_mode == "dynamic":
            ent = arr["noise_entropy_power"] if entropy_state is None else entropy_state
            log_coef = (
                np.log(arr["n_state"] * arr["det_m_root"] * np.asarray(ent))
                + 2.0 * _LN2 * arr["log2_det_a"] / arr["n_state"]
            )
        return cls(
            c_ul_hz=arr["power_ul_w"] * g_u / arr["noise_w_per_hz"],
            c_dl_hz=arr["power_dl_w"] * g_d / arr["noise_w_per_hz"],
            rho=arr["rho"],
            alpha_cycles_per_bit=arr["alpha_cycles_per_bit"],
            cycle_s=arr["cycle_s"],
            n_state=arr["n_state"],
            log2_det_a=arr["log2_det_a"],
            lqr_scale=arr["lqr_scale"],
            bandwidth_hz=np.asarray(bandwidth_hz, dtype=float),
            cpu_hz=np.asarray(cpu_hz, dtype=float),
            cpu_shared=cpu_shared,
            cost_mode=cost_mode,
            penalty=None if penalty is None else np.asarray(penalty, dtype=float),
            dynamic_log_coef=log_coef,
        )


@dataclass(frozen=True)
class JointSolution:
    """Per-loop allocation of the joint optimum (shapes as the problem's)."""

    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    cpu_hz: np.ndarray
    task_bits: np.ndarray
    cost: np.ndarray
    """Per-loop cost as counted by the objective (capped excess, or dynamic excess)."""
    served: np.ndarray
    """Loops given resources (False: given up, costing their penalty)."""
    objective: np.ndarray
    """Sum of ``cost`` per cell."""
    price_bandwidth_per_hz: np.ndarray
    """Lagrange multiplier of the bandwidth constraint (cost per Hz)."""
    price_cpu_per_hz: np.ndarray
    optimality_gap: np.ndarray
    """Proven bound on ``objective - optimum``; 0 when optimality is proven."""
    newton_iterations: int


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


def _inverse_rate_log_derivatives(b: np.ndarray, c: np.ndarray, weight: np.ndarray | float):
    """``f = weight/R(B)``, ``f'`` and ``B f''/f'`` (the log-log slope of ``-f'``)."""
    lg = np.log1p(c / b)
    q = c / (b + c)
    rr = b * lg  # R ln 2
    r1 = lg - q  # R' ln 2
    inv = 1.0 / rr
    f = weight * _LN2 * inv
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
        u, u1, su = _inverse_rate_log_derivatives(bu, c_u, wu)
        v, v1, sd = _inverse_rate_log_derivatives(bd, c_d, 1.0)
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
        cap = np.minimum(1.0, 2.0 / np.maximum(m, 1e-300))
        s = s + cap * ds
        t = t + cap * dt
        bu, bd = np.exp(s), np.exp(t)
        # Quadratic convergence: a step of 1e-9 leaves an error of order 1e-18.
        conv = (m <= 1e-9) & np.isfinite(s) & np.isfinite(t)
        if np.any(conv):
            out_u[idx[conv]], out_d[idx[conv]] = bu[conv], bd[conv]
            converged[idx[conv]] = True
            keep = ~conv
            if not np.any(keep):
                break
            idx, s, t, bu, bd = idx[keep], s[keep], t[keep], bu[keep], bd[keep]
            c_u, c_d, wu, log_target = c_u[keep], c_d[keep], wu[keep], log_target[keep]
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
    if np.any(possible):
        args = [a[possible] for a in (c_u, c_d, rho, target)]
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


def _penalty_task_bits(prob: JointProblem) -> np.ndarray:
    """Task bits at which the cost equals the penalty: stationary, :func:`penalty_task_bits`;
    dynamic ``(log_coef - log P) / beta`` (``-inf`` without one: every D is fine)."""
    if prob.cost_mode == "dynamic":
        beta = 2.0 * _LN2 / prob.n_state
        with np.errstate(divide="ignore"):
            return (prob.dynamic_log_coef - np.log(prob.penalty)) / beta
    return penalty_task_bits(prob.log2_det_a, prob.n_state, prob.lqr_scale, prob.penalty)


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
    halvings: int = 60,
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
        for _ in range(halvings):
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
    halvings: int = 60,
) -> _Dual:
    """The dual bound at prices ``lam`` (N, m) or per-loop ``(N, K, m)`` (then ``value`` is
    not a bound; used for per-loop thresholds). ``req_x``: each allowed loop's requirement
    point (normalized); ``x0``: starts of the per-loop Newton (inside the domain)."""
    e = _constraint_matrix(x0.shape[-1])
    lam_k = lam if lam.ndim == 3 else np.broadcast_to(lam[:, None, :], (*prob.shape, lam.shape[1]))
    x, psi, slope = _price_response(prob, lam_k, x0, allowed, max_iter, halvings)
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
    value = value - (lam.sum(axis=1) if lam.ndim == 2 else 0.0)
    return _Dual(lam, psi, use, value, x, slope)


def _thresholds(
    prob: JointProblem,
    allowed: np.ndarray,
    req_x: np.ndarray,
    lam0: np.ndarray,
    j: int,
    x0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-loop price ``t_k`` of resource ``j`` (the other prices fixed at ``lam0``) at
    which ``psi_k = P_k``: served in the dual iff ``lam_j < t_k``. Newton on the concave
    increasing ``psi_k(lam_j) - P_k`` (slope ``use_kj``) converges monotonically after at
    most one step past the root."""
    lam = np.broadcast_to(lam0[:, None, :], (*prob.shape, lam0.shape[1])).copy()
    x = x0
    conv = ~allowed
    for _ in range(40):
        # One damped Newton step on x per step on lam: together a Newton method on
        # (x, lam). The thresholds only order the loops and place the search (the bound is
        # evaluated exactly at the end), so a loop left unconverged costs no validity.
        dl = _dual_at(prob, lam, allowed, req_x, x, max_iter=1, halvings=12)
        x = np.where(allowed[..., None], dl.x, x0)
        res = dl.psi - prob.penalty
        cur = lam[..., j]
        with np.errstate(divide="ignore", invalid="ignore"):
            new = cur - res / dl.use[..., j]
        new = np.where(np.isfinite(new), np.maximum(new, 0.25 * cur), cur)
        conv |= np.abs(new - cur) <= 1e-7 * cur
        lam[..., j] = np.where(conv, cur, new)
        if np.all(conv):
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
    thr, x_thr = _thresholds(prob, allowed, req_x, lam0, j, x0)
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


# --------------------------------------------------------------------------------------
# The solver.
# --------------------------------------------------------------------------------------
MAX_SUBSETS = 256
"""Branch and bound explores at most this many served sets per cell (see solve_joint)."""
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
    gam = _gamma(prob, y)[0]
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


def _greedy_served(w_req: np.ndarray, bandwidth: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Serve loops by ascending required bandwidth while they fit (the most loops)."""
    req = np.where(allowed, w_req, np.inf)
    order = np.argsort(req, axis=1)
    sorted_req = np.take_along_axis(req, order, axis=1)
    fits = np.cumsum(sorted_req, axis=1) < bandwidth[:, None] * (1.0 - 1e-9)
    served = np.zeros_like(fits)
    np.put_along_axis(served, order, fits, axis=1)
    return served


def _cpu_share(prob: JointProblem, served: np.ndarray) -> np.ndarray | None:
    if not prob.cpu_shared:
        return None
    return np.where(served, 1.0 / np.maximum(served.sum(axis=1, keepdims=True), 1), 0.0)


def _solve_served(
    prob: JointProblem, served: np.ndarray, req: _Requirement | None = None
) -> tuple[np.ndarray, ...]:
    """Convex solve for given served sets from :func:`_start_point` (``req``: requirements
    at the served set's CPU shares, computed here unless given)."""
    x0 = _start_point(prob, served, req)
    if not prob.cpu_shared:
        return _newton_bandwidth(prob, x0, served)
    return _newton(prob, x0, served)


def _start_point(
    prob: JointProblem, served: np.ndarray, req: _Requirement | None = None
) -> np.ndarray:
    """Each served loop's requirement plus an equal part of the spare bandwidth, split in
    the requirement's UL/DL ratio: strictly inside every served loop's domain (where the
    set fits), since D grows with both bandwidths."""
    y = _cpu_share(prob, served)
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
        # No requirement (dynamic mode without a cap): the linear-rate split of solve_p3.
        lu = np.log1p(2.0 * prob.c_ul_hz / spare)
        ld = np.log1p(2.0 * prob.c_dl_hz / spare)
        ratio = np.sqrt(ld / (prob.rho * lu))
    phi = np.where(req.w > 0, phi, np.where(np.isfinite(ratio), ratio / (1.0 + ratio), 0.5))
    tiny = np.where(finite, 0.0, 1e-300)
    bu = np.where(finite, req.bu, 0.0) * shrink + phi * spare + tiny
    bd = np.where(finite, req.bd, 0.0) * shrink + (1.0 - phi) * spare + tiny
    parts = [np.where(served, bu / b, 0.0), np.where(served, bd / b, 0.0)]
    if prob.cpu_shared:
        parts.append(np.where(served, y, 0.0))
    return np.stack(parts, axis=-1)


def _cost_and_bits(prob: JointProblem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-loop cost and task bits at x (the closed-form path for per-loop CPU)."""
    if prob.cpu_shared:
        return _evaluate(prob, x, derivatives=False)
    return _BandwidthModel(prob).evaluate(x[..., 0], x[..., 1], False)


def _objective(prob: JointProblem, x: np.ndarray, served: np.ndarray) -> tuple[np.ndarray, ...]:
    c, d = _cost_and_bits(prob, x)
    if np.all(np.isfinite(prob.penalty)):
        cost = np.where(served, np.minimum(c, prob.penalty), prob.penalty)
    else:
        # Without a cap the objective is over the served loops (the most that fit).
        cost = np.where(served, c, 0.0)
    return cost, np.where(served, d, 0.0)


def _repeat_cells(prob: JointProblem, idx: np.ndarray) -> JointProblem:
    """The problem restricted to (or repeating) cells ``idx``, for batched sub-solves
    (arrays already validated: rows are copied without a second validation)."""
    out = object.__new__(JointProblem)
    for f in fields(JointProblem):
        v = getattr(prob, f.name)
        object.__setattr__(out, f.name, v[idx] if isinstance(v, np.ndarray) else v)
    object.__setattr__(out, "_batched", True)
    return out


ENUMERATE_MAX_K = 4
"""Cells of at most this many loops whose root is not proven optimal are settled by
enumerating every served set in one batched solve (2^K convex problems: cheaper than the
dual-bounded search at this size); larger ones by the search."""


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
    subsets = ((np.arange(2**k)[:, None] >> np.arange(k)) & 1).astype(bool)  # (S, K)
    cells = np.repeat(np.arange(n), len(subsets))
    served = np.tile(subsets, (n, 1)) & allowed[cells]
    big = _repeat_cells(prob, cells)
    x, nu, it = _solve_served(big, served, None if req is None else req[cells])
    cost, _ = _objective(big, x, served)
    val = cost.sum(axis=1).reshape(n, len(subsets))
    pick = np.arange(n) * len(subsets) + np.argmin(val, axis=1)
    return x[pick], nu[pick], served[pick], it


def _alone_cost(prob: JointProblem) -> np.ndarray:
    """Each loop's cost with the whole cell to itself: a lower bound on its cost anywhere."""
    everything = np.ones(prob.shape, dtype=bool)
    x = _split_point(
        prob,
        everything,
        np.broadcast_to(prob.bandwidth_hz[:, None], prob.shape),
        np.ones(prob.shape) if prob.cpu_shared else None,
    )
    return _evaluate(prob, x, derivatives=False)[0]


def _drop_bounds(
    prob: JointProblem,
    allowed: np.ndarray,
    x: np.ndarray,
    nu: np.ndarray,
    served: np.ndarray,
    best: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``(base, d)`` with: any solution that gives up the set ``Z`` of allowed loops costs at
    least ``base + sum_{j in Z} d_j``.

    Tangent bound (when the root serves every allowed loop): each cost is convex in its
    resources, so ``c_k(r_k) >= c_k(r*_k) - nu^T (r_k - r*_k)`` at the root optimum ``r*``,
    whose gradients are ``-nu`` (KKT). Giving up ``Z`` frees ``sum_{j in Z} r*_j``, so the
    others cost at least their root cost minus ``nu^T`` that: ``base = best_root``,
    ``d_j = P_j - c*_j - nu^T r*_j`` (may be negative). Otherwise the cruder bound
    ``base = sum_allowed alone_j + sum_not_allowed P_j``, ``d_j = P_j - alone_j > 0``.
    """
    pen = prob.penalty
    c, _ = _cost_and_bits(prob, x)
    e = _constraint_matrix(x.shape[-1])
    priced = np.where(served, c, 0.0) + np.einsum("nkp,mp,nm->nk", x, e, np.maximum(nu, 0.0))
    tangent = (served == allowed).all(axis=1)
    base = best.copy()
    d = np.where(allowed, pen - priced, np.inf)
    crude = np.flatnonzero(~tangent)
    if crude.size:
        alone = _alone_cost(_repeat_cells(prob, crude))
        ok = allowed[crude]
        base[crude] = np.where(ok, alone, pen[crude]).sum(axis=1)
        d[crude] = np.where(ok, pen[crude] - alone, np.inf)
    return base, d


def _dual_drop_bounds(
    prob: JointProblem, allowed: np.ndarray, req: _Requirement, nu: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(base, d)`` as in :func:`_drop_bounds`, from the dual at its best price: a solution
    that gives up the set ``Z`` costs at least ``d(lam) + sum_{j served at lam, in Z}
    (P_j - psi_j) + sum_{j not served at lam, not in Z} (psi_j - P_j)``, which is
    ``base + sum_{j in Z} d_j`` with ``d_j = P_j - psi_j`` and ``base = d(lam) +
    sum_{not served} (psi_j - P_j)`` (every term is a per-loop minimum of the Lagrangian
    restricted to that loop's choice, so the bound holds at any price)."""
    b = prob.bandwidth_hz[:, None]
    parts = [np.where(allowed, req.bu / b, 0.0), np.where(allowed, req.bd / b, 0.0)]
    if prob.cpu_shared:
        parts.append(np.ones(prob.shape))
    req_x = np.stack(parts, axis=-1)
    lam0 = np.maximum(nu, 1e-12 * np.abs(nu).max(initial=1.0))
    dual = _maximize_dual(prob, allowed, req_x, lam0)
    psi = np.where(allowed, dual.psi, np.inf)
    out = allowed & (psi >= prob.penalty)
    base = dual.value + np.where(out, psi - prob.penalty, 0.0).sum(axis=1)
    d = np.where(allowed, prob.penalty - psi, np.inf)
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
) -> tuple[np.ndarray, ...]:
    """Best-first search over the set ``Z`` of given-up loops, per open cell.

    With the bound ``base + sum_{j in Z} d_j`` (:func:`_drop_bounds`; ``d`` may be negative),
    write ``Z = T xor F`` with ``F = {d < 0}``: the bound is ``base + sum_F d + sum_T |d|``,
    and sets ``T`` are generated in increasing order of ``sum_T |d|`` (the classic successor
    rule on sorted weights). Each set is solved exactly (convex) until the next bound
    reaches the incumbent, which proves optimality, or ``MAX_SUBSETS`` sets have been tried,
    in which case ``best - next bound`` is the proven gap.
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
        # Heap of (bound, last index in `order`, indices of T).
        heap: list[tuple[float, int, tuple[int, ...]]] = [(root_bound, -1, ())]
        tried = popped = 0
        next_bound = np.inf
        batch_size = 4
        while heap and not np.isfinite(next_bound):
            # Pop up to batch_size sets below the incumbent and solve them in one batched
            # call; the proof is unchanged (the heap's least bound vs the incumbent). The
            # batch grows to BB_BATCH: most cells are settled by their first few sets.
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
                if np.array_equal(cand, served[cell]) or not np.any(cand):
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
            xc, nuc, itc = _solve_served(big, cands, None if sub_req is None else sub_req[rows])
            it += itc
            cost, _ = _objective(big, xc, cands)
            val = np.where(np.all(np.isfinite(cost), axis=1), cost.sum(axis=1), np.inf)
            i = int(np.argmin(val))
            if val[i] < best[cell]:
                best[cell] = val[i]
                x[cell], nu[cell], served[cell] = xc[i], nuc[i], cands[i]
        if np.isfinite(next_bound):
            gap[cell] = max(0.0, best[cell] - next_bound)
    return x, nu, served, gap, it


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
    if not np.all(fits):
        # Not all fit: serve the most that do (ascending requirement).
        greedy = _greedy_served(req.w, b, allowed)
        served = np.where(fits[:, None], served, greedy)
        if prob.cpu_shared:
            # Fewer served loops get more CPU each: requirements only drop, all still fit.
            req = _required_bandwidth(prob, _cpu_share(prob, served))
    x, nu, it = _solve_served(prob, served, req)
    cost, _ = _objective(prob, x, served)
    gap = np.zeros(n)
    if np.all(np.isfinite(prob.penalty)):
        best = cost.sum(axis=1)
        base, d_drop = _drop_bounds(prob, allowed, x, nu, served, best)
        # Proven when no set of given-up loops has a bound below the root's cost: the
        # lowest bound is base + (sum of the negative d_j), or base + min d if none is.
        finite = np.isfinite(d_drop)
        neg = np.where(finite, np.minimum(d_drop, 0.0), 0.0).sum(axis=1)
        d_min = np.where(finite, d_drop, np.inf).min(axis=1)
        lowest = np.where(neg < 0, base + neg, base + d_min)
        proven = (served == allowed).all(axis=1) & (lowest >= best - 1e-12 * np.abs(best))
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
        elif open_cells.size:
            # Best-first search over the served sets that a Lagrangian bound lets through:
            # the dual at its maximizing price (the tangent bounds above are the dual at the
            # root's price, far weaker when the served set is in question; kept where better).
            sub = _repeat_cells(prob, open_cells)
            base_o, d_o = _dual_drop_bounds(
                sub, allowed[open_cells], req_alone[open_cells], nu[open_cells]
            )
            tangent = (served[open_cells] == allowed[open_cells]).all(axis=1)
            root_dual = base_o + np.where(np.isfinite(d_o), np.minimum(d_o, 0.0), 0.0).sum(1)
            root_tan = base[open_cells] + np.where(
                np.isfinite(d_drop[open_cells]), np.minimum(d_drop[open_cells], 0.0), 0.0
            ).sum(1)
            keep = tangent & (root_tan > root_dual)
            base_o = np.where(keep, base[open_cells], base_o)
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
            )
            x[open_cells], nu[open_cells], served[open_cells] = xs, nus, ss
            gap[open_cells] = gs
            it += it_bb
    return _solution(prob, x, nu, served, gap, it)


def _solution(
    prob: JointProblem, x: np.ndarray, nu: np.ndarray, served: np.ndarray, gap, it: int
) -> JointSolution:
    """The :class:`JointSolution` of normalized ``x``. A cell that serves no loop (a starved
    cell: no loop can beat its penalty with the whole cell) costs its penalties whatever it
    does, so every allocation is optimal there; it gets the equal share of bandwidth (and
    CPU), each share split by (P3), which is what the env can realize."""
    n, k = prob.shape
    starved = ~np.any(served, axis=1)
    if np.any(starved):
        x = x.copy()
        eq = np.full((int(starved.sum()), k), 1.0 / k)
        sub = _repeat_cells(prob, np.flatnonzero(starved))
        every = np.ones(eq.shape, dtype=bool)
        x[starved] = _split_point(sub, every, eq * sub.bandwidth_hz[:, None], eq)
        nu = np.where(starved[:, None], 0.0, nu)
    cost, d = _objective(prob, x, served)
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
