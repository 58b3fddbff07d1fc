"""The Sionna TR 38.901 TDL backend (sc3env/sionna_channel.py, ``channel_model="tdl"``).

Statistics (Jakes' correlation at lags 1-10, unit mean power), fidelity to Sionna's own
``TDL.__call__``, determinism (single == vector bit for bit, the same trace for every policy
and CSI setting, chunked == one chunk), ``check_env``, validation and the causal schemes'
Jakes law. Sionna's import (PyTorch) is paid once for the module (tens of seconds on a loaded
2-core machine); each test is then short.
"""

from __future__ import annotations

import math
import sys
import warnings
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import scipy.special

pytest.importorskip("sionna.phy", reason="the sionna extra: pip install 'sc3env[sionna]'")

from gymnasium.utils.env_checker import check_env

import sc3env  # noqa: F401  (registers the env id)
from sc3env import channel as ch
from sc3env import env as env_mod
from sc3env import sionna_channel as sc
from sc3env.env import MultiLoopEnv
from sc3env.scenario import Scenario
from sc3env.vector import MultiLoopVectorEnv

TDL = {"channel_model": "tdl"}


def _fading(n_env: int, f_d_t: float, model: str = "A", k: int = 1) -> sc.TDLFading:
    """A TDLFading of ``n_env`` envs with ``k`` loops at normalized Doppler ``f_D T``."""
    params = SimpleNamespace(
        tdl_profile=model,
        delay_spread_s=100e-9,
        n_fading_links=2,
        n_loops=k,
        doppler_hz=np.full(k, f_d_t / 0.01),
        cycle_s=np.full(k, 0.01),
    )
    f = sc.TDLFading(params, (n_env,))
    f.reset(list(range(1000, 1000 + n_env)))
    return f


def _episode_gains(env, actions=None, steps: int | None = None) -> np.ndarray:
    """True gains (UL | DL) of every step, ``(steps,) + batch + (2K,)``."""
    steps = env.unwrapped.scenario.horizon if steps is None else steps
    rng = np.random.default_rng(0)
    out = []
    for _ in range(steps):
        a = (
            np.zeros(env.action_space.shape, np.float32)
            if actions is None
            else rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        )
        _, _, _, _, info = env.step(a)
        out.append(np.concatenate([info["gain_ul"], info["gain_dl"]], axis=-1))
    return np.array(out)


# -- the profile and Sionna's own generator ------------------------------------------------
def test_profiles_are_sionnas_normalized_pdp() -> None:
    for model in ch.TDL_PROFILES:
        p = sc.tdl_profile(model, 100e-9)
        assert p.diffuse_power.sum() + p.los_power == pytest.approx(1.0, abs=1e-12)
        assert np.all(p.diffuse_power > 0) and np.all(p.tap_delay_s >= 0)  # table order
        assert p.los == (model in ("D", "E"))
    d = sc.tdl_profile("D", 100e-9)
    assert d.rician_k == pytest.approx(d.los_power / (1 - d.los_power))
    assert 10 * math.log10(d.rician_k) == pytest.approx(8.98, abs=0.05)  # tap sum, not 13.3
    a = sc.tdl_profile("A", 100e-9)
    assert abs(a.frequency_correlation(0.0)) == pytest.approx(1.0)
    # The default slice (200 kHz) is within TDL-A's coherence bandwidth at 100 ns ...
    assert 0.98 < abs(a.frequency_correlation(200e3)) < 1.0
    # ... and delays scale with the delay spread: at 10x the spread the band is selective.
    assert abs(sc.tdl_profile("A", 1e-6).frequency_correlation(200e3)) < 0.8


