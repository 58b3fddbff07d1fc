"""The congested path's parts (issue 11): the search for the dual's best bandwidth price,
the sets' solves from the dual's minimizers, and batched congested cells."""

from __future__ import annotations

import numpy as np
import pytest
from test_joint_congested import congested_problem, unequal_cpu_share_cell

from baselines.joint import enumerate_served_sets, solve_joint
from baselines.joint_dual import _dual_at, _maximize_dual_price
from baselines.joint_problem import JointProblem, _repeat_cells
from baselines.served_sets import _required_bandwidth, _solve_from_hint, _solve_served


def _dual_inputs(prob: JointProblem):
    """``allowed``, the requirement points and a start price, as the solver builds them."""
    req = _required_bandwidth(prob, np.ones(prob.shape) if prob.cpu_shared else None)
    b = prob.bandwidth_hz[:, None]
    allowed = (req.w < b) & (prob.penalty > 0)
    parts = [np.where(allowed, req.bu / b, 0.0), np.where(allowed, req.bd / b, 0.0)]
    if prob.cpu_shared:
        parts.append(np.ones(prob.shape))
    req_x = np.stack(parts, axis=-1)
    lam0 = np.full((prob.shape[0], 2 if prob.cpu_shared else 1), 1.0)
    return allowed, req_x, lam0


@pytest.mark.parametrize("cpu_shared", [False, True])
def test_bandwidth_price_search_finds_the_dual_maximum(cpu_shared: bool) -> None:
    """The dual is concave in the bandwidth price: no price near the one found (factors
    1 +- 1e-6 .. 1 +- 0.3) gives a larger bound, beyond the search's 1e-10."""
    rng = np.random.default_rng(11 + cpu_shared)
    kinks = 0
    for i in range(10):
        prob = congested_problem(rng, 4 + i, float(rng.uniform(0.1, 0.9)), cpu_shared=cpu_shared)
        allowed, req_x, lam0 = _dual_inputs(prob)
        with np.errstate(all="ignore"):
            dual = _maximize_dual_price(prob, allowed, req_x, lam0, req_x)
            lam = dual.lam[0, 0]
            for f in (1e-6, 1e-4, 1e-2, 0.3):
                for sign in (-1.0, 1.0):
                    lam_v = dual.lam.copy()
                    lam_v[0, 0] = lam * (1.0 + sign * f)
                    other = _dual_at(prob, lam_v, allowed, req_x, dual.x, 100)
                    assert other.value[0] <= dual.value[0] + 1e-9 * abs(dual.value[0]), (i, f)
        # Counted: maxima at a kink (one loop indifferent at the price), not only smooth.
        kinks += bool(np.any(np.abs(dual.psi - prob.penalty) <= 1e-6 * prob.penalty))
    assert kinks >= 1


@pytest.mark.parametrize("cpu_shared", [False, True])
def test_batched_congested_cells_equal_one_by_one(cpu_shared: bool) -> None:
    """Several congested cells in one problem: each solved as on its own (the dual's search
    runs per cell), all certified."""
    rng = np.random.default_rng(5)
    k = 8
    probs = [congested_problem(rng, k, load, cpu_shared=cpu_shared) for load in (0.2, 0.5, 0.8)]
    per_loop = [f.name for f in JointProblem.__dataclass_fields__.values()]
    arrays = {}
    for name in per_loop:
        v = getattr(probs[0], name)
        if isinstance(v, np.ndarray):
            arrays[name] = np.concatenate([getattr(p, name) for p in probs])
        elif name not in ("cpu_shared", "cost_mode"):
            arrays[name] = v
    stacked = JointProblem(**arrays, cpu_shared=cpu_shared)
    batch = solve_joint(stacked)
    for i, p in enumerate(probs):
        one = solve_joint(p)
        assert batch.objective[i] == pytest.approx(float(one.objective), rel=1e-12)
        assert batch.optimality_gap[i] <= 1e-6 * batch.objective[i]


