"""Causal MPC on predicted channels (baselines/causal_mpc.py).

Checked against: the Predictive scheme (H = 1 is its myopic allocation), the Gauss-Markov
predictor in closed form (the window's gains), an env whose realized channel is scrambled
after the observation is formed (it must not move), and the clairvoyant bound.
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest

from baselines.causal import Predictive
from baselines.causal_mpc import PredictiveMPC, PredictiveMPC5
from baselines.schemes import SCHEMES
from baselines.sequential import MPC, Clairvoyant
from sc3env import ENV_ID
from sc3env.rollout import run_episode

KW = {"scenario": "vehicular", "cost_mode": "dynamic", "csi_delay": 1, "horizon": 20}


def test_horizon_one_is_the_predictive_myopic_allocation() -> None:
    pred = run_episode(Predictive, KW, 5)
    m1 = run_episode(lambda env: PredictiveMPC(env, horizon=1), KW, 5)
    assert m1.summed_excess_cost == pytest.approx(pred.summed_excess_cost, rel=1e-5)
    np.testing.assert_allclose(m1.bandwidth_ul_hz, pred.bandwidth_ul_hz, rtol=1e-3)
    np.testing.assert_allclose(m1.bandwidth_dl_hz, pred.bandwidth_dl_hz, rtol=1e-3)


def test_window_holds_the_gauss_markov_prediction_at_growing_lags() -> None:
    env = gym.make(ENV_ID, **{**KW, "scenario": "default", "csi_delay": 2})
    pol = PredictiveMPC(env, statistics="known", horizon=4)
    obs, _ = env.reset(seed=3)
    for _ in range(3):
        obs = env.step(pol.predict(obs)[0])[0]
    obs2 = np.atleast_2d(obs)
    age = pol._update(obs2, np.array([False]))
    win = pol.window(obs2, age)
    assert win.n_cycles == 4
    stats = env.unwrapped.csi_statistics()
    lg, a = stats["large_scale_gain"], np.tile(stats["fading_coefficient"], 2)
    y = 10.0 ** ((obs[:8].astype(np.float64) * 50.0 + env.unwrapped.gain_center_db) / 10.0)
    loops = env.unwrapped.loops
    p_over_n = np.array([lp.power_ul_w / lp.noise_w_per_hz for lp in loops])
    for j in range(4):
        a2 = a ** (2 * (age[0] + j))
        g = lg * (a2 * y / lg + 1.0 - a2)
        np.testing.assert_allclose(win.c_ul_hz[j], p_over_n * g[:4], rtol=1e-10)
    # The prediction relaxes toward the mean power as the lag grows.
    dist = [np.abs(win.c_ul_hz[j] / p_over_n - lg[:4]).sum() for j in range(4)]
    assert all(d1 <= d0 + 1e-12 for d0, d1 in itertools.pairwise(dist))
    # Its entropy start is the observation's, not the env's true state (equal here to 4 digits
    # only: the observation is float32).
    nv = np.array([lp.noise_entropy_power for lp in loops])
    truth = np.maximum(env.unwrapped.entropy_state / nv, 1.0)
    np.testing.assert_allclose(win.entropy_ratio0, truth, rtol=1e-4)


def test_never_reads_the_realized_channel() -> None:
    kw = {**KW, "horizon": 8}
    env_a, env_b = gym.make(ENV_ID, **kw), gym.make(ENV_ID, **kw)
    pol_a, pol_b = PredictiveMPC(env_a, horizon=2), PredictiveMPC(env_b, horizon=2)
    obs_a, _ = env_a.reset(seed=9)
    obs_b, _ = env_b.reset(seed=9)
    rng = np.random.default_rng(0)
    for t in range(6):
        start = np.array([t == 0])
        act_a, _ = pol_a.predict(obs_a, episode_start=start)
        core = env_b.unwrapped._core
        saved = {"_gains": core._gains, "_snr": core._snr}
        core._gains = core._gains * rng.uniform(0.01, 100.0, core._gains.shape)
        core._snr = core._snr * rng.uniform(0.01, 100.0, core._snr.shape)
        act_b, _ = pol_b.predict(obs_b, episode_start=start)
        for key, val in saved.items():
            setattr(core, key, val)
        np.testing.assert_array_equal(act_a, act_b)
        obs_a, obs_b = env_a.step(act_a)[0], env_b.step(act_b)[0]
    assert PredictiveMPC5.privileged is False and SCHEMES["PredictiveMPC-H5"] is PredictiveMPC5


def test_above_the_bound_and_no_better_than_perfect_lookahead_by_much() -> None:
    seed = 12
    holder: dict[str, Clairvoyant] = {}

    def clair(env):
        holder["p"] = Clairvoyant(env)
        return holder["p"]

    run_episode(clair, KW, seed)
    bound = holder["p"].last_bound.bound
    causal = run_episode(lambda env: PredictiveMPC(env, horizon=3), KW, seed).summed_excess_cost
    oracle = run_episode(lambda env: MPC(env, horizon=3), KW, seed).summed_excess_cost
    assert bound <= causal * (1 + 1e-9)
    assert bound <= oracle * (1 + 1e-9)
    # Stale, predicted channels cannot plan better than the true ones (up to solver noise).
    assert oracle <= causal * (1 + 1e-3)


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="horizon"):
        PredictiveMPC(gym.make(ENV_ID, **KW), horizon=0)
    with pytest.raises(ValueError, match="dynamic"):
        PredictiveMPC(gym.make(ENV_ID, csi_delay=1))