@pytest.mark.parametrize("model", ["A", "D"])
def test_trace_is_sionnas_tdl_call_for_the_same_uniforms(model: str) -> None:
    """TDLFading evaluates Sionna's TDL.__call__ (the tap sum) exactly, up to rounding."""
    import torch
    from sionna.phy import config
    from sionna.phy.channel.tr38901 import TDL as SionnaTDL

    n_b, n_t, fs, speed, fc = 6, 40, 100.0, 3.0, 2e9
    tdl = SionnaTDL(
        model,
        100e-9,
        carrier_frequency=fc,
        min_speed=speed,
        max_speed=speed,
        num_sinusoids=sc.NUM_SINUSOIDS,
        los_angle_of_arrival=sc.LOS_ANGLE_RAD,
        precision="double",
        device="cpu",
    )
    config.seed = 1234
    gen = config.torch_rng("cpu")
    before = gen.get_state()
    h, _ = tdl(n_b, n_t, fs)
    h_sum = h[:, 0, 0, 0, 0].sum(dim=1).numpy()  # [B, taps, T] -> the tap sum (B, T)
    gen.set_state(before)  # the same uniforms, in Sionna's order and shapes
    prof = sc.tdl_profile(model, 100e-9)
    p, s = prof.diffuse_power.size, prof.num_sinusoids
    kw = {"dtype": torch.float64, "generator": gen}
    torch.rand((n_b, 1, 1, 1, 1, 1, 1, 1), **kw)  # Doppler (min = max speed: unused)
    u_theta = torch.rand((n_b, 1, 1, 1, 1, p, 1, s), **kw).numpy().reshape(n_b, p, s)
    u_phi = torch.rand((n_b, 1, 1, 1, 1, p, 1, s), **kw).numpy().reshape(n_b, p, s)
    doppler_hz = speed * fc / 299_792_458.0
    params = SimpleNamespace(
        tdl_profile=model,
        delay_spread_s=100e-9,
        n_fading_links=1,
        n_loops=n_b,
        doppler_hz=np.full(n_b, doppler_hz),
        cycle_s=np.full(n_b, 1.0 / fs),
    )
    f = sc.TDLFading(params, ())
    f.reset([0])
    beta, phi = sc.sos_coefficients(prof, u_theta, u_phi, f._w)
    f._beta = beta.reshape(1, n_b, p * s)
    f._phi = phi.reshape(1, n_b, p * s)
    if prof.los:
        u0 = torch.rand((n_b, 1, 1, 1, 1, 1, 1), **kw).numpy().reshape(1, n_b)
        f._phi0 = u0 * 2 * math.pi - math.pi
    x, theta = f.trace(0, n_t)
    mine = math.sqrt(1 - prof.los_power) * x[:, 0, :].T
    if prof.los:
        mine = mine + math.sqrt(prof.los_power) * np.exp(1j * theta[:, 0, :].T)
    np.testing.assert_allclose(mine, h_sum, rtol=0, atol=1e-12)


# -- statistics ----------------------------------------------------------------------------
@pytest.mark.parametrize("f_d_t", [0.1, 0.05])
def test_complex_gain_has_jakes_correlation_at_lags_1_to_10(f_d_t: float) -> None:
    """E[x_{t+d} x_t*] = J0(2 pi f_D d T) within Monte Carlo error (4 s.e.), unit power; the
    AR(1) of the Gauss-Markov backend (a^d) is rejected at lag 5 by far."""
    f = _fading(300, f_d_t, k=2)  # 1200 independent series
    x, _ = f.trace(0, 60)
    x = x.reshape(60, -1)
    power = np.abs(x) ** 2
    per_series = power.mean(axis=0)
    assert per_series.mean() == pytest.approx(1.0, abs=4 * per_series.std() / 35)
    a = scipy.special.j0(2 * math.pi * f_d_t)
    for d in range(1, 11):
        prod = (x[d:] * np.conj(x[:-d])).mean(axis=0)  # per series (independent)
        se = math.hypot(prod.real.std(), prod.imag.std()) / math.sqrt(prod.size)
        jakes = scipy.special.j0(2 * math.pi * f_d_t * d)
        assert abs(prod.mean() - jakes) < 4 * se + 1e-3, (d, prod.mean(), jakes, se)
        if d == 5 and f_d_t == 0.1:
            assert abs(prod.mean() - a**d) > 0.5  # J0 = -0.30 where a^5 = 0.60


def test_small_scale_power_through_the_env_is_unit_mean_with_jakes_power_correlation() -> None:
    """Gains over the (static, unshadowed) path gain: E|h|^2 = 1, Corr(|h_t|^2, |h_{t-d}|^2)
    = J0(2 pi f_D d T)^2 up to the 20-sinusoid correction (< 0.01) and Monte Carlo error."""
    v = MultiLoopVectorEnv(num_envs=48, scenario="default", shadowing_std_db=0.0, horizon=80, **TDL)
    v.reset(seed=11)
    g = _episode_gains(v)  # (80, 48, 8)
    params = ch.ChannelParams.from_scenario(v.scenario)
    nominal = np.exp(-params.static_path_loss_db * math.log(10) / 10)
    p = (g / nominal.reshape(-1)).reshape(80, -1)
    se_mean = p.mean(axis=0).std() / math.sqrt(p.shape[1])
    assert p.mean() == pytest.approx(1.0, abs=4 * se_mean)
    fdt = np.tile(params.doppler_hz * params.cycle_s, 2)  # f_D T per link (UL | DL)
    z = p - 1.0
    for d in (1, 3, 6):
        c = (z[d:] * z[:-d]).mean(axis=0)  # per series
        for j in range(8):
            sel = c[j::8]
            target = scipy.special.j0(2 * math.pi * fdt[j] * d) ** 2
            assert abs(sel.mean() - target) < 4 * sel.std() / math.sqrt(sel.size) + 0.01


