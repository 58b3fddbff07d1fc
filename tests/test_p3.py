"""(P3): the fast solver against the cvxpy reference, against an independent 1-D solve, and
the optimality conditions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from baselines.p3 import p3_objective, solve_p3
from baselines.p3_cvxpy import P3CvxpyProblem, solve_p3_cvxpy
from sc3env.link import rate_derivatives


def random_instances(n: int, seed: int) -> tuple[np.ndarray, ...]:
    """Bandwidths 1 kHz - 30 MHz, full-band SNR c/B from -15 dB to 65 dB, rho 1e-3 - 0.98."""
    rng = np.random.default_rng(seed)
    b = 10.0 ** rng.uniform(3.0, 7.5, n)
    c_u = b * 10.0 ** rng.uniform(-1.5, 6.5, n)
    c_d = b * 10.0 ** rng.uniform(-1.5, 6.5, n)
    rho = 10.0 ** rng.uniform(-3.0, np.log10(0.98), n)
    return c_u, c_d, rho, b


def marginals(b_u, b_d, c_u, c_d, rho):
    """``R_u'/(rho R_u^2)`` and ``R_d'/R_d^2``: minus the derivatives of the two terms."""
    r_u, r1_u, _ = rate_derivatives(b_u, c_u)
    r_d, r1_d, _ = rate_derivatives(b_d, c_d)
    return r1_u / (rho * r_u**2), r1_d / r_d**2


def reference_1d(c_u: float, c_d: float, rho: float, b: float) -> float:
    """Independent solve: the root of the derivative of F(x B, (1-x) B) in x (brentq)."""

    def dfdx(x: float) -> float:
        g_u, g_d = marginals(x * b, (1 - x) * b, c_u, c_d, rho)
        return float(-g_u + g_d)

    x = brentq(dfdx, 1e-14, 1 - 1e-14, xtol=1e-16, rtol=1e-15, maxiter=500)
    return float(p3_objective(x * b, (1 - x) * b, c_u, c_d, rho))


def test_fast_matches_cvxpy_on_random_instances():
    c_u, c_d, rho, b = random_instances(240, seed=11)
    fast = solve_p3(c_u, c_d, rho, b)
    ref = solve_p3_cvxpy(c_u, c_d, rho, b)
    f_fast = p3_objective(fast.bandwidth_ul_hz, fast.bandwidth_dl_hz, c_u, c_d, rho)
    f_cvx = p3_objective(ref.bandwidth_ul_hz, ref.bandwidth_dl_hz, c_u, c_d, rho)
    gap = (f_fast - f_cvx) / f_cvx
    assert np.all(np.isfinite(gap))
    assert np.max(np.abs(gap)) <= 1e-7
    # Both are feasible points of a minimization: the fast one is never worse beyond rounding.
    assert np.max(gap) <= 1e-12
    np.testing.assert_allclose(ref.objective_s_per_bit, f_cvx, rtol=1e-14)
    np.testing.assert_allclose(
        ref.marginal_s_per_bit_per_hz, fast.marginal_s_per_bit_per_hz, rtol=1e-2
    )


@pytest.mark.parametrize("bandwidth_hz", [1e3, 2e4, 1e6, 3e7, 8e7])
@pytest.mark.parametrize("snr_db", [-10.0, 10.0, 40.0, 70.0])
def test_cvxpy_reference_across_scales(bandwidth_hz, snr_db):
    """The reference itself, kHz to tens of MHz and low to high SNR, against a 1-D solve."""
    c_u = bandwidth_hz * 10 ** (snr_db / 10)
    c_d = 7.0 * c_u
    for rho in (0.01, 0.5):
        sol = solve_p3_cvxpy(c_u, c_d, rho, bandwidth_hz)
        ref = reference_1d(c_u, c_d, rho, bandwidth_hz)
        assert abs(sol.objective_s_per_bit - ref) <= 1e-8 * ref
        assert sol.bandwidth_ul_hz + sol.bandwidth_dl_hz == pytest.approx(bandwidth_hz, rel=1e-12)


def test_scs_agrees_with_clarabel():
    c_u, c_d, rho, b = random_instances(4, seed=3)
    scs = P3CvxpyProblem("SCS")
    for i in range(4):
        ref = reference_1d(c_u[i], c_d[i], rho[i], b[i])
        assert scs.solve(c_u[i], c_d[i], rho[i], b[i]).objective_s_per_bit == pytest.approx(
            ref, rel=1e-6
        )


def test_cvxpy_problem_is_dpp_and_reusable():
    prob = P3CvxpyProblem()
    assert prob.problem.is_dcp(dpp=True)
    a = prob.solve(3.6e9, 3.6e10, 0.01, 1e6)
    b = prob.solve(3.6e7, 3.6e8, 0.2, 1e4)
    a2 = prob.solve(3.6e9, 3.6e10, 0.01, 1e6)
    assert a.objective_s_per_bit == pytest.approx(a2.objective_s_per_bit, rel=1e-12)
    assert b.objective_s_per_bit != pytest.approx(a.objective_s_per_bit, rel=1e-3)


def test_kkt_and_tight_budget():
    c_u, c_d, rho, b = random_instances(2000, seed=5)
    sol = solve_p3(c_u, c_d, rho, b)
    np.testing.assert_allclose(sol.bandwidth_ul_hz + sol.bandwidth_dl_hz, b, rtol=1e-13)
    assert np.all(sol.bandwidth_ul_hz > 0) and np.all(sol.bandwidth_dl_hz > 0)
    g_u, g_d = marginals(sol.bandwidth_ul_hz, sol.bandwidth_dl_hz, c_u, c_d, rho)
    # R_u'/(rho R_u^2) = R_d'/R_d^2 = -dF*/dB_max.
    np.testing.assert_allclose(g_u, g_d, rtol=1e-8)
    np.testing.assert_allclose(-sol.marginal_s_per_bit_per_hz, 0.5 * (g_u + g_d), rtol=1e-8)
    # The cvxpy answer satisfies them too, to its (looser) accuracy.
    ref = solve_p3_cvxpy(c_u[:50], c_d[:50], rho[:50], b[:50])
    np.testing.assert_allclose(ref.bandwidth_ul_hz + ref.bandwidth_dl_hz, b[:50], rtol=1e-12)
    gu_c, gd_c = marginals(ref.bandwidth_ul_hz, ref.bandwidth_dl_hz, c_u[:50], c_d[:50], rho[:50])
    scaled = np.abs(gu_c - gd_c) * b[:50] / ref.objective_s_per_bit
    assert np.max(scaled) <= 1e-3


def test_marginal_is_derivative_of_optimal_value():
    c_u, c_d, rho, b = random_instances(200, seed=8)
    h = 1e-5 * b
    f_plus = solve_p3(c_u, c_d, rho, b + h).objective_s_per_bit
    f_minus = solve_p3(c_u, c_d, rho, b - h).objective_s_per_bit
    fd = (f_plus - f_minus) / (2 * h)
    np.testing.assert_allclose(solve_p3(c_u, c_d, rho, b).marginal_s_per_bit_per_hz, fd, rtol=1e-5)


@settings(max_examples=60, deadline=None)
@given(
    log_b=st.floats(3.0, 7.7),
    snr_u=st.floats(-2.0, 7.0),
    snr_d=st.floats(-2.0, 7.0),
    log_rho=st.floats(-3.0, -0.01),
    phis=st.lists(st.floats(1e-6, 1 - 1e-6), min_size=1, max_size=20),
)
def test_optimum_beats_every_feasible_split(log_b, snr_u, snr_d, log_rho, phis):
    b = 10**log_b
    c_u, c_d, rho = b * 10**snr_u, b * 10**snr_d, 10**log_rho
    sol = solve_p3(c_u, c_d, rho, b)
    phi = np.asarray(phis)
    for scale in (1.0, 0.7):  # on the budget line and strictly inside it
        other = p3_objective(scale * phi * b, scale * (1 - phi) * b, c_u, c_d, rho)
        assert np.all(sol.objective_s_per_bit <= other * (1 + 1e-13))


@settings(max_examples=60, deadline=None)
@given(
    log_b=st.floats(3.0, 7.5),
    snr_u=st.floats(-1.0, 6.0),
    snr_d=st.floats(-1.0, 6.0),
    log_rho=st.floats(-3.0, -0.01),
    log_k=st.floats(-3.0, 3.0),
)
def test_scaling_and_monotonicity(log_b, snr_u, snr_d, log_rho, log_k):
    """R(kB; kc) = k R(B; c): scaling c and B by k scales the split by k and F* by 1/k.
    F* decreases in B_max and in either SNR coefficient."""
    b = 10**log_b
    c_u, c_d, rho, k = b * 10**snr_u, b * 10**snr_d, 10**log_rho, 10**log_k
    base = solve_p3(c_u, c_d, rho, b)
    scaled = solve_p3(k * c_u, k * c_d, rho, k * b)
    assert scaled.bandwidth_ul_hz == pytest.approx(k * base.bandwidth_ul_hz, rel=1e-9)
    assert scaled.objective_s_per_bit == pytest.approx(base.objective_s_per_bit / k, rel=1e-11)
    f = base.objective_s_per_bit
    assert solve_p3(c_u, c_d, rho, 1.5 * b).objective_s_per_bit < f
    assert solve_p3(2 * c_u, c_d, rho, b).objective_s_per_bit < f
    assert solve_p3(c_u, 2 * c_d, rho, b).objective_s_per_bit < f


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"c_ul_hz": -1.0}, "c_ul_hz"),
        ({"c_dl_hz": 0.0}, "c_dl_hz"),
        ({"rho": 0.0}, "rho"),
        ({"bandwidth_hz": float("nan")}, "bandwidth_hz"),
        ({"bandwidth_hz": float("inf")}, "bandwidth_hz"),
    ],
)
def test_cvxpy_rejects_bad_input(kwargs, field):
    args = {"c_ul_hz": 3.6e9, "c_dl_hz": 3.6e10, "rho": 0.01, "bandwidth_hz": 1e6, **kwargs}
    with pytest.raises(ValueError, match=field):
        solve_p3_cvxpy(**args)
    with pytest.raises(ValueError, match=field):
        P3CvxpyProblem().solve(**args)


def test_unknown_solver_is_rejected():
    with pytest.raises(ValueError, match="solver"):
        P3CvxpyProblem("NOT_A_SOLVER")


def test_broadcast_shapes():
    b = np.array([[1e4], [1e6]])
    rho = np.array([0.01, 0.1, 0.5])
    sol = solve_p3_cvxpy(3.6e9, 3.6e10, rho, b)
    assert sol.bandwidth_ul_hz.shape == (2, 3)
    fast = solve_p3(3.6e9, 3.6e10, rho, b)
    np.testing.assert_allclose(sol.objective_s_per_bit, fast.objective_s_per_bit, rtol=1e-7)
    scalar = solve_p3_cvxpy(3.6e9, 3.6e10, 0.01, 1e6)
    assert isinstance(scalar.objective_s_per_bit, float)
