"""The action map of docs/CONTRACTS.md and its inverse (sc3env/action.py)."""

from __future__ import annotations

import numpy as np
import pytest

from sc3env.action import (
    KAPPA_CPU,
    KAPPA_SHARE,
    KAPPA_TIME,
    KAPPA_UL,
    action_size,
    action_slices,
    action_to_allocation,
    allocation_to_action,
    bandwidth_map,
    reachable_ranges,
)

B = 2e5


def _random_targets(rng: np.random.Generator, m: int, k: int) -> tuple[np.ndarray, ...]:
    """Bandwidths whose shares span (inside) the reachable set: log-shares within 9.9."""
    lo, hi = reachable_ranges(k)["ul_fraction"]
    w = np.exp(rng.uniform(-4.95, 4.95, (m, k)))
    w /= w.sum(-1, keepdims=True)
    phi = rng.uniform(lo * 1.001, hi * 0.9999, (m, k))
    return B * w * phi, B * w * (1 - phi)


def test_constants_and_layout() -> None:
    assert (KAPPA_SHARE, KAPPA_UL, KAPPA_CPU, KAPPA_TIME) == (5.0, 6.0, 5.0, 5.0)
    assert action_size(4) == 8
    assert action_size(4, cpu_shared=True) == 12
    assert action_size(4, cpu_shared=True, time_control="action") == 24
    sl = action_slices(3, cpu_shared=True, time_control="action")
    assert (sl["share"], sl["ul"], sl["cpu"], sl["time"]) == (
        slice(0, 3),
        slice(3, 6),
        slice(6, 9),
        slice(9, 18),
    )


@pytest.mark.parametrize("k", [1, 2, 4, 8, 16])
def test_reachable_ranges_documented(k: int) -> None:
    r = reachable_ranges(k)
    lo, hi = r["loop_share"]
    if k > 1:
        assert lo == pytest.approx(np.exp(-10) / (np.exp(-10) + k - 1), rel=1e-12)
        assert hi == pytest.approx(1 / (1 + (k - 1) * np.exp(-10)), rel=1e-12)
    assert r["ul_fraction"][0] == pytest.approx(1 / (1 + np.exp(6)))
    assert r["ul_fraction"][1] == pytest.approx(1 / (1 + np.exp(-6)))
    # The extremes are what the map gives at the corners of the box.
    a = np.zeros(2 * k, dtype=np.float32)
    a[0] = 1.0
    a[1:k] = -1.0
    a[k] = 1.0
    out = action_to_allocation(a, n_loops=k, bandwidth_hz=B)
    assert out["share"][0] == pytest.approx(hi, rel=1e-12)
    assert out["ul_fraction"][0] == pytest.approx(r["ul_fraction"][1], rel=1e-12)
    out = action_to_allocation(-a, n_loops=k, bandwidth_hz=B)
    assert out["share"][0] == pytest.approx(lo, rel=1e-12)
    assert out["ul_fraction"][0] == pytest.approx(r["ul_fraction"][0], rel=1e-12)


@pytest.mark.parametrize("k", [1, 2, 4, 8, 16])
def test_round_trip_hits_targets_to_1e6(k: int) -> None:
    rng = np.random.default_rng(k)
    b_u, b_d = _random_targets(rng, 4000, k)
    a = allocation_to_action(b_u, b_d)
    assert a.dtype == np.float32 and a.shape == (4000, 2 * k)
    assert np.all(np.abs(a) <= 1.0)
    out = action_to_allocation(a, n_loops=k, bandwidth_hz=B)
    err = max(
        np.max(np.abs(out["bandwidth_ul_hz"] / b_u - 1)),
        np.max(np.abs(out["bandwidth_dl_hz"] / b_d - 1)),
    )
    assert err < 1e-6
    total = b_u + b_d
    np.testing.assert_allclose(
        out["bandwidth_ul_hz"] + out["bandwidth_dl_hz"],
        B * total / total.sum(-1, keepdims=True),
        rtol=1e-6,
    )
    np.testing.assert_allclose((out["bandwidth_ul_hz"] + out["bandwidth_dl_hz"]).sum(-1), B)


def test_paper_optimum_reachable() -> None:
    # The paper's (P3) optimum gives the UL about 92% of 1 MHz.
    a = allocation_to_action(np.array([0.9246e6]), np.array([0.0754e6]))
    out = action_to_allocation(a, n_loops=1, bandwidth_hz=1e6)
    assert out["bandwidth_ul_hz"][0] == pytest.approx(0.9246e6, rel=1e-6)
    assert out["bandwidth_dl_hz"][0] == pytest.approx(0.0754e6, rel=1e-6)