# -- determinism ---------------------------------------------------------------------------
@pytest.mark.parametrize("model", ["A", "D"])
def test_vector_env_reproduces_single_envs_bit_for_bit(model: str) -> None:
    kw = {"scenario": "default", "horizon": 60, "tdl_profile": model, **TDL}
    v = MultiLoopVectorEnv(num_envs=3, **kw)
    obs_v, _ = v.reset(seed=[5, 3, 7])
    gv = _episode_gains(v, steps=60)
    obs_v2, *_ = v.step(np.zeros(v.action_space.shape, np.float32))  # autoreset
    gv2 = _episode_gains(v, steps=5)
    for i, seed in enumerate([5, 3, 7]):
        e = MultiLoopEnv(**kw)
        obs, _ = e.reset(seed=seed)
        assert np.array_equal(obs, obs_v[i])
        assert np.array_equal(_episode_gains(e, steps=60), gv[:, i])
        obs2, _ = e.reset()  # the next episode: np_random continues, as in the vector env
        assert np.array_equal(obs2, obs_v2[i])
        assert np.array_equal(_episode_gains(e, steps=5), gv2[:, i])
    assert np.all(np.isfinite(gv)) and np.all(gv > 0)


def test_same_trace_for_every_policy_and_csi_setting_and_shared_large_scale() -> None:
    e = MultiLoopEnv(scenario="default", horizon=40, **TDL)
    e.reset(seed=21)
    g0 = _episode_gains(e)
    e.reset(seed=21)
    g1 = _episode_gains(e, actions="random")
    assert np.array_equal(g0, g1)
    d = MultiLoopEnv(scenario="default", horizon=40, csi_delay=3, csi_noise_std_db=2.0, **TDL)
    d.reset(seed=21)
    assert np.array_equal(_episode_gains(d), g0)
    # The large scale (path loss, shadowing) is the Gauss-Markov backend's for the seed: a
    # paired comparison of the backends differs only in the small-scale fading.
    gm = MultiLoopEnv(scenario="default", horizon=40)
    gm.reset(seed=21)
    e.reset(seed=21)
    large_t = e.unwrapped.csi_statistics()["large_scale_gain"]
    assert np.array_equal(gm.unwrapped.csi_statistics()["large_scale_gain"], large_t)
    assert not np.array_equal(_episode_gains(gm), g0)


