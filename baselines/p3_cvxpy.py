"""The cvxpy reference for the bandwidth problem (P3) of the paper (Theorem 1, eq. (15)).

(P3), with ``R(B; c) = B log2(1 + c / B)`` (eq. (4), ``c = P g / N0`` in hertz)::

    minimize    1 / (rho R(B_u; c_u)) + 1 / R(B_d; c_d)
    subject to  B_u + B_d <= B_max,   B_u, B_d >= 0.

``R`` is concave and positive, so ``1/R`` is convex and (P3) is a convex program; in DCP form
``R(B) = -rel_entr(B, B + c) / ln 2`` (an exponential cone). Written plainly in hertz the cone
arguments span ten orders of magnitude and the solvers report ``optimal`` for answers that are
off by 50% (``docs/model.md``, "Numerics"). This module therefore solves a rescaled
problem whose every cone argument is O(1):

* bandwidth as a fraction ``x = B / B_max`` of the budget, so ``x_u + x_d <= 1``;
* with ``a = c / B_max`` and ``L = log(1 + a)``,
  ``R(x B_max) = (B_max / ln 2) r(x)``, ``r(x) = x log(1 + a/x)``, and, using
  ``rel_entr(x, y/s) = rel_entr(x, y) + x log s`` with ``s = 1 + a``,
  ``r(x) = L x - rel_entr(x, (x + a) / (1 + a))``: both ``rel_entr`` arguments lie in
  ``[0, 1]`` and ``r(1) = L``;
* the rate as a fraction ``q = r / L`` of its full-band value (``q <= 1`` at the optimum) and
  the inverse rates through epigraph variables ``s_i >= 1 / q_i`` (so ``s >= 1``);
* the objective ``(ln 2 / B_max) (s_u / (rho L_u) + s_d / L_d)`` divided by the constant
  ``(ln 2 / B_max) K``, ``K = 1/(rho L_u) + 1/L_d``, which puts the optimal value in
  ``[1, 2]`` (each term is at least its full-band value, and at most twice it at the equal
  split, by concavity).

The problem is written once in disciplined parametrized programming (DPP) form with the
parameters ``L``, ``1/(1 + a)``, ``a/(1 + a)`` and the normalized weights, so re-solving it for
new ``(c_u, c_d, rho, B_max)`` skips the cvxpy canonicalization (:class:`P3CvxpyProblem`).

A solver's status alone is never trusted: every answer is checked in numpy (the objective at
the returned point against the solver's value, and the first-order condition
``R_u'/(rho R_u^2) = R_d'/R_d^2``), and a failed check raises ``RuntimeError``.
"""

from __future__ import annotations

import warnings
from typing import Any

import cvxpy as cp
import numpy as np

from baselines.p3 import P3Solution, inverse_rate_derivatives, p3_objective

__all__ = ["P3CvxpyProblem", "solve_p3_cvxpy"]

_LN2 = float(np.log(2.0))

# Default solver settings: tight enough that the benchmark's gap (<= 1e-9) measures the fast
# solver, not the reference. CLARABEL at 1e-10 reaches relative objective errors ~2e-10 (at
# 1e-9, ~4e-9 on low-SNR instances).
DEFAULT_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "CLARABEL": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000},
    "ECOS": {"abstol": 1e-9, "reltol": 1e-9, "feastol": 1e-9, "max_iters": 500},
}

# Verification thresholds (relative): the solver's own objective vs numpy at its point, and the
# scale-free first-order residual |g_u - g_d| B_max / objective.
OBJECTIVE_CHECK_RTOL = 1e-6
KKT_CHECK_TOL = 1e-3


def _check_positive(name: str, value: np.ndarray) -> None:
    if not np.all(np.isfinite(value)) or not np.all(value > 0):
        raise ValueError(f"{name} must be finite and > 0")


