"""The paper's comparison schemes: the 5G static configuration and the sum-rate scheme of
[ref1] (feasibility, the disparity bound, exactness against independent solves)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _helpers import paper_loops
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, minimize_scalar

from baselines.optimal import loop_snr_coefficients, optimal_allocation
from baselines.static5g import static_5g_allocation, static_5g_batch
from baselines.sumrate import (
    sum_rate_allocation,
    sum_rate_batch,
    sum_rate_lp,
    sum_rate_sweep,
)
from sc3env import LoopConfig
from sc3env.link import rate_bps

loops = paper_loops(power_dl_w=False)


# ------------------------------------------------------------------------------------------
# 5G static
# ------------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(loop=loops)
def test_static_values(loop):
    a = static_5g_allocation(loop)
    b, t, f = loop.bandwidth_hz, loop.cycle_s, loop.cpu_hz
    assert a.bandwidth_ul_hz == a.bandwidth_dl_hz == b / 2
    assert a.time_ul_s == pytest.approx(6 * t / 7, rel=1e-15)
    assert a.time_comp_s == pytest.approx(t / 14, rel=1e-15)
    assert a.time_dl_s == pytest.approx(t / 14, rel=1e-15)
    assert a.feasible
    c_u, c_d = loop_snr_coefficients(loop)
    r_u = b / 2 * math.log2(1 + c_u / (b / 2))
    r_d = b / 2 * math.log2(1 + c_d / (b / 2))
    bits_ul = min(6 * t / 7 * r_u, t / 14 * f / loop.alpha_cycles_per_bit)
    assert a.bits_ul == pytest.approx(bits_ul, rel=1e-12)
    assert a.bits_dl == pytest.approx(t / 14 * r_d, rel=1e-12)
    assert a.task_bits == pytest.approx(min(loop.rho * bits_ul, t / 14 * r_d), rel=1e-12)
    # Never better than the optimum.
    assert a.task_bits <= optimal_allocation(loop).task_bits * (1 + 1e-12)


def test_static_compute_cap_and_batch():
    loop = LoopConfig.paper()
    a = static_5g_allocation(loop)
    cap = loop.cycle_s / 14 * loop.cpu_hz / loop.alpha_cycles_per_bit
    c_u, _ = loop_snr_coefficients(loop)
    uploaded = 6 * loop.cycle_s / 7 * float(rate_bps(loop.bandwidth_hz / 2, c_u))
    assert cap < uploaded  # at the paper's values the computing slot is what binds
    assert a.bits_ul == pytest.approx(cap, rel=1e-14)
    b = np.logspace(3, 7, 9)
    batch = static_5g_batch(loop, bandwidth_hz=b)
    for i, bi in enumerate(b):
        one = static_5g_allocation(loop.replace(bandwidth_hz=float(bi)))
        assert batch.task_bits[i] == pytest.approx(one.task_bits, rel=1e-14)
        assert batch.lqr_cost[i] == pytest.approx(one.lqr_cost, rel=1e-14)


def test_static_rejects_bad_gain():
    with pytest.raises(ValueError, match="gain_dl"):
        static_5g_allocation(LoopConfig.paper(), gain_dl=-1.0)


# ------------------------------------------------------------------------------------------
# Sum rate: the inner LP against scipy's HiGHS
# ------------------------------------------------------------------------------------------
def lp_highs(r_u, r_d, rho, alpha, f, t, d0, w_u, w_d):
    """The inner LP in (tau_u, tau_d, d_u, d_d) = (t_u/T, t_d/T, D_u/s, D_d/s), by linprog."""
    s = max(t * r_u, t * r_d, d0, 1.0)
    a_ub = np.array(
        [
            [-t * r_u / s, 0.0, 1.0, 0.0],  # D_u <= t_u R_u
            [0.0, -t * r_d / s, 0.0, 1.0],  # D_d <= t_d R_d
            [1.0, 1.0, alpha * s / (f * t), 0.0],  # t_u + alpha D_u / f + t_d <= T
            [0.0, 0.0, rho, -1.0],  # rho D_u - D_d <= D0
            [0.0, 0.0, -rho, 1.0],  # D_d - rho D_u <= D0
        ]
    )
    b_ub = np.array([0.0, 0.0, 1.0, d0 / s, d0 / s])
    res = linprog(
        -np.array([0.0, 0.0, w_u, w_d]),
        A_ub=a_ub,
        b_ub=b_ub,
        bounds=[(0, None)] * 4,
        method="highs",
        options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10},
    )
    assert res.status == 0, res.message
    return -res.fun * s


def random_case(rng):
    return dict(
        rho=float(10 ** rng.uniform(-3, -0.01)),
        alpha_cycles_per_bit=float(10 ** rng.uniform(0, 3)),
        cpu_hz=float(10 ** rng.uniform(7, 10.5)),
        cycle_s=float(10 ** rng.uniform(-3, 0)),
        d0_bits=float(10 ** rng.uniform(0, 3)),
        weight_ul=float(rng.choice([1.0, rng.uniform(0.0, 2.0)])),
        weight_dl=float(rng.choice([1.0, rng.uniform(0.01, 2.0)])),
    )


def test_inner_lp_matches_highs():
    rng = np.random.default_rng(4)
    for _ in range(150):
        kw = random_case(rng)
        r_u, r_d = 10 ** rng.uniform(2, 8, 2)
        d_u, d_d, val, _ = sum_rate_lp(r_u, r_d, **kw)
        ref = lp_highs(
            r_u,
            r_d,
            kw["rho"],
            kw["alpha_cycles_per_bit"],
            kw["cpu_hz"],
            kw["cycle_s"],
            kw["d0_bits"],
            kw["weight_ul"],
            kw["weight_dl"],
        )
        assert float(val) == pytest.approx(ref, rel=1e-7, abs=1e-9)
        assert float(val) == pytest.approx(kw["weight_ul"] * d_u + kw["weight_dl"] * d_d)


def test_inner_lp_zero_rates():
    kw = dict(
        rho=0.1,
        alpha_cycles_per_bit=10.0,
        cpu_hz=1e9,
        cycle_s=0.01,
        d0_bits=50.0,
        weight_ul=1.0,
        weight_dl=1.0,
    )
    d_u, d_d, val, _ = sum_rate_lp(0.0, 1e6, **kw)
    assert d_u == 0 and d_d == pytest.approx(50.0)  # the disparity bound caps the DL alone
    d_u, d_d, val, _ = sum_rate_lp(1e3, 0.0, **kw)
    assert d_d == 0 and d_u == pytest.approx(1e3 * 0.01 / (1 + 10 * 1e3 / 1e9))
    d_u, d_d, val, _ = sum_rate_lp(0.0, 0.0, **kw)
    assert d_u == d_d == val == 0


# ------------------------------------------------------------------------------------------
# Sum rate: the outer problem (the split)
# ------------------------------------------------------------------------------------------
def random_instances(n, seed):
    rng = np.random.default_rng(seed)
    b = 10 ** rng.uniform(3, 7.5, n)
    return dict(
        c_ul_hz=b * 10 ** rng.uniform(-1, 6, n),
        c_dl_hz=b * 10 ** rng.uniform(-1, 6, n),
        rho=10 ** rng.uniform(-3, -0.01, n),
        alpha_cycles_per_bit=10 ** rng.uniform(0, 3, n),
        cpu_hz=10 ** rng.uniform(7, 10.5, n),
        cycle_s=10 ** rng.uniform(-3, 0, n),
        bandwidth_hz=b,
        d0_bits=10 ** rng.uniform(0, 3, n),
        weight_ul=np.where(rng.uniform(size=n) < 0.5, 1.0, rng.uniform(0, 2, n)),
        weight_dl=np.where(rng.uniform(size=n) < 0.5, 1.0, rng.uniform(0.01, 2, n)),
    )


def take(inst, i):
    return {k: float(v[i]) for k, v in inst.items()}


def test_outer_beats_dense_grid():
    """Against a uniform 100001-point grid of the split (no refinement): never worse."""
    inst = random_instances(40, seed=9)
    sol = sum_rate_batch(**inst)
    phi = np.linspace(0.0, 1.0, 100_001)
    for i in range(40):
        p = take(inst, i)
        b = p.pop("bandwidth_hz")
        c_u, c_d = p.pop("c_ul_hz"), p.pop("c_dl_hz")
        _, _, val, _ = sum_rate_lp(rate_bps(phi * b, c_u), rate_bps((1 - phi) * b, c_d), **p)
        assert sol.objective_bits[i] >= val.max() * (1 - 1e-13)


def test_outer_matches_independent_highs_search():
    """Independent: HiGHS for the LP, a 300-point split grid, Brent polish around the best."""
    inst = random_instances(5, seed=21)
    sol = sum_rate_batch(**inst)
    for i in range(5):
        p = take(inst, i)
        b, c_u, c_d = p["bandwidth_hz"], p["c_ul_hz"], p["c_dl_hz"]
        args = (
            p["rho"],
            p["alpha_cycles_per_bit"],
            p["cpu_hz"],
            p["cycle_s"],
            p["d0_bits"],
            p["weight_ul"],
            p["weight_dl"],
        )

        def value(phi, b=b, c_u=c_u, c_d=c_d, args=args):
            r_u = float(rate_bps(phi * b, c_u))
            r_d = float(rate_bps((1 - phi) * b, c_d))
            return lp_highs(r_u, r_d, *args)

        grid = np.linspace(1e-9, 1 - 1e-9, 300)
        vals = np.array([value(x) for x in grid])
        j = int(np.argmax(vals))
        lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
        res = minimize_scalar(lambda x: -value(x), bounds=(lo, hi), method="bounded")
        best = max(vals.max(), -res.fun)
        assert sol.objective_bits[i] >= best * (1 - 1e-7)
        # and the reported value is what HiGHS finds at the reported split
        phi_i = sol.bandwidth_ul_hz[i] / b
        assert value(phi_i) == pytest.approx(sol.objective_bits[i], rel=1e-7)


@settings(max_examples=30, deadline=None)
@given(
    loop=loops,
    d0=st.floats(1.0, 1e3),
    weight_ul=st.one_of(st.none(), st.floats(0.0, 2.0)),
    weight_dl=st.floats(0.01, 2.0),
)
def test_sum_rate_feasible_and_structured(loop, d0, weight_ul, weight_dl):
    a = sum_rate_allocation(loop, d0_bits=d0, weight_ul=weight_ul, weight_dl=weight_dl)
    assert a.feasible, a.violations
    rho = loop.rho
    # Disparity bound (up to the rounding of a difference of two ~bits-sized numbers).
    rounding = 1e-12 * max(rho * a.bits_ul, a.bits_dl) + 1e-9
    assert abs(rho * a.bits_ul - a.bits_dl) <= d0 * (1 + 1e-9) + rounding
    # Rates: D_u <= t_u R_u and D_d <= t_d R_d; the computing slot fits D_u.
    c_u, c_d = loop_snr_coefficients(loop)
    assert a.bits_ul <= a.time_ul_s * float(rate_bps(a.bandwidth_ul_hz, c_u)) * (1 + 1e-12)
    assert a.bits_dl <= a.time_dl_s * float(rate_bps(a.bandwidth_dl_hz, c_d)) * (1 + 1e-12)
    assert a.time_comp_s * loop.cpu_hz / loop.alpha_cycles_per_bit >= a.bits_ul * (1 - 1e-12)
    assert a.bandwidth_ul_hz + a.bandwidth_dl_hz <= loop.bandwidth_hz * (1 + 1e-12)
    # The optimum sits at an LP vertex on the time line: a tight disparity bound or an
    # empty link, and (when anything is sent) a full cycle.
    on_vertex = (
        abs(abs(rho * a.bits_ul - a.bits_dl) - d0) <= 1e-8 * d0 + rounding
        or a.bits_ul == 0
        or a.bits_dl == 0
    )
    assert on_vertex
    if a.bits_ul > 0 or a.bits_dl > 0:
        total = a.time_ul_s + a.time_comp_s + a.time_dl_s
        assert total == pytest.approx(loop.cycle_s, rel=1e-9)
    # Task bits never exceed the optimum of Algorithm 1.
    assert a.task_bits <= optimal_allocation(loop).task_bits * (1 + 1e-12)


@settings(max_examples=25, deadline=None)
@given(loop=loops, w_u=st.floats(0.01, 2.0), w_d=st.floats(0.01, 2.0))
def test_zero_disparity_recovers_algorithm_1(loop, w_u, w_d):
    """With D0 = 0 the scheme must balance (rho D_u = D_d) and maximizing the sum is then
    maximizing D_u = T / (1/R_u + alpha/f + rho/R_d), i.e. (P3): it must find D*."""
    a = sum_rate_allocation(loop, d0_bits=0.0, weight_ul=w_u, weight_dl=w_d)
    d_star = optimal_allocation(loop).task_bits
    assert loop.rho * a.bits_ul == pytest.approx(a.bits_dl, rel=1e-9)
    assert a.task_bits == pytest.approx(d_star, rel=1e-9)


def test_default_weight_is_rho_and_sweep_matches_scalar():
    loop = LoopConfig.paper(bandwidth_hz=3e5)
    a = sum_rate_allocation(loop)
    b = sum_rate_allocation(loop, weight_ul=loop.rho)
    assert a.bits_ul == b.bits_ul and a.bits_dl == b.bits_dl
    c = sum_rate_allocation(loop, weight_ul=1.0)
    assert c.bits_ul != pytest.approx(a.bits_ul, rel=1e-6)
    bw = np.array([2e4, 3e5, 2e6])
    sweep = sum_rate_sweep(loop, bandwidth_hz=bw, weight_ul=1.0)
    for i, bi in enumerate(bw):
        one = sum_rate_allocation(loop.replace(bandwidth_hz=float(bi)), weight_ul=1.0)
        assert sweep.task_bits[i] == pytest.approx(one.task_bits, rel=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"d0_bits": -1.0}, "d0_bits"),
        ({"weight_ul": -1.0}, "weight_ul"),
        ({"weight_dl": float("nan")}, "weight_dl"),
        ({"weight_ul": 0.0, "weight_dl": 0.0}, "weight_ul and weight_dl"),
    ],
)
def test_sum_rate_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        sum_rate_allocation(LoopConfig.paper(), **kwargs)
