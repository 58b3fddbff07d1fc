"""Algorithm 1 (baselines.optimal): the closed-form identities at the optimum, optimality
against other allocations, monotonicity, the stability edge, the paper anchor and the batch."""

from __future__ import annotations

import numpy as np
import pytest
from _helpers import paper_loops
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines.optimal import (
    loop_snr_coefficients,
    optimal_allocation,
    optimal_allocation_batch,
    optimal_allocation_sweep,
)
from sc3env import LoopConfig, lqr_cost_bound, optimal_allocation_for_bandwidth
from sc3env.cycle import evaluate_allocation
from sc3env.link import rate_bps

loops = paper_loops()


@settings(max_examples=80, deadline=None)
@given(loop=loops)
def test_identities_at_the_optimum(loop):
    a = optimal_allocation(loop)
    assert a.feasible, a.violations
    # Lemma 1: task-level balance; the cycle constraint is tight; every time is positive.
    assert loop.rho * a.bits_ul == pytest.approx(a.bits_dl, rel=1e-11)
    assert a.task_bits == pytest.approx(a.bits_dl, rel=1e-11)
    assert a.time_ul_s + a.time_comp_s + a.time_dl_s == pytest.approx(loop.cycle_s, rel=1e-12)
    assert a.time_ul_s > 0 and a.time_comp_s > 0 and a.time_dl_s > 0
    assert a.bandwidth_ul_hz + a.bandwidth_dl_hz == pytest.approx(loop.bandwidth_hz, rel=1e-12)
    assert a.cpu_hz == loop.cpu_hz
    # The computing slot processes exactly what was uploaded.
    assert a.time_comp_s * a.cpu_hz / loop.alpha_cycles_per_bit == pytest.approx(
        a.bits_ul, rel=1e-11
    )
    # D* = T / G (eq. (17)) and l* = eq. (18).
    c_u, c_d = loop_snr_coefficients(loop)
    g = (
        1 / (loop.rho * rate_bps(a.bandwidth_ul_hz, c_u))
        + 1 / rate_bps(a.bandwidth_dl_hz, c_d)
        + loop.alpha_cycles_per_bit / (loop.rho * loop.cpu_hz)
    )
    assert a.task_bits == pytest.approx(loop.cycle_s / g, rel=1e-12)
    expected = lqr_cost_bound(
        a.task_bits, loop.n_state, loop.log2_det_a, loop.lqr_scale, loop.lqr_floor
    )
    assert a.lqr_cost == expected
    assert a.stable == (a.task_bits > loop.log2_det_a)


@settings(max_examples=40, deadline=None)
@given(
    loop=loops,
    phis=st.lists(st.floats(1e-4, 1 - 1e-4), min_size=1, max_size=10),
    fracs=st.lists(st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0)), min_size=1, max_size=10),
)
def test_no_other_allocation_carries_more(loop, phis, fracs):
    """D* is the optimum of (P2): any other bandwidth split with its own optimal times, or
    the optimal split with other (feasible) times, carries at most D* task bits."""
    d_star = optimal_allocation(loop).task_bits
    phi = np.asarray(phis)
    b = loop.bandwidth_hz
    other = optimal_allocation_for_bandwidth(loop, phi * b, (1 - phi) * b)
    assert np.all(np.asarray(other.task_bits) <= d_star * (1 + 1e-12))
    opt = optimal_allocation(loop)
    t = loop.cycle_s
    for fu, fc in fracs:
        t_u = fu * t
        t_c = (1 - fu) * fc * t
        t_d = t - t_u - t_c
        a = evaluate_allocation(
            loop,
            bandwidth_ul_hz=opt.bandwidth_ul_hz,
            bandwidth_dl_hz=opt.bandwidth_dl_hz,
            time_ul_s=t_u,
            time_comp_s=t_c,
            time_dl_s=max(t_d, 0.0),
        )
        assert a.task_bits <= d_star * (1 + 1e-12)


def test_task_bits_non_decreasing_in_bandwidth_and_cpu():
    loop = LoopConfig.paper()
    b = np.logspace(2.5, 8.0, 400)
    f = np.logspace(6.0, 11.0, 300)
    grid = optimal_allocation_sweep(loop, bandwidth_hz=b[None, :], cpu_hz=f[:, None])
    d = np.asarray(grid.task_bits)
    assert d.shape == (300, 400)
    assert np.all(np.diff(d, axis=1) >= -1e-12 * d[:, 1:])
    assert np.all(np.diff(d, axis=0) >= -1e-12 * d[1:, :])
    cost = np.asarray(grid.lqr_cost)
    finite = np.isfinite(cost)
    assert finite.any() and (~finite).any()
    # The cost is non-increasing wherever it is finite, in both directions.
    both = finite[:, 1:] & finite[:, :-1]
    finite_cost = np.where(finite, cost, np.nan)  # inf - inf would warn
    assert np.all(np.diff(finite_cost, axis=1)[both] <= 1e-12)
    assert np.all(np.diff(finite_cost, axis=0)[finite[1:, :] & finite[:-1, :]] <= 1e-12)


def test_stability_edge():
    base = LoopConfig.paper(bandwidth_hz=2e5)
    d_star = optimal_allocation(base).task_bits
    for a in (d_star, d_star * (1 + 1e-9), 2 * d_star):
        loop = base.replace(log2_det_a=float(a))
        alloc = optimal_allocation(loop)
        assert alloc.task_bits == pytest.approx(d_star, rel=1e-14)
        assert alloc.lqr_cost == np.inf
        assert alloc.excess_cost == np.inf
        assert alloc.stable is False
    below = optimal_allocation(base.replace(log2_det_a=float(d_star * (1 - 1e-6))))
    assert below.stable and np.isfinite(below.lqr_cost)
    assert below.lqr_cost > 1e3  # the bound blows up at the edge