class P3CvxpyProblem:
    """(P3) as a parametrized cvxpy problem: built once, re-solved for new parameters.

    Arguments:
        solver: a cvxpy solver that handles the exponential cone (``"CLARABEL"``, ``"SCS"``,
            ``"ECOS"`` where installed).
        solver_options: keyword arguments for the solver; default
            :data:`DEFAULT_SOLVER_OPTIONS`.
        check: verify every answer in numpy and raise ``RuntimeError`` when it fails.

    ``solve(c_ul_hz, c_dl_hz, rho, bandwidth_hz)`` takes scalars and returns a
    :class:`~baselines.p3.P3Solution` of floats.
    """

    def __init__(
        self,
        solver: str = "CLARABEL",
        solver_options: dict[str, Any] | None = None,
        *,
        check: bool = True,
    ) -> None:
        self.solver = solver.upper()
        if self.solver not in cp.installed_solvers():
            raise ValueError(f"solver {solver!r} is not installed ({cp.installed_solvers()})")
        opts = DEFAULT_SOLVER_OPTIONS.get(self.solver, {})
        self.solver_options = dict(opts if solver_options is None else solver_options)
        self.check = check

        self._x = cp.Variable(2, nonneg=True, name="bandwidth_fraction")
        self._q = cp.Variable(2, nonneg=True, name="rate_fraction")
        self._s = cp.Variable(2, name="inverse_rate_fraction")
        self._log1p_a = cp.Parameter(2, nonneg=True, name="log1p_a")
        self._inv_1pa = cp.Parameter(2, nonneg=True, name="inv_1pa")
        self._a_1pa = cp.Parameter(2, nonneg=True, name="a_over_1pa")
        self._weight = cp.Parameter(2, nonneg=True, name="weight")
        x, q, s = self._x, self._q, self._s
        rate = cp.multiply(self._log1p_a, x) - cp.rel_entr(
            x, cp.multiply(self._inv_1pa, x) + self._a_1pa
        )
        constraints = [
            cp.sum(x) <= 1.0,
            cp.multiply(self._log1p_a, q) <= rate,
            s >= cp.inv_pos(q),
        ]
        self.problem = cp.Problem(cp.Minimize(self._weight @ s), constraints)
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - a formulation bug
            raise AssertionError("the (P3) formulation must be DPP")

    def solve(self, c_ul_hz: float, c_dl_hz: float, rho: float, bandwidth_hz: float) -> P3Solution:
        """Solve one instance of (P3); scalars in, a :class:`P3Solution` of floats out."""
        c_u, c_d, rho_, b_max = (float(v) for v in (c_ul_hz, c_dl_hz, rho, bandwidth_hz))
        for name, v in (
            ("c_ul_hz", c_u),
            ("c_dl_hz", c_d),
            ("rho", rho_),
            ("bandwidth_hz", b_max),
        ):
            _check_positive(name, np.asarray(v))
        a = np.array([c_u, c_d]) / b_max
        log1p_a = np.log1p(a)
        self._log1p_a.value = log1p_a
        self._inv_1pa.value = 1.0 / (1.0 + a)
        self._a_1pa.value = a / (1.0 + a)
        raw_weight = np.array([1.0 / (rho_ * log1p_a[0]), 1.0 / log1p_a[1]])
        norm = float(raw_weight.sum())
        self._weight.value = raw_weight / norm
        with warnings.catch_warnings():
            # "Solution may be inaccurate": the numpy checks below decide, not the status.
            warnings.simplefilter("ignore", UserWarning)
            self.problem.solve(solver=self.solver, **self.solver_options)
        status = self.problem.status
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self._x.value is None:
            raise RuntimeError(f"cvxpy/{self.solver} failed on (P3): status {status!r}")

        x = np.clip(np.asarray(self._x.value, dtype=float), 0.0, None)
        total = float(x.sum())
        if not total > 0:
            raise RuntimeError(f"cvxpy/{self.solver} returned a zero bandwidth split")
        # The objective decreases in each bandwidth, so the budget is tight at the optimum:
        # scale the split onto B_u + B_d = B_max (it removes the solver's feasibility slack).
        b_u = b_max * x[0] / total
        b_d = b_max - b_u
        objective = float(p3_objective(b_u, b_d, c_u, c_d, rho_))
        # -d/dB of 1/(rho R_u) and of 1/R_d, i.e. R_u'/(rho R_u^2) and R_d'/R_d^2, and the
        # second derivatives (for the curvature of the optimal value in B_max).
        _, du, ddu = inverse_rate_derivatives(b_u, c_u, 1.0 / rho_)
        _, dv, ddv = inverse_rate_derivatives(b_d, c_d)
        g_u, g_d = -float(du), -float(dv)
        if self.check:
            solver_objective = float(self.problem.value) * norm * _LN2 / b_max
            if not abs(solver_objective - objective) <= OBJECTIVE_CHECK_RTOL * objective:
                raise RuntimeError(
                    f"cvxpy/{self.solver} (P3) objective {solver_objective!r} disagrees with "
                    f"numpy at its own point ({objective!r}); status {status!r}"
                )
            kkt = abs(g_u - g_d) * b_max / objective
            if not kkt <= KKT_CHECK_TOL:
                raise RuntimeError(
                    f"cvxpy/{self.solver} (P3) answer fails the first-order condition "
                    f"R_u'/(rho R_u^2) = R_d'/R_d^2 (scaled residual {kkt:.3g}); status "
                    f"{status!r}"
                )
        stats = self.problem.solver_stats
        iterations = int(stats.num_iters) if stats is not None and stats.num_iters else 0
        return P3Solution(
            bandwidth_ul_hz=float(b_u),
            bandwidth_dl_hz=float(b_d),
            objective_s_per_bit=objective,
            # Envelope theorem: d objective / d B_max = -lambda, the common marginal value.
            marginal_s_per_bit_per_hz=-0.5 * (g_u + g_d),
            # Infimal convolution: d^2 F*/dB_max^2 = u'' v'' / (u'' + v'').
            curvature_s_per_bit_per_hz2=float(ddu * ddv / (ddu + ddv)),
            iterations=iterations,
        )


