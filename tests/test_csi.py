"""Imperfect CSI (docs/csi.md): delayed, estimated and noisy observations on unchanged
channels; the CSI observation blocks; the fading process's correlation."""

from __future__ import annotations

import hashlib
import math

import gymnasium as gym
import numpy as np
import pytest

import sc3env
from sc3env import ENV_ID
from sc3env import channel as ch
from sc3env.env import GAIN_SPAN_DB, MAX_CSI_DELAY

CSI_SETTINGS = [
    {},
    {"csi_delay": 1},
    {"csi_delay": 4},
    {"csi_delay": 16},
    {"csi_noise_std_db": 3.0},
    {"csi_estimation_nmse": 0.2},
    {"csi_history": 4},
    {"csi_delay": 2, "csi_noise_std_db": 1.0, "csi_estimation_nmse": 0.05, "csi_history": 2},
    {"csi_age_feature": True},
]


def _trace(kw: dict, seed: int, steps: int, actions: np.ndarray | None = None) -> dict:
    """True gains (as compare's ``trace_sha`` hashes them), infos and observations."""
    env = gym.make(ENV_ID, **kw)
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    gains, infos, seen = [], [], [obs]
    g0 = u._core._gains[0].copy()  # the initial state's cycle (shown first with delay)
    for t in range(steps):
        gains.append(np.concatenate([u.current_gain_ul, u.current_gain_dl]).astype(np.float64))
        a = actions[t] if actions is not None else env.action_space.sample() * 0.0
        obs, _, _, _, info = env.step(a)
        infos.append(info)
        seen.append(obs)
    sha = hashlib.sha256(np.stack(gains).tobytes()).hexdigest()[:16]
    return {"gains": np.stack(gains), "sha": sha, "info": infos, "obs": seen, "g0": g0, "env": env}


@pytest.mark.parametrize("scenario", ["default", "dense"])
def test_channel_and_costs_identical_across_csi_settings(scenario: str) -> None:
    base_env = gym.make(ENV_ID, scenario=scenario)
    actions = np.random.default_rng(1).uniform(-1, 1, (40, *base_env.action_space.shape))
    for seed in (0, 7):
        ref = _trace({"scenario": scenario}, seed, 40, actions)
        for kw in CSI_SETTINGS[1:]:
            other = _trace({"scenario": scenario, **kw}, seed, 40, actions)
            assert other["sha"] == ref["sha"], kw
            for ia, ib in zip(ref["info"], other["info"], strict=True):
                assert ia.keys() == ib.keys()
                for key in ia:
                    np.testing.assert_array_equal(ia[key], ib[key], err_msg=f"{kw} {key}")
        # Cost modes and time control change neither the channel nor (given D) anything seen.
        for kw in (
            {"cost_mode": "dynamic"},
            {"time_control": "action"},
            {"cost_mode": "dynamic", "csi_delay": 3, "csi_noise_std_db": 2.0},
        ):
            other = _trace({"scenario": scenario, **kw}, seed, 40)
            assert other["sha"] == ref["sha"], kw


def test_default_observation_is_todays_and_csi_blocks_are_opt_in() -> None:
    k = 4
    assert gym.make(ENV_ID).observation_space.shape == (9 * k,)
    assert gym.make(ENV_ID, cost_mode="dynamic").observation_space.shape == (10 * k,)
    assert gym.make(ENV_ID, csi_delay=1).observation_space.shape == (10 * k,)
    assert gym.make(ENV_ID, csi_delay=1, csi_age_feature=False).observation_space.shape == (9 * k,)
    assert gym.make(ENV_ID, csi_history=3).observation_space.shape == (10 * k + 6 * k,)
    assert gym.make(
        ENV_ID, cost_mode="dynamic", csi_estimation_nmse=0.1
    ).observation_space.shape == (11 * k,)
    # Opting out gives the first 9K entries exactly as with the feature on.
    a = _trace({"csi_delay": 2}, 3, 10)
    b = _trace({"csi_delay": 2, "csi_age_feature": False}, 3, 10)
    for x, y in zip(a["obs"], b["obs"], strict=True):
        np.testing.assert_array_equal(x[: 9 * k], y)


def _normalized(g: np.ndarray, center_db: float) -> np.ndarray:
    x = (10.0 * np.log10(g) - center_db) / GAIN_SPAN_DB
    return np.clip(x, -1.0, 1.0).astype(np.float32)


