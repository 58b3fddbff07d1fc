"""The one-loop model (sc3env): configuration, rates, control constants, cycle evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sc3env import LoopConfig, Plant, evaluate_allocation, optimal_times, rate_bps
from sc3env.control import (
    dynamic_cost,
    dynamic_entropy_step,
    entropy_power,
    excess_cost,
    is_stabilizable,
    lqr_cost_bound,
    riccati_pair,
)
from sc3env.cycle import optimal_allocation_for_bandwidth, time_per_task_bit_s
from sc3env.link import path_loss_db_paper, path_loss_db_uma, rate_derivatives


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------
def test_paper_values() -> None:
    loop = LoopConfig.paper()
    assert loop.bandwidth_hz == 1e6 and loop.cpu_hz == 1e9 and loop.cycle_s == 0.02
    assert (loop.power_ul_w, loop.power_dl_w) == (0.1, 1.0)
    assert (loop.rho, loop.alpha_cycles_per_bit) == (0.01, 100.0)
    assert (loop.n_state, loop.log2_det_a, loop.lqr_scale, loop.lqr_floor) == (100, 50.0, 1, 1)
    # -174 dBm/Hz = 10^(-20.4) W/Hz; PL = 32.4 + 20 log10(2000) + 0 dB at 1 km.
    assert loop.noise_w_per_hz == pytest.approx(10**-20.4, rel=1e-12)
    assert loop.gain_ul == pytest.approx(10 ** (-(32.4 + 20 * math.log10(2000)) / 10), rel=1e-12)
    assert LoopConfig.paper(rho=0.2).rho == 0.2


def test_derived_quantities_follow_overrides() -> None:
    """Derived values are properties: overriding a field can never leave them stale."""
    near = LoopConfig.paper(distance_ul_m=100.0)
    assert near.gain_ul == pytest.approx(LoopConfig.paper().gain_ul * 100, rel=1e-12)
    assert near.snr_coef_ul_hz == pytest.approx(LoopConfig.paper().snr_coef_ul_hz * 100)
    assert near.replace(power_ul_w=0.2).snr_coef_ul_hz == pytest.approx(2 * near.snr_coef_ul_hz)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("bandwidth_hz", 0.0),
        ("bandwidth_hz", -1.0),
        ("cpu_hz", 0.0),
        ("power_ul_w", -0.1),
        ("power_dl_w", 0.0),
        ("cycle_s", 0.0),
        ("cycle_s", math.inf),
        ("rho", 0.0),
        ("rho", 1.0),
        ("rho", 1.5),
        ("alpha_cycles_per_bit", 0.0),
        ("distance_ul_m", 0.0),
        ("carrier_hz", -2e9),
        ("n_state", 0),
        ("n_state", 2.5),
        ("lqr_scale", -1.0),
        ("lqr_floor", math.nan),
        ("log2_det_a", math.inf),
        ("noise_psd_dbm_per_hz", 10.0),
    ],
)
def test_bad_config_names_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        LoopConfig.paper(**{field: value})


def test_unknown_override_is_an_error() -> None:
    with pytest.raises(ValueError, match="bandwith_hz"):
        LoopConfig.paper(bandwith_hz=1e6)


def test_plant_numbers_cannot_go_stale() -> None:
    plant = Plant.scalar(2.0, r=1.0, sigma_v=1.0)
    loop = LoopConfig.from_plant(plant)
    assert loop.log2_det_a == pytest.approx(1.0)
    with pytest.raises(ValueError, match="log2_det_a"):
        loop.replace(log2_det_a=3.0)
    # Attaching another plant re-derives all four numbers.
    other = loop.with_plant(Plant.scalar(4.0, r=1.0))
    assert other.log2_det_a == pytest.approx(2.0)


# --------------------------------------------------------------------------------------
# Plants, Riccati pair and the bound's constants
# --------------------------------------------------------------------------------------
def test_paper_plant_gives_identity_riccati_pair() -> None:
    plant = Plant.paper()
    np.testing.assert_allclose(plant.s, np.eye(100), atol=1e-12)
    np.testing.assert_allclose(plant.m, np.eye(100), atol=1e-12)
    assert plant.log2_det_a == pytest.approx(50.0, rel=1e-12)
    assert plant.noise_entropy_power == pytest.approx(0.01, rel=1e-12)
    assert plant.lqr_scale == pytest.approx(1.0, rel=1e-12)
    assert plant.lqr_floor == pytest.approx(1.0, rel=1e-12)
    loop = LoopConfig.paper().with_plant(plant)
    assert loop.lqr_scale == pytest.approx(LoopConfig.paper().lqr_scale)


def _random_stabilizable(rng: np.random.Generator, n: int, m: int) -> tuple[np.ndarray, ...]:
    a = rng.normal(size=(n, n)) * 1.2 / np.sqrt(n)
    b = rng.normal(size=(n, m))
    q_half = rng.normal(size=(n, n))
    q = q_half @ q_half.T + 0.1 * np.eye(n)
    r_half = rng.normal(size=(m, m))
    r = r_half @ r_half.T + 0.1 * np.eye(m)
    return a, b, q, r


@pytest.mark.parametrize("seed", range(20))
def test_riccati_residual_with_positive_r(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 7)), int(rng.integers(1, 4))
    a, b, q, r = _random_stabilizable(rng, n, m)
    s, mm = riccati_pair(a, b, q, r)
    # Eq. (11), typo fixed: S = Q + A^T (S - M) A, M = S B (R + B^T S B)^-1 B^T S.
    m_ref = s @ b @ np.linalg.solve(r + b.T @ s @ b, b.T @ s)
    np.testing.assert_allclose(mm, m_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s, q + a.T @ (s - mm) @ a, rtol=1e-8, atol=1e-8)
    assert np.all(np.linalg.eigvalsh(s) > 0)
    # The LQR closed loop is stable.
    k = np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a)
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1


def test_riccati_with_zero_r_and_invertible_b() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4, 4))
    b = rng.normal(size=(4, 4))
    q = np.diag([1.0, 2.0, 3.0, 4.0])
    s, mm = riccati_pair(a, b, q, np.zeros((4, 4)))
    np.testing.assert_allclose(s, q, atol=1e-12)
    np.testing.assert_allclose(mm, s, atol=1e-12)


def test_riccati_with_singular_r_and_tall_b() -> None:
    """R = 0 with fewer inputs than states: the pseudo-inverse fixed point, checked against the
    limit of R = eps I."""
    a = np.array([[1.2, 0.3], [0.0, 0.8]])
    b = np.array([[1.0], [0.5]])
    q = np.eye(2)
    s0, m0 = riccati_pair(a, b, q, np.zeros((1, 1)))
    np.testing.assert_allclose(s0, q + a.T @ (s0 - m0) @ a, atol=1e-9)
    s_eps, _ = riccati_pair(a, b, q, 1e-9 * np.eye(1))
    np.testing.assert_allclose(s0, s_eps, rtol=1e-5)


def test_unstabilizable_pair_raises() -> None:
    a = np.diag([2.0, 0.5])
    b = np.array([[0.0], [1.0]])  # the unstable mode is not reachable
    assert not is_stabilizable(a, b)
    with pytest.raises(ValueError, match="stabilizable"):
        riccati_pair(a, b, np.eye(2), np.eye(1))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"a": np.ones((2, 3))}, "A"),
        ({"b": np.ones((3, 1))}, "B"),
        ({"sigma_v": -np.eye(2)}, "Sigma_v"),
        ({"sigma_v": np.array([[1.0, 2.0], [2.0, 1.0]])}, "Sigma_v"),
        ({"q": np.array([[1.0, 0.0], [1.0, 1.0]])}, "Q"),
        ({"r": -np.eye(1)}, "R"),
        ({"a": np.zeros((2, 2))}, "A"),
    ],
)
def test_bad_plant_names_the_matrix(kwargs: dict, field: str) -> None:
    base = {
        "a": np.eye(2) * 1.5,
        "b": np.ones((2, 1)),
        "q": np.eye(2),
        "r": np.eye(1),
        "sigma_v": np.eye(2),
    }
    with pytest.raises(ValueError, match=field):
        Plant(**{**base, **kwargs})


def test_entropy_power_of_gaussian() -> None:
    sigma = np.diag([1.0, 4.0, 16.0])
    assert entropy_power(sigma) == pytest.approx(4.0, rel=1e-12)


# --------------------------------------------------------------------------------------
# Rates and path loss
# --------------------------------------------------------------------------------------
@given(
    b=st.floats(1e2, 1e9),
    c=st.floats(1e3, 1e13),
)
@settings(max_examples=200, deadline=None)
def test_rate_concave_increasing_and_bounded(b: float, c: float) -> None:
    r, r1, r2 = rate_derivatives(b, c)
    assert r == pytest.approx(b * math.log1p(c / b) / math.log(2), rel=1e-12)
    assert r1 > 0 and r2 < 0
    assert r < c / math.log(2)
    h = 1e-6 * b
    fd = (rate_bps(b + h, c) - rate_bps(b - h, c)) / (2 * h)
    assert r1 == pytest.approx(float(fd), rel=1e-5)


def test_rate_at_zero_bandwidth_is_zero() -> None:
    assert rate_bps(0.0, 1e9) == 0.0


def test_path_loss_models() -> None:
    assert path_loss_db_paper(2e9, 1000.0) == pytest.approx(32.4 + 20 * math.log10(2000))
    # 20 dB per decade of distance in the paper's model.
    assert path_loss_db_paper(2e9, 100.0) == pytest.approx(path_loss_db_paper(2e9, 1000.0) - 20)
    # UMa NLOS is never below LOS, and grows with distance.
    d = np.array([20.0, 100.0, 500.0, 2000.0])
    nlos = path_loss_db_uma(3.5e9, d)
    los = path_loss_db_uma(3.5e9, d, los=True)
    assert np.all(nlos >= los) and np.all(np.diff(nlos) > 0)
    # TR 38.901 LOS PL1 at 100 m, 3.5 GHz: 28 + 22*2 + 20 log10(3.5).
    assert los[1] == pytest.approx(28 + 44 + 20 * math.log10(3.5))


# --------------------------------------------------------------------------------------
# Bound, stability, dynamic recursion
# --------------------------------------------------------------------------------------
def test_bound_values_and_stability_edge() -> None:
    # Paper constants: l = 1 + 1 / (2^((D - 50)/50) - 1).
    assert lqr_cost_bound(100.0, 100, 50.0, 1.0, 1.0) == pytest.approx(2.0)
    assert lqr_cost_bound(50.0, 100, 50.0, 1.0, 1.0) == np.inf
    assert lqr_cost_bound(49.0, 100, 50.0, 1.0, 1.0) == np.inf
    d = np.array([50.0 + 1e-9, 60.0, 1e4])
    e = excess_cost(d, 100, 50.0, 1.0)
    assert np.all(np.isfinite(e)) and np.all(np.diff(e) < 0)


@given(d=st.floats(51.0, 5000.0), n=st.integers(1, 200))
@settings(max_examples=100, deadline=None)
def test_dynamic_fixed_point_is_the_bound(d: float, n: int) -> None:
    """For constant D the entropy-power recursion converges to the paper's bound."""
    a = 50.0 * n / 100
    if d <= a + 1e-3 * n:
        return
    nv = 0.01
    det_m_root = 1.3
    ent = nv
    for _ in range(20000):
        ent_next = dynamic_entropy_step(ent, d, n, a, nv)
        if abs(ent_next - ent) <= 1e-15 * ent:
            break
        ent = ent_next
    cost = dynamic_cost(ent_next, n, det_m_root, nv, 0.5)
    bound = lqr_cost_bound(d, n, a, n * nv * det_m_root, 0.5)
    assert float(cost) == pytest.approx(float(bound), rel=1e-9)


