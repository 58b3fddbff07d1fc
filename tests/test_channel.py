"""Channel processes (sc3env/channel.py): statistics, reciprocity, mobility, consistency."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.special

from sc3env import channel as ch
from sc3env.link import SPEED_OF_LIGHT_M_PER_S, path_loss_db_paper, path_loss_db_uma


def _params(**kw) -> ch.ChannelParams:
    base = {
        "carrier_hz": np.array([2e9, 2e9, 3.5e9]),
        "distance_m": np.array([[100.0, 500.0, 1000.0], [200.0, 500.0, 800.0]]),
        "cycle_s": np.array([0.005, 0.02, 0.01]),
        "speed_m_per_s": 1.5,
    }
    base.update(kw)
    return ch.ChannelParams(**base)


def _batch_init(params: ch.ChannelParams, m: int, seed: int = 0) -> ch.ChannelState:
    rng = np.random.default_rng(seed)
    n, u = ch.initial_sizes(params)
    return ch.initial_state_from(params, rng.standard_normal((m, n)), rng.random((m, u)))


def _trace(params: ch.ChannelParams, m: int, c: int, seed: int = 0):
    rng = np.random.default_rng(seed + 1)
    state = _batch_init(params, m, seed)
    nn, nu = params.innovation_sizes
    return state, *ch.simulate(
        params, state, rng.standard_normal((c, m, nn)), rng.random((c, m, nu))
    )


def _small_scale(params: ch.ChannelParams, gains: np.ndarray) -> np.ndarray:
    """Gains over the deterministic path gain (no shadowing in these tests)."""
    return gains / 10.0 ** (-params.static_path_loss_db / 10.0)


def test_derived_coefficients() -> None:
    p = _params()
    f_d = 1.5 * p.carrier_hz / SPEED_OF_LIGHT_M_PER_S
    np.testing.assert_allclose(p.doppler_hz, f_d)
    np.testing.assert_allclose(p.fading_coefficient, scipy.special.j0(2 * np.pi * f_d * p.cycle_s))
    assert np.all(p.shadowing_coefficient == 1.0)  # no mobility: static shadowing
    pm = _params(mobility="random_direction", shadowing_std_db=8.0)
    np.testing.assert_allclose(pm.shadowing_coefficient, np.exp(-1.5 * p.cycle_s / 50.0))
    assert _params(block_cycles=4).fading_coefficient[0] == pytest.approx(
        scipy.special.j0(2 * np.pi * f_d[0] * 0.005 * 4)
    )


@pytest.mark.parametrize("model", ["paper", "uma"])
def test_static_channel_is_path_loss(model: str) -> None:
    p = _params(path_loss_model=model)
    _, _, gains = _trace(p, 3, 5)
    ref = path_loss_db_paper if model == "paper" else path_loss_db_uma
    expected = 10.0 ** (-ref(p.carrier_hz, p.distance_m) / 10.0)
    np.testing.assert_allclose(gains, np.broadcast_to(expected, gains.shape), rtol=1e-12)


@pytest.mark.parametrize("fading", ["rayleigh", "rician"])
def test_fading_unit_mean_power(fading: str) -> None:
    p = _params(fading=fading, rician_k_db=6.0)
    _, _, gains = _trace(p, 4000, 40)
    power = _small_scale(p, gains)
    np.testing.assert_allclose(power.mean(axis=(0, 1)), 1.0, atol=0.03)


def test_rayleigh_lag1_autocorrelation_is_j0() -> None:
    p = _params(fading="rayleigh")
    rho = p.fading_coefficient
    assert np.all(rho > 0.3) and np.ptp(rho) > 0.1  # distinct coefficients per loop
    m = 20000
    state = _batch_init(p, m)
    rng = np.random.default_rng(5)
    nn, nu = p.innovation_sizes
    nxt = ch.advance(p, state, rng.standard_normal((m, nn)), rng.random((m, nu)))
    corr = np.mean(nxt.fading * state.fading.conj(), axis=0) / np.mean(
        np.abs(state.fading) ** 2, axis=0
    )
    np.testing.assert_allclose(corr.real, np.broadcast_to(rho, corr.shape), atol=0.02)
    np.testing.assert_allclose(corr.imag, 0.0, atol=0.02)
    # Over a long trace the power autocorrelation at lag 1 is J0^2 (complex Gaussian).
    _, _, gains = _trace(p, 2000, 60)
    x = _small_scale(p, gains)
    x = x - x.mean(axis=(0, 1))
    lag1 = np.mean(x[1:] * x[:-1], axis=(0, 1)) / np.mean(x * x, axis=(0, 1))
    np.testing.assert_allclose(lag1, np.broadcast_to(rho**2, lag1.shape), atol=0.03)


def test_rician_k_factor() -> None:
    k_db = 6.0
    p = _params(fading="rician", rician_k_db=k_db)
    state = _batch_init(p, 40000)
    power = _small_scale(p, ch.power_gain(p, state))
    v = power.var(axis=0)
    k_hat = ((1 - v) + np.sqrt(1 - v)) / v  # Var p = (1 + 2K)/(1 + K)^2 for unit mean
    np.testing.assert_allclose(k_hat, 10 ** (k_db / 10), rtol=0.06)


def test_shadowing_std_and_correlation() -> None:
    p = _params(shadowing_std_db=8.0)
    state = _batch_init(p, 40000)
    np.testing.assert_allclose(state.shadowing_db.std(axis=0), 8.0, rtol=0.02)
    _, _, gains = _trace(p, 50, 30)
    np.testing.assert_array_equal(gains[0], gains[-1])  # static without mobility
    # With mobility it varies slowly (Gudmundson) and keeps its std.
    pm = _params(
        shadowing_std_db=8.0, mobility="random_direction", speed_m_per_s=30.0, cell_radius_m=2000
    )
    r = pm.shadowing_coefficient
    s0 = _batch_init(pm, 20000)
    rng = np.random.default_rng(2)
    nn, nu = pm.innovation_sizes
    s1 = ch.advance(pm, s0, rng.standard_normal((20000, nn)), rng.random((20000, nu)))
    corr = np.mean(s1.shadowing_db * s0.shadowing_db, axis=0) / 64.0
    np.testing.assert_allclose(corr, np.broadcast_to(r, corr.shape), atol=0.02)
    np.testing.assert_allclose(s1.shadowing_db.std(axis=0), 8.0, rtol=0.03)


def test_tdd_reciprocal_fdd_independent() -> None:
    d = np.array([[300.0, 600.0, 900.0], [300.0, 600.0, 900.0]])
    tdd = _params(fading="rayleigh", duplex="tdd", shadowing_std_db=8.0, distance_m=d)
    _, _, g = _trace(tdd, 50, 20)
    np.testing.assert_array_equal(g[..., 0, :], g[..., 1, :])
    fdd = _params(fading="rayleigh", duplex="fdd", distance_m=d)
    _, _, g = _trace(fdd, 4000, 5)
    x = g[..., 0, :] - g[..., 0, :].mean(axis=(0, 1))
    y = g[..., 1, :] - g[..., 1, :].mean(axis=(0, 1))
    corr = np.mean(x * y, axis=(0, 1)) / np.sqrt(np.mean(x * x, (0, 1)) * np.mean(y * y, (0, 1)))
    assert np.all(np.abs(corr) < 0.05)


@pytest.mark.parametrize("model", ["random_direction", "random_waypoint"])
def test_mobility_moves_users_inside_the_annulus(model: str) -> None:
    p = _params(mobility=model, speed_m_per_s=20.0, cell_radius_m=1200.0, min_distance_m=50.0)
    s0, s1, gains = _trace(p, 200, 400)
    d0 = np.linalg.norm(s0.position_m, axis=-1)
    d1 = np.linalg.norm(s1.position_m, axis=-1)
    np.testing.assert_allclose(d0, np.broadcast_to(p.distance_m, d0.shape))
    assert np.all(d1 >= 50.0 - 1e-9) and np.all(d1 <= 1200.0 + 1e-9)
    assert np.mean(np.abs(d1 - d0)) > 10.0
    # Gains follow the path loss of the moving distances.
    np.testing.assert_allclose(
        gains[-1], 10.0 ** (-path_loss_db_paper(p.carrier_hz, d1) / 10.0), rtol=1e-12
    )


def test_block_fading_holds_within_blocks() -> None:
    p = _params(fading="rayleigh", block_cycles=4)
    _, _, g = _trace(p, 10, 16)
    # Cycles 1..16 after the initial state; updates on multiples of 4.
    for start in (3, 7, 11):
        for j in range(1, 4):
            np.testing.assert_array_equal(g[start], g[start + j])
    assert not np.array_equal(g[2], g[3])


@pytest.mark.parametrize(
    "kw",
    [
        {"fading": "rayleigh"},
        {"fading": "rician", "duplex": "tdd"},
        {"fading": "rayleigh", "shadowing_std_db": 6.0, "mobility": "random_direction"},
        {"fading": "none", "mobility": "random_waypoint", "speed_m_per_s": 10.0},
    ],
)
def test_simulate_equals_repeated_advance_and_step(kw: dict) -> None:
    p = _params(**kw)
    rng = np.random.default_rng(7)
    state = ch.initial_state(p, rng)
    nn, nu = p.innovation_sizes
    normals, uniforms = rng.standard_normal((12, nn)), rng.random((12, nu))
    final, gains = ch.simulate(p, state, normals, uniforms)
    s = state
    for t in range(12):
        s = ch.advance(p, s, normals[t], uniforms[t])
        np.testing.assert_allclose(ch.power_gain(p, s), gains[t], rtol=1e-12)
    np.testing.assert_allclose(s.fading, final.fading, rtol=1e-12)
    assert final.cycle == 12
    # step(): state + rng in, state out; the input state is not modified.
    before = state.fading.copy()
    out = ch.step(p, state, np.random.default_rng(1))
    np.testing.assert_array_equal(state.fading, before)
    assert out.cycle == 1


def test_batch_reproduces_single_envs_bitwise() -> None:
    p = _params(fading="rayleigh", shadowing_std_db=8.0, mobility="random_direction")
    rngs = [np.random.default_rng(s) for s in (1, 2, 3)]
    states = [ch.initial_state(p, r) for r in rngs]
    draws = [ch.draw_innovations(p, r, 9) for r in rngs]
    _, batch_gains = ch.simulate(
        p,
        ch.stack_states(states),
        np.stack([d[0] for d in draws], axis=1),
        np.stack([d[1] for d in draws], axis=1),
    )
    for i in range(3):
        _, g = ch.simulate(p, states[i], *draws[i])
        np.testing.assert_array_equal(batch_gains[:, i], g)


def test_bad_params_raise() -> None:
    with pytest.raises(ValueError, match="fading"):
        _params(fading="nakagami")
    with pytest.raises(ValueError, match="duplex"):
        _params(duplex="half")
    with pytest.raises(ValueError, match="distance_m"):
        _params(distance_m=np.ones((3, 3)))
    with pytest.raises(ValueError, match="block_cycles"):
        _params(block_cycles=0)
    assert math.isfinite(_params().rician_k)


@pytest.mark.parametrize("complex_drive", [False, True])
@pytest.mark.parametrize("shape", [(201, 2, 4), (30, 5, 2, 3), (9, 1, 1)])
def test_ar1_lfilter_equals_the_loop_bitwise(shape: tuple, complex_drive: bool) -> None:
    rng = np.random.default_rng(len(shape))

    def draw(s):
        x = rng.standard_normal(s)
        return x + 1j * rng.standard_normal(s) if complex_drive else x

    x0, drive = draw(shape[1:]), draw(shape)
    coef = rng.uniform(0.3, 1.0, shape[-1])
    coef[-1] = coef[0]  # shared coefficients group together
    fast = ch._ar1(x0, coef, drive.copy())  # small: through lfilter
    if complex_drive:
        ref = drive.copy()
        ch._ar1_loop(x0.view(np.float64), np.repeat(coef, 2), ref.view(np.float64))
    else:
        ref = ch._ar1_loop(x0, np.broadcast_to(coef, x0.shape), drive.copy())
    np.testing.assert_array_equal(fast, ref)


def test_tdl_backend_takes_its_fading_trace_and_draws_no_gauss_markov_normals() -> None:
    """channel_model="tdl" (no Sionna needed here): simulate uses the given diffuse gains,
    ``g = L |x|^2``, and the channel stream draws only the large scale's randomness."""
    p = _params(fading="rayleigh", channel_model="tdl", shadowing_std_db=4.0)
    gm = _params(fading="rayleigh", shadowing_std_db=4.0)
    assert p.innovation_sizes == (0, 0) and gm.innovation_sizes == (12, 0)
    state = _batch_init(p, 2)
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((5, 2, 2, 3)) + 1j * rng.standard_normal((5, 2, 2, 3))) / 2**0.5
    new, gains, parts = ch.simulate(
        p, state, np.empty((5, 2, 0)), np.empty((5, 2, 0)), parts=True, fading_trace=x
    )
    np.testing.assert_array_equal(gains, parts.large * np.abs(x) ** 2)
    assert np.array_equal(new.fading, x[-1]) and new.cycle == 5
    with pytest.raises(ValueError, match="fading_trace"):
        ch.simulate(p, state, np.empty((5, 2, 0)), np.empty((5, 2, 0)))
    for kw, field in (
        ({"channel_model": "ar1"}, "channel_model"),
        ({"channel_model": "tdl", "tdl_profile": "Z"}, "tdl_profile"),
        ({"channel_model": "tdl", "delay_spread_s": 1.0}, "delay_spread_s"),
        ({"channel_model": "tdl", "fading": "none"}, "fading"),
    ):
        with pytest.raises(ValueError, match=field):
            _params(**{"fading": "rayleigh", **kw})