_PROBLEMS: dict[str, P3CvxpyProblem] = {}


def _problem(solver: str) -> P3CvxpyProblem:
    key = solver.upper()
    if key not in _PROBLEMS:
        _PROBLEMS[key] = P3CvxpyProblem(key)
    return _PROBLEMS[key]


def solve_p3_cvxpy(
    c_ul_hz: np.ndarray | float,
    c_dl_hz: np.ndarray | float,
    rho: np.ndarray | float,
    bandwidth_hz: np.ndarray | float,
    solver: str = "CLARABEL",
) -> P3Solution:
    """Solve (P3) with cvxpy (the reference), broadcasting over array arguments.

    Each instance is one re-solve of a cached :class:`P3CvxpyProblem` (a Python loop: this is
    the slow, independent reference; use :func:`baselines.p3.solve_p3` for batches). Returns a
    :class:`~baselines.p3.P3Solution` whose fields have the broadcast shape (floats for
    scalar input); ``iterations`` is the largest interior-point iteration count.
    """
    arrays = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (c_ul_hz, c_dl_hz, rho, bandwidth_hz))
    )
    for name, v in zip(("c_ul_hz", "c_dl_hz", "rho", "bandwidth_hz"), arrays, strict=True):
        _check_positive(name, v)
    prob = _problem(solver)
    shape = arrays[0].shape
    if shape == ():
        return prob.solve(*(float(v) for v in arrays))
    fields = (
        "bandwidth_ul_hz",
        "bandwidth_dl_hz",
        "objective_s_per_bit",
        "marginal_s_per_bit_per_hz",
        "curvature_s_per_bit_per_hz2",
    )
    out = {name: np.empty(shape) for name in fields}
    iterations = 0
    for idx in np.ndindex(shape):
        sol = prob.solve(*(float(v[idx]) for v in arrays))
        for name in fields:
            out[name][idx] = getattr(sol, name)
        iterations = max(iterations, sol.iterations)
    return P3Solution(**out, iterations=iterations)