# --------------------------------------------------------------------------------------
# Cycle: closed-form times and allocation evaluation
# --------------------------------------------------------------------------------------
@given(
    b_u=st.floats(1e3, 1e7),
    b_d=st.floats(1e3, 1e7),
    f=st.floats(1e7, 1e10),
    rho=st.floats(0.001, 0.99),
)
@settings(max_examples=200, deadline=None)
def test_closed_form_times_balance_and_fill_the_cycle(
    b_u: float, b_d: float, f: float, rho: float
) -> None:
    loop = LoopConfig.paper(rho=rho, cpu_hz=f, bandwidth_hz=b_u + b_d)
    a = optimal_allocation_for_bandwidth(loop, b_u, b_d)
    assert a.feasible, a.violations
    assert a.time_ul_s > 0 and a.time_comp_s > 0 and a.time_dl_s > 0
    assert a.time_ul_s + a.time_comp_s + a.time_dl_s == pytest.approx(loop.cycle_s, rel=1e-12)
    # Lemma 1: rho D_u = D_d; and the compute slot processes exactly D_u.
    assert loop.rho * a.bits_ul == pytest.approx(a.bits_dl, rel=1e-10)
    assert a.time_comp_s * f / loop.alpha_cycles_per_bit == pytest.approx(a.bits_ul, rel=1e-10)
    # D = T / G (eq. (17)).
    r_u = rate_bps(b_u, loop.snr_coef_ul_hz)
    r_d = rate_bps(b_d, loop.snr_coef_dl_hz)
    g = time_per_task_bit_s(r_u, r_d, f, rho, loop.alpha_cycles_per_bit)
    assert a.task_bits == pytest.approx(loop.cycle_s / float(g), rel=1e-12)


