"""Allocators for SC³ loops: the paper's optimum (Algorithm 1), its (P3) solvers, the
paper's two comparison schemes, the exact joint multi-loop optimum, and every scheme as a
policy for the env."""

# The causal schemes and the planning references add themselves to SCHEMES when imported.
from baselines import causal as _causal  # noqa: F401
from baselines import causal_mpc as _causal_mpc  # noqa: F401
from baselines import sequential as _sequential  # noqa: F401
from baselines.joint import JointProblem, JointSolution, solve_joint
from baselines.optimal import (
    loop_snr_coefficients,
    optimal_allocation,
    optimal_allocation_batch,
    optimal_allocation_sweep,
)
from baselines.p3 import P3Solution, p3_objective, solve_p3
from baselines.p3_cvxpy import P3CvxpyProblem, solve_p3_cvxpy
from baselines.schemes import (
    SCHEMES,
    EqualShare,
    JointOptimal,
    PerLoopOptimal,
    RandomScheme,
    Scheme,
    Static5G,
    SumRate,
    make_scheme,
)
from baselines.static5g import static_5g_allocation, static_5g_batch
from baselines.sumrate import (
    SumRateSolution,
    sum_rate_allocation,
    sum_rate_batch,
    sum_rate_lp,
    sum_rate_sweep,
)

__all__ = [
    "SCHEMES",
    "EqualShare",
    "JointOptimal",
    "JointProblem",
    "JointSolution",
    "P3CvxpyProblem",
    "P3Solution",
    "PerLoopOptimal",
    "RandomScheme",
    "Scheme",
    "Static5G",
    "SumRate",
    "SumRateSolution",
    "loop_snr_coefficients",
    "make_scheme",
    "optimal_allocation",
    "optimal_allocation_batch",
    "optimal_allocation_sweep",
    "p3_objective",
    "solve_joint",
    "solve_p3",
    "solve_p3_cvxpy",
    "static_5g_allocation",
    "static_5g_batch",
    "sum_rate_allocation",
    "sum_rate_batch",
    "sum_rate_lp",
    "sum_rate_sweep",
]
