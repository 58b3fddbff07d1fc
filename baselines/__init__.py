"""Allocators for SC³ loops: the paper's optimum (Algorithm 1), its (P3) solvers and the
paper's two comparison schemes."""

from baselines.optimal import (
    loop_snr_coefficients,
    optimal_allocation,
    optimal_allocation_batch,
    optimal_allocation_sweep,
)
from baselines.p3 import P3Solution, p3_objective, solve_p3
from baselines.p3_cvxpy import P3CvxpyProblem, solve_p3_cvxpy
from baselines.static5g import static_5g_allocation, static_5g_batch
from baselines.sumrate import (
    SumRateSolution,
    sum_rate_allocation,
    sum_rate_batch,
    sum_rate_lp,
    sum_rate_sweep,
)

__all__ = [
    "P3CvxpyProblem",
    "P3Solution",
    "SumRateSolution",
    "loop_snr_coefficients",
    "optimal_allocation",
    "optimal_allocation_batch",
    "optimal_allocation_sweep",
    "p3_objective",
    "solve_p3",
    "solve_p3_cvxpy",
    "static_5g_allocation",
    "static_5g_batch",
    "sum_rate_allocation",
    "sum_rate_batch",
    "sum_rate_lp",
    "sum_rate_sweep",
]