def test_closed_form_times_are_optimal_for_given_bandwidth() -> None:
    """No other feasible time split gives more task bits (random search)."""
    rng = np.random.default_rng(0)
    loop = LoopConfig.paper()
    best = optimal_allocation_for_bandwidth(loop, 6e5, 4e5)
    t = rng.dirichlet(np.ones(3), size=5000) * loop.cycle_s
    other = evaluate_allocation(
        loop,
        bandwidth_ul_hz=6e5,
        bandwidth_dl_hz=4e5,
        time_ul_s=t[:, 0],
        time_comp_s=t[:, 1],
        time_dl_s=t[:, 2],
    )
    assert np.all(other.task_bits <= best.task_bits * (1 + 1e-12))


def test_evaluate_reports_violations() -> None:
    loop = LoopConfig.paper()
    a = evaluate_allocation(
        loop,
        bandwidth_ul_hz=8e5,
        bandwidth_dl_hz=3e5,
        time_ul_s=0.01,
        time_comp_s=0.01,
        time_dl_s=0.001,
        cpu_hz=2e9,
    )
    assert not a.feasible
    joined = " ".join(a.violations)
    assert "bandwidth_hz" in joined and "cycle_s" in joined and "cpu_hz" in joined
    with pytest.raises(ValueError, match="time_ul_s"):
        evaluate_allocation(
            loop,
            bandwidth_ul_hz=1.0,
            bandwidth_dl_hz=1.0,
            time_ul_s=math.nan,
            time_comp_s=0.0,
            time_dl_s=0.0,
        )