def test_cpu_and_time_round_trip() -> None:
    rng = np.random.default_rng(3)
    k = 4
    b_u, b_d = _random_targets(rng, 500, k)
    f = np.exp(rng.uniform(-4.9, 4.9, (500, k)))
    f = 8e9 * f / f.sum(-1, keepdims=True)
    tf = np.exp(rng.uniform(-4.9, 4.9, (500, k, 3)))
    tf /= tf.sum(-1, keepdims=True)
    a = allocation_to_action(b_u, b_d, cpu_hz=f, time_fractions=tf)
    assert a.shape == (500, 6 * k)
    out = action_to_allocation(
        a,
        n_loops=k,
        bandwidth_hz=B,
        cpu_hz=8e9,
        cpu_shared=True,
        time_control="action",
        cycle_s=np.full(k, 0.01),
    )
    np.testing.assert_allclose(out["cpu_hz"], f, rtol=1e-6)
    np.testing.assert_allclose(out["time_fractions"], tf, rtol=1e-6)
    np.testing.assert_allclose(out["time_ul_s"] + out["time_comp_s"] + out["time_dl_s"], 0.01)
    # The 5G slot format (6/7, 1/14, 1/14) is reachable.
    slot = np.tile([6 / 7, 1 / 14, 1 / 14], (k, 1))
    a = allocation_to_action(np.full(k, 1.0), np.full(k, 1.0), time_fractions=slot)
    out = action_to_allocation(a, n_loops=k, bandwidth_hz=B, time_control="action")
    np.testing.assert_allclose(out["time_fractions"], slot, rtol=1e-6)


def test_out_of_range_targets_clip_to_nearest_reachable() -> None:
    k = 3
    lo_phi, hi_phi = reachable_ranges(k)["ul_fraction"]
    # A loop given nothing, a UL-only loop and a DL-only loop.
    b_u = np.array([0.0, 5e4, 0.0])
    b_d = np.array([0.0, 0.0, 5e4])
    a = allocation_to_action(b_u, b_d)
    assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1)
    out = action_to_allocation(a, n_loops=k, bandwidth_hz=B)
    share = out["share"]
    assert share[0] == pytest.approx(share.max() * np.exp(-10), rel=1e-5)
    assert out["ul_fraction"][1] == pytest.approx(hi_phi, rel=1e-6)
    assert out["ul_fraction"][2] == pytest.approx(lo_phi, rel=1e-5)
    # A share ratio beyond e^10: the small share is raised to the floor.
    a = allocation_to_action(np.array([1.0, 1e-9]), np.array([1.0, 1e-9]))
    out = action_to_allocation(a, n_loops=2, bandwidth_hz=B)
    assert out["share"][1] / out["share"][0] == pytest.approx(np.exp(-10), rel=1e-5)


def test_batched_leading_dims_and_clipping() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(-3, 3, (5, 7, 8)).astype(np.float32)
    out = action_to_allocation(a, n_loops=4, bandwidth_hz=B)
    assert out["bandwidth_ul_hz"].shape == (5, 7, 4)
    clipped = action_to_allocation(np.clip(a, -1, 1), n_loops=4, bandwidth_hz=B)
    np.testing.assert_array_equal(out["bandwidth_ul_hz"], clipped["bandwidth_ul_hz"])
    np.testing.assert_allclose(out["share"].sum(-1), 1.0)


def test_bandwidth_map_in_float64_from_float32() -> None:
    a = np.array([0.3, -0.7, 0.1, 0.9], dtype=np.float32)
    b_u, b_d = bandwidth_map(a[:2].astype(np.float64), a[2:].astype(np.float64), B)
    u = np.exp(KAPPA_SHARE * a[:2].astype(np.float64))
    w = u / u.sum()
    phi = 1 / (1 + np.exp(-KAPPA_UL * a[2:].astype(np.float64)))
    np.testing.assert_allclose(b_u, B * w * phi, rtol=1e-15)
    np.testing.assert_allclose(b_d, B * w * (1 - phi), rtol=1e-13)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="last dimension"):
        action_to_allocation(np.zeros(5), n_loops=2, bandwidth_hz=B)
    with pytest.raises(ValueError, match="finite"):
        action_to_allocation(np.array([np.nan, 0, 0, 0]), n_loops=2, bandwidth_hz=B)
    with pytest.raises(ValueError, match="same shape"):
        allocation_to_action(np.ones(2), np.ones(3))
    with pytest.raises(ValueError, match=">= 0"):
        allocation_to_action(np.array([-1.0, 1.0]), np.ones(2))
    with pytest.raises(ValueError, match="positive"):
        allocation_to_action(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="time_fractions"):
        allocation_to_action(np.ones(2), np.ones(2), time_fractions=np.ones((2, 2)))