def test_paper_anchor():
    """The note's sanity anchor: D* about 1012 bits per cycle and l* within 2e-6 of 1."""
    loop = LoopConfig.paper()
    for method in ("fast", "cvxpy"):
        a = optimal_allocation(loop, method=method)
        assert abs(a.task_bits - 1012.0) < 1.0
        assert 0 < a.lqr_cost - 1.0 < 2e-6
        assert a.stable


def test_cvxpy_method_matches_fast():
    rng = np.random.default_rng(2)
    for _ in range(10):
        loop = LoopConfig.paper(
            bandwidth_hz=float(10 ** rng.uniform(3, 7.5)),
            distance_ul_m=float(10 ** rng.uniform(1.5, 4)),
            rho=float(10 ** rng.uniform(-3, -0.1)),
        )
        fast = optimal_allocation(loop)
        ref = optimal_allocation(loop, method="cvxpy")
        assert ref.task_bits == pytest.approx(fast.task_bits, rel=1e-8)
        assert ref.feasible


def test_batch_equals_scalar():
    rng = np.random.default_rng(7)
    n = 25
    loops_ = [
        LoopConfig.paper(
            bandwidth_hz=float(10 ** rng.uniform(3, 7.5)),
            cpu_hz=float(10 ** rng.uniform(7, 10.5)),
            power_ul_w=float(10 ** rng.uniform(-2, 0.5)),
            distance_dl_m=float(10 ** rng.uniform(1.5, 4)),
            cycle_s=float(10 ** rng.uniform(-3, -0.5)),
            rho=float(10 ** rng.uniform(-3, -0.05)),
            alpha_cycles_per_bit=float(10 ** rng.uniform(0, 3)),
            n_state=int(rng.integers(1, 200)),
            log2_det_a=float(rng.uniform(0, 400)),
            lqr_scale=float(rng.uniform(0.1, 10)),
            lqr_floor=float(rng.uniform(0, 5)),
        )
        for _ in range(n)
    ]
    c = np.array([loop_snr_coefficients(lp) for lp in loops_])

    def col(name):
        return np.array([getattr(lp, name) for lp in loops_], dtype=float)

    batch = optimal_allocation_batch(
        c_ul_hz=c[:, 0],
        c_dl_hz=c[:, 1],
        rho=col("rho"),
        alpha_cycles_per_bit=col("alpha_cycles_per_bit"),
        cpu_hz=col("cpu_hz"),
        cycle_s=col("cycle_s"),
        bandwidth_hz=col("bandwidth_hz"),
        n_state=col("n_state"),
        log2_det_a=col("log2_det_a"),
        lqr_scale=col("lqr_scale"),
        lqr_floor=col("lqr_floor"),
    )
    assert np.asarray(batch.stable).any() and not np.asarray(batch.stable).all()
    for i, lp in enumerate(loops_):
        one = optimal_allocation(lp)
        for name in (
            "bandwidth_ul_hz",
            "bandwidth_dl_hz",
            "time_ul_s",
            "time_comp_s",
            "time_dl_s",
            "bits_ul",
            "bits_dl",
            "task_bits",
            "lqr_cost",
            "excess_cost",
        ):
            assert getattr(batch, name)[i] == pytest.approx(getattr(one, name), rel=1e-12), name
        assert bool(batch.stable[i]) == bool(one.stable)


def test_gain_and_cpu_overrides():
    loop = LoopConfig.paper()
    g = np.array([loop.gain_ul, 0.1 * loop.gain_ul, 10 * loop.gain_ul])
    a = optimal_allocation(loop, gain_ul=g)
    assert np.all(np.diff(a.task_bits) != 0)
    assert a.task_bits[0] == pytest.approx(optimal_allocation(loop).task_bits, rel=1e-14)
    assert a.task_bits[1] < a.task_bits[0] < a.task_bits[2]
    half = optimal_allocation(loop, cpu_hz=0.5 * loop.cpu_hz)
    assert half.feasible and half.task_bits < a.task_bits[0]
    over = optimal_allocation(loop, cpu_hz=2 * loop.cpu_hz)
    assert not over.feasible  # f above f_max is flagged by the evaluator


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"method": "newton"}, "method"),
        ({"gain_ul": -1.0}, "gain_ul"),
        ({"gain_dl": float("nan")}, "gain_dl"),
        ({"cpu_hz": 0.0}, "cpu_hz"),
    ],
)
def test_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        optimal_allocation(LoopConfig.paper(), **kwargs)


def test_batch_rejects_bad_input():
    good = dict(
        c_ul_hz=3.6e9,
        c_dl_hz=3.6e10,
        rho=0.01,
        alpha_cycles_per_bit=100.0,
        cpu_hz=1e9,
        cycle_s=0.02,
        bandwidth_hz=1e6,
        n_state=100,
        log2_det_a=50.0,
        lqr_scale=1.0,
        lqr_floor=1.0,
    )
    for field, bad in (
        ("rho", 1.0),
        ("bandwidth_hz", [1e6, -1.0]),
        ("cycle_s", 0.0),
        ("lqr_scale", -1.0),
        ("n_state", 0),
    ):
        with pytest.raises(ValueError, match=field):
            optimal_allocation_batch(**{**good, field: bad})