def test_chunked_trace_continues_the_realization(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of 16 cycles give the one-chunk trace (each chunk restarts its phasors from
    the exact phase, so only rounding differs); the trace never repeats across chunks."""
    kw = {"scenario": "default", "horizon": 70, "tdl_profile": "D", **TDL}
    e = MultiLoopEnv(**kw)
    e.reset(seed=4)
    whole = _episode_gains(e)
    monkeypatch.setattr(env_mod, "MAX_CHUNK_CYCLES", 16)
    c = MultiLoopEnv(**kw)
    assert c.unwrapped._core.chunk_cycles == 16
    c.reset(seed=4)
    np.testing.assert_allclose(_episode_gains(c), whole, rtol=1e-9)
    assert not np.allclose(whole[:16], whole[16:32])


# -- the env contract and validation -------------------------------------------------------
@pytest.mark.parametrize(
    "kw",
    [{}, TDL, {**TDL, "tdl_profile": "E", "duplex": "tdd"}, {**TDL, "cost_mode": "dynamic"}],
)
def test_check_env_zero_warnings_for_every_backend(kw: dict) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make("sc3env/MultiLoop-v0", horizon=20, **kw)
        check_env(env.unwrapped)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"channel_model": "sionna"}, "channel_model"),
        ({"channel_model": "TDL"}, "channel_model"),
        ({**TDL, "tdl_profile": "F"}, "tdl_profile"),
        ({**TDL, "tdl_profile": "A30"}, "tdl_profile"),
        ({**TDL, "delay_spread_s": 0.0}, "delay_spread_s"),
        ({**TDL, "delay_spread_s": -1e-7}, "delay_spread_s"),
        ({**TDL, "delay_spread_s": 1e-3}, "delay_spread_s"),
        ({**TDL, "delay_spread_s": float("nan")}, "delay_spread_s"),
        ({**TDL, "delay_spread_s": True}, "delay_spread_s"),
        ({**TDL, "fading": "none"}, "fading"),
        ({**TDL, "fading_block_cycles": 2}, "fading_block_cycles"),
    ],
)
def test_invalid_backend_fields_raise_naming_the_field(kw: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        Scenario.from_name("default", **kw)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"channel_model": "sionna"}, "channel_model"),
        ({"channel_model": "tdl", "tdl_profile": "F"}, "tdl_profile"),
        ({"channel_model": "tdl", "delay_spread_s": 0.0}, "delay_spread_s"),
        ({"channel_model": "tdl", "delay_spread_s": True}, "delay_spread_s"),
        ({"channel_model": "tdl", "fading": "none"}, "fading"),
        ({"channel_model": "tdl", "fading": "rayleigh", "block_cycles": 2}, "block_cycles"),
    ],
)
def test_invalid_channel_params_raise_naming_the_field(kw: dict, field: str) -> None:
    base = {"carrier_hz": np.array([2e9]), "distance_m": np.ones((2, 1)), "cycle_s": np.ones(1)}
    with pytest.raises(ValueError, match=field):
        ch.ChannelParams(**{"fading": "rayleigh", **base, **kw})


def test_backend_sets_the_law_and_defaults_are_unchanged() -> None:
    sc_default = Scenario.from_name("default")
    assert sc_default.channel_model == "gauss_markov"
    p = ch.ChannelParams.from_scenario(sc_default.replace(**TDL, tdl_profile="D"))
    assert p.fading == "rician"
    assert p.rician_k == pytest.approx(sc.tdl_profile("D", 100e-9).rician_k)
    assert p.innovation_sizes[0] == 0  # no Gauss-Markov draws (static shadowing)
    gm = ch.ChannelParams.from_scenario(sc_default)
    assert gm.innovation_sizes[0] == 2 * 2 * 4
    with pytest.raises(ValueError, match="tdl"):  # the Gauss-Markov path refuses a trace
        ch.simulate(
            gm,
            ch.initial_state(gm, np.random.default_rng(0)),
            np.zeros((2, 16)),
            np.zeros((2, 0)),
            fading_trace=np.zeros((2, 2, 4), complex),
        )


def test_missing_sionna_gives_an_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "sionna.phy.channel.tr38901", None)
    with pytest.raises(ImportError, match=r"pip install 'sc3env\[sionna\]'"):
        sc._sionna_tdl()


# -- causal schemes ------------------------------------------------------------------------
def test_causal_schemes_use_jakes_at_the_actual_lag() -> None:
    from baselines.causal import Predictive, Stochastic

    env = MultiLoopEnv(scenario="default", horizon=12, csi_delay=3, **TDL)
    known = Predictive(env, statistics="known")
    est = Predictive(env, statistics="estimated")
    env.reset(seed=2)
    fdt = env.unwrapped.csi_statistics()["normalized_doppler"]
    x = np.tile(2 * math.pi * fdt, 2)[None]
    a = scipy.special.j0(x)
    d = np.full_like(a, 3.0)
    rho, los = known._jakes_correlation(a, d)
    np.testing.assert_allclose(rho, scipy.special.j0(3 * x), rtol=1e-12)
    np.testing.assert_allclose(los, np.cos(0.7 * 3 * x), rtol=1e-12)
    rho_est, _ = est._jakes_correlation(a, d)  # main-lobe inverse of a = J0(x)
    np.testing.assert_allclose(rho_est, scipy.special.j0(3 * x), atol=1e-4)
    for scheme in (known, Stochastic(env, statistics="known")):
        obs, _ = env.reset(seed=2)
        total = 0.0
        for _ in range(12):
            action, _ = scheme.predict(obs)
            obs, r, _, _, info = env.step(action)
            total += r
        assert math.isfinite(total) and np.all(np.isfinite(info["excess_cost"]))


def test_csi_study_gains_a_row_per_backend(tmp_path) -> None:
    from evaluation.csi_study import run

    res = run(
        tmp_path,
        seeds=(3,),
        delays=(0, 2),
        speeds=(1.5,),
        schemes=("JointOptimal", "Predictive"),
        statistics="known",
        env_overrides={"horizon": 6},
        channel_models=("gauss_markov", "tdl"),
    )
    assert len(res["rows"]) == 2 * 2 * 2
    by = {(r["channel_model"], r["scheme"], r["csi_delay"]): r["mean"] for r in res["summary"]}
    for model in ("gauss_markov", "tdl"):  # the oracle ignores CSI: the same at every delay
        assert by[(model, "JointOptimal", 0)] == by[(model, "JointOptimal", 2)]
        assert math.isfinite(by[(model, "Predictive", 2)])
    assert by[("tdl", "JointOptimal", 0)] != by[("gauss_markov", "JointOptimal", 0)]
    with pytest.raises(ValueError, match="channel_models"):
        run(tmp_path, channel_models=("sionna",))