def test_compute_slot_caps_processed_bits() -> None:
    loop = LoopConfig.paper()
    a = evaluate_allocation(
        loop,
        bandwidth_ul_hz=5e5,
        bandwidth_dl_hz=5e5,
        time_ul_s=6 * loop.cycle_s / 7,
        time_comp_s=loop.cycle_s / 14,
        time_dl_s=loop.cycle_s / 14,
    )
    processed = loop.cycle_s / 14 * loop.cpu_hz / loop.alpha_cycles_per_bit
    sent = 6 * loop.cycle_s / 7 * float(rate_bps(5e5, loop.snr_coef_ul_hz))
    assert a.bits_ul == pytest.approx(min(processed, sent))


def test_zero_rate_gives_no_task_bits() -> None:
    t_u, t_c, t_d, d = optimal_times(0.0, 1e6, 1e9, 0.01, 100.0, 0.02)
    assert (float(t_u), float(t_c), float(t_d), float(d)) == (0.02, 0.0, 0.0, 0.0)


def test_paper_anchor() -> None:
    """At B_max = 1 MHz the note's anchor: D* about 1012 bits, l* within 2e-6 of 1."""
    from baselines.p3 import solve_p3

    loop = LoopConfig.paper()
    sol = solve_p3(loop.snr_coef_ul_hz, loop.snr_coef_dl_hz, loop.rho, loop.bandwidth_hz)
    a = optimal_allocation_for_bandwidth(loop, sol.bandwidth_ul_hz, sol.bandwidth_dl_hz)
    assert a.task_bits == pytest.approx(1012, abs=1.0)
    assert 0 < a.lqr_cost - 1 < 2e-6
    assert a.bandwidth_ul_hz / loop.bandwidth_hz == pytest.approx(0.92, abs=0.01)