@pytest.mark.parametrize("cpu_shared", [False, True])
def test_solve_from_hint_equals_plain_solve(cpu_shared: bool) -> None:
    """A set's convex optimum does not depend on its start: from the dual's minimizers,
    from hints that leave the domain (zeros: the plain start is taken instead), and from
    the plain start point, the same to rounding."""
    rng = np.random.default_rng(8)
    prob = congested_problem(rng, 10, 0.5, cpu_shared=cpu_shared)
    allowed, req_x, lam0 = _dual_inputs(prob)
    with np.errstate(all="ignore"):
        dual = _maximize_dual_price(prob, allowed, req_x, lam0, req_x)
        served = allowed & (dual.psi < prob.penalty)
        sets = np.array([served[0], served[0] & (np.arange(10) != np.argmax(served[0]))])
        big = _repeat_cells(prob, np.zeros(2, dtype=int))
        req = None if cpu_shared else _required_bandwidth(big, None)
        plain = _solve_served(big, sets, req, return_eval=True)
        for hint in (dual.x[[0, 0]], np.zeros_like(dual.x[[0, 0]])):
            x, _, _, (c, _) = _solve_from_hint(big, sets, hint, req)
            np.testing.assert_allclose(
                np.where(sets, c, 0.0).sum(axis=1),
                np.where(sets, plain[3][0], 0.0).sum(axis=1),
                rtol=1e-12,
            )
            # Feasible: the served loops use the whole cell (and the CPU).
            np.testing.assert_allclose((x[..., 0] + x[..., 1]).sum(axis=1), 1.0, rtol=1e-9)
            if cpu_shared:
                np.testing.assert_allclose(x[..., 2].sum(axis=1), 1.0, rtol=1e-9)


def test_search_without_a_set_falls_back_to_the_greedy_root(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The congested path skips the greedy root; should the search return no set at all,
    the solver serves the greedy set instead and reports its gap to the dual bound."""
    import baselines.joint as joint

    rng = np.random.default_rng(2)
    prob = congested_problem(rng, 8, 0.4)
    exact = solve_joint(prob)
    real = joint._branch_and_bound

    def empty_search(*args, **kwargs):
        x, nu, served, gap, it = real(*args, **kwargs)
        return x, nu, np.zeros_like(served), np.zeros_like(gap), it

    monkeypatch.setattr(joint, "_branch_and_bound", empty_search)
    sol = solve_joint(prob)
    assert sol.served.any()
    assert float(sol.objective) < float(prob.penalty.sum())
    assert float(sol.objective) >= float(exact.objective) * (1 - 1e-12)
    # Honest: the reported gap covers the distance to the true optimum.
    assert float(sol.objective - sol.optimality_gap) <= float(exact.objective) * (1 + 1e-9)


def test_cpu_price_search_finds_the_dual_maximum() -> None:
    """Shared CPU: after the bandwidth price, the CPU price (coordinate ascent); no CPU
    price near the one found gives a larger bound."""
    rng = np.random.default_rng(21)
    for i in range(6):
        prob = congested_problem(rng, 5 + i, float(rng.uniform(0.1, 0.9)), cpu_shared=True)
        allowed, req_x, lam0 = _dual_inputs(prob)
        with np.errstate(all="ignore"):
            bw = _maximize_dual_price(prob, allowed, req_x, lam0, req_x)
            x0 = np.where(allowed[..., None], bw.x, req_x)
            dual = _maximize_dual_price(prob, allowed, req_x, bw.lam, x0, None, 1)
            assert dual.value[0] >= bw.value[0] - 1e-9 * abs(bw.value[0])
            for f in (1e-5, 1e-3, 0.1):
                for sign in (-1.0, 1.0):
                    lam_v = dual.lam.copy()
                    lam_v[0, 1] *= 1.0 + sign * f
                    other = _dual_at(prob, lam_v, allowed, req_x, dual.x, 100)
                    assert other.value[0] <= dual.value[0] + 1e-9 * abs(dual.value[0]), (i, f)


def test_shared_cpu_set_that_fits_only_with_unequal_cpu_shares() -> None:
    """Measured: a shared-CPU cell (K = 5) whose best served set fits only with unequal CPU
    shares. Started from the equal CPU split, sets were valued as if they did not fit (37.0,
    with a certified gap of 0, in the solver and the exhaustive check alike); the start
    point now takes the split that needs the least bandwidth: 10.74 in both (see also
    test_joint_shared_cpu.py)."""
    prob = unequal_cpu_share_cell()
    sol = solve_joint(prob)
    assert float(sol.objective) == pytest.approx(10.740534520641146, rel=1e-9)
    assert float(sol.optimality_gap) <= 1e-6 * float(sol.objective)
    assert np.sum(sol.bandwidth_ul_hz + sol.bandwidth_dl_hz) <= prob.bandwidth_hz[0] * (1 + 1e-9)
    assert np.sum(sol.cpu_hz) <= prob.cpu_hz[0] * (1 + 1e-9)
    ref = enumerate_served_sets(prob)
    assert float(ref.objective) == pytest.approx(10.740534520641146, rel=1e-9)