@pytest.mark.parametrize("delay", [0, 1, 3, 16])
def test_delayed_csi_shows_the_cycle_d_before_with_its_age(
    delay: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Short chunks: observations and histories cross chunk boundaries.
    monkeypatch.setattr(sc3env.env, "MAX_CHUNK_CYCLES", 7)
    k, w, steps = 4, 3, 45
    kw = {"csi_delay": delay, "csi_history": w, "horizon": 60, "csi_age_feature": True}
    tr = _trace(kw, 5, steps)
    center = tr["env"].unwrapped.gain_center_db
    cycles = np.concatenate([tr["g0"][None], tr["gains"]])  # cycle c = row c
    n_base = 9 * k
    for t, obs in enumerate(tr["obs"][:steps]):
        shown = max(t + 1 - delay, 0)
        np.testing.assert_array_equal(obs[: 2 * k], _normalized(cycles[shown], center))
        age = obs[n_base : n_base + k]
        np.testing.assert_array_equal(age, np.float32(min(delay, t + 1) / MAX_CSI_DELAY))
        for j in range(1, w + 1):
            block = obs[n_base + k + 2 * k * (j - 1) : n_base + k + 2 * k * j]
            np.testing.assert_array_equal(block, _normalized(cycles[max(shown - j, 0)], center))


def test_estimation_error_is_an_mmse_estimate() -> None:
    """``xhat`` with ``E|xhat|^2 = 1 - e`` and, jointly Gaussian with ``x``,
    ``E[|x|^2 |xhat|^2] = (1 - e) + (1 - e)^2``; independent error ``x - xhat``."""
    params = ch.ChannelParams(
        carrier_hz=np.full(1, 2e9), distance_m=np.full((2, 1), 100.0), cycle_s=np.full(1, 1e-2)
    )
    params = ch.ChannelParams(**{**params.__dict__, "fading": "rayleigh"})
    rng = np.random.default_rng(0)
    n = 400_000
    x = (rng.standard_normal((n, 2, 1)) + 1j * rng.standard_normal((n, 2, 1))) * math.sqrt(0.5)
    for e in (0.05, 0.3):
        z = rng.standard_normal((n, 4))
        p_hat = ch.estimated_power(params, np.ones((n, 2, 1)), x, np.zeros((2, 1)), z, e)
        p = np.abs(x) ** 2
        assert abs(p_hat.mean() - (1 - e)) < 0.01
        assert abs((p * p_hat).mean() - ((1 - e) + (1 - e) ** 2)) < 0.02
        # The conditional mean of the true power given the estimate is |xhat|^2 + e.
        slope = np.cov(p.ravel(), p_hat.ravel())[0, 1] / p_hat.var()
        assert abs(slope - 1.0) < 0.02


def test_estimation_error_changes_only_the_observation() -> None:
    ref = _trace({"fading": "rician"}, 2, 30)
    est = _trace({"fading": "rician", "csi_estimation_nmse": 0.3}, 2, 30)
    assert est["sha"] == ref["sha"]
    k = 4
    diff = [
        np.abs(a[: 2 * k] - b[: 2 * k]).max() for a, b in zip(ref["obs"], est["obs"], strict=True)
    ]
    assert max(diff) > 1e-3  # the estimate differs from the truth
    # Reproducible: the same seed gives the same estimates.
    again = _trace({"fading": "rician", "csi_estimation_nmse": 0.3}, 2, 30)
    for a, b in zip(est["obs"], again["obs"], strict=True):
        np.testing.assert_array_equal(a, b)


def test_noisy_csi_statistics_over_a_long_trace() -> None:
    k = 4
    kw = {"horizon": 3000, "shadowing_std_db": 0.0}
    ref = _trace(kw, 11, 3000)
    noisy = _trace({**kw, "csi_noise_std_db": 3.0}, 11, 3000)
    assert noisy["sha"] == ref["sha"]
    d = np.stack([a[: 2 * k] - b[: 2 * k] for a, b in zip(noisy["obs"], ref["obs"], strict=True)])
    d = d[np.abs(np.stack([b[: 2 * k] for b in ref["obs"]])) < 0.9] * GAIN_SPAN_DB
    assert abs(d.std() - 3.0) < 0.1 and abs(d.mean()) < 0.1


def test_known_statistics_are_the_large_scale_gain_of_the_shown_cycle() -> None:
    # Without fading the gain is the large-scale gain: the statistics equal the shown cycle's.
    kw = {"fading": "none", "mobility": True, "shadowing_std_db": 6.0, "csi_delay": 2}
    env = gym.make(ENV_ID, **kw)
    env.reset(seed=4)
    cycles = [env.unwrapped._core._gains[0].copy()]
    stats = []
    for _ in range(20):
        stats.append(env.unwrapped.csi_statistics()["large_scale_gain"])
        cycles.append(
            np.concatenate([env.unwrapped.current_gain_ul, env.unwrapped.current_gain_dl])
        )
        env.step(env.action_space.sample())
    for t, s in enumerate(stats):
        np.testing.assert_allclose(s, cycles[max(t + 1 - 2, 0)], rtol=1e-12)
    info = env.unwrapped.csi_statistics()
    assert info["csi_delay"] == 2 and info["fading"] == "none"


def test_vector_env_equals_single_envs_with_csi() -> None:
    kw = {
        "csi_delay": 3,
        "csi_noise_std_db": 2.0,
        "csi_estimation_nmse": 0.1,
        "csi_history": 2,
        "mobility": True,
        "horizon": 12,
    }
    seeds = [3, 1, 4]
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", **kw)
    singles = [gym.make(ENV_ID, **kw) for _ in seeds]
    vobs, _ = venv.reset(seed=seeds)
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(vobs[i], env.reset(seed=seeds[i])[0])
    vstats = venv.unwrapped.csi_statistics()["large_scale_gain"]
    rng = np.random.default_rng(0)
    done = False
    for _ in range(30):
        actions = rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
        vobs, vrew, _, vtrunc, _ = venv.step(actions)
        for i, env in enumerate(singles):
            if done:  # NEXT_STEP autoreset after the horizon
                obs = env.reset()[0]
            else:
                obs, rew, _, _, _ = env.step(actions[i])
                assert vrew[i] == rew
            np.testing.assert_array_equal(vobs[i], obs)
        done = bool(vtrunc[0])
    assert vstats.shape == (3, 8)


def test_bad_csi_settings_raise() -> None:
    with pytest.raises(ValueError, match="csi_delay must be an integer in"):
        gym.make(ENV_ID, csi_delay=17)
    with pytest.raises(ValueError, match="csi_history"):
        gym.make(ENV_ID, csi_history=-1)
    with pytest.raises(ValueError, match="csi_estimation_nmse"):
        gym.make(ENV_ID, csi_estimation_nmse=1.0)
    with pytest.raises(ValueError, match="needs small-scale fading"):
        gym.make(ENV_ID, fading="none", csi_estimation_nmse=0.1)
    with pytest.raises(ValueError, match="csi_age_feature"):
        gym.make(ENV_ID, csi_age_feature="yes")


@pytest.mark.parametrize("lag", [1, 3, 10])
def test_fading_power_correlation_at_lag_d_is_a_to_the_2d(lag: int) -> None:
    """Gauss-Markov with Jakes' one-lag coefficient: power correlation ``a^(2d)`` at lag
    ``d`` (not ``J0(2 pi f_D d T)^2``)."""
    params = ch.ChannelParams(
        carrier_hz=np.full(8, 2e9),
        distance_m=np.full((2, 8), 100.0),
        cycle_s=np.full(8, 1e-2),
        fading="rayleigh",
        speed_m_per_s=1.5,
    )
    rng = np.random.default_rng(lag)
    state = ch.initial_state(params, rng)
    normals, uniforms = ch.draw_innovations(params, rng, 60_000)
    _, gains = ch.simulate(params, state, normals, uniforms)
    p = gains.reshape(gains.shape[0], -1)
    a = float(params.cycle_fading_coefficient[0])
    corr = np.mean([np.corrcoef(p[:-lag, j], p[lag:, j])[0, 1] for j in range(p.shape[1])])
    assert abs(corr - a ** (2 * lag)) < 0.02
    jakes = float(__import__("scipy").special.j0(2 * math.pi * params.doppler_hz[0] * lag * 1e-2))
    if lag > 1:
        assert abs(corr - jakes**2) > 0.05  # the two laws differ: this test can tell
