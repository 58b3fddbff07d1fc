"""The agents trained for issue 12 (delayed CSI) and issue 15 (vehicular, dynamic mode):
they load, reproduce their recorded actions bitwise and deploy on their env with
``TrainedAgent.for_env``; the opt-in quantile floors of ``agents/structured.py`` read only
the observation and the static configuration."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sc3env  # noqa: F401
from agents import load_agent
from agents.structured import RequirementMap
from sc3env.observation import decode_gains

TRAINED = Path(__file__).parents[1] / "agents" / "trained"
DELAY1 = TRAINED / "ppo_default_delay1"
VEHICULAR = TRAINED / "ppo_vehicular_dynamic"


def _reference(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    with np.load(folder / "reference_actions.npz", allow_pickle=False) as ref:
        return ref["observations"], ref["actions"]


@pytest.mark.parametrize("folder", [DELAY1, VEHICULAR], ids=lambda p: p.name)
def test_agent_reproduces_its_reference_actions(folder: Path) -> None:
    if not folder.exists():
        pytest.skip(f"{folder.name} not shipped")
    obs, actions = _reference(folder)
    agent = load_agent(folder)
    got, _ = agent.predict(obs, deterministic=True)
    np.testing.assert_array_equal(got, actions)
    # Deployed on its own env (for_env rebuilds the map from the static scenario): the same.
    env = gym.make("sc3env/MultiLoop-v0", **agent.env_kwargs)
    deployed = agent.for_env(env)
    again, _ = deployed.predict(obs[:64], deterministic=True)
    np.testing.assert_array_equal(again, actions[:64])


def test_delay_agent_is_deployable_on_the_delayed_env() -> None:
    if not DELAY1.exists():
        pytest.skip("ppo_default_delay1 not shipped")
    agent = load_agent(DELAY1)
    assert agent.env_kwargs["csi_delay"] == 1
    assert agent.structure is not None and agent.structure.floor_gain == "quantile"
    env = gym.make("sc3env/MultiLoop-v0", scenario="default", csi_delay=1, csi_history=16)
    deployed = agent.for_env(env)
    obs, _ = env.reset(seed=3_000_000)
    for _ in range(20):
        action, _ = deployed.predict(obs, deterministic=True)
        assert env.action_space.contains(action)
        obs, reward, terminated, _, _ = env.step(action)
        assert np.isfinite(reward) and not terminated


def test_quantile_floors_never_read_the_true_channel() -> None:
    # The map is a function of the observation and the static scenario: one built on
    # another env of the scenario, in another channel state, maps this observation the same.
    env = gym.make("sc3env/MultiLoop-v0", scenario="default", csi_delay=1, csi_history=4)
    rmap = RequirementMap.from_env(env, floor_gain="quantile")
    obs, _ = env.reset(seed=5)
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample())
    a = np.linspace(-1, 1, 2 * rmap.k)
    first = rmap.env_action(rmap.plan(obs), a)
    other = gym.make("sc3env/MultiLoop-v0", scenario="default", csi_delay=1, csi_history=4)
    other.reset(seed=99)
    twin = RequirementMap.from_env(other, floor_gain="quantile")
    np.testing.assert_array_equal(twin.env_action(twin.plan(obs), a), first)
    # The floors follow the policy's quantile: a lower quantile never gets less bandwidth
    # for the loop's floor.
    plan = rmap.plan(obs)
    lo = rmap.quantile_gains(plan.law, np.full((1, rmap.k), 1e-3))
    hi = rmap.quantile_gains(plan.law, np.full((1, rmap.k), 0.5))
    assert np.all(lo <= hi)
    assert rmap.n_features == 3 * rmap.k + 1


def test_quantile_option_is_opt_in() -> None:
    from agents.structured import STRUCTURE_DEFAULTS

    assert STRUCTURE_DEFAULTS["floor_gain"] == "observed"
    env = gym.make("sc3env/MultiLoop-v0", scenario="default")
    assert RequirementMap.from_env(env).n_features == 2 * 4 + 1
    with pytest.raises(ValueError, match="ul_residual"):
        RequirementMap.from_env(env, floor_gain="quantile", ul_residual=0.5)


def test_gain_prior_weight_and_quantile_scaling() -> None:
    env = gym.make("sc3env/MultiLoop-v0", scenario="default", csi_delay=1, csi_history=4)
    obs, _ = env.reset(seed=7)
    for _ in range(6):
        obs, *_ = env.step(env.action_space.sample())
    obs = obs[None]
    free = RequirementMap.from_env(env, floor_gain="quantile", gain_prior_weight=0.0)
    prior = RequirementMap.from_env(env, floor_gain="quantile")  # weight 2, the default
    k, col = free.k, free.channel["history_col"]
    # Without the prior, L is the mean observed power of the window: the shown CSI and the
    # 4 history rows, decoded from the observation.
    rows = [obs[:, : 2 * k]] + [obs[:, col + 2 * k * j : col + 2 * k * (j + 1)] for j in range(4)]
    powers = [decode_gains(r, free.center_db) for r in rows]
    l_free = free.plan(obs).law[0]
    np.testing.assert_allclose(l_free, np.mean(powers, axis=0), rtol=1e-12)
    # With it, L lies between that mean and the nominal path gain (weights 5 and 2).
    nominal = np.asarray(free.channel["nominal_gain"])[None]
    np.testing.assert_allclose(prior.plan(obs).law[0], (5 * l_free + 2 * nominal) / 7, rtol=1e-12)
    # Penalty scaling: the same action gives a larger-penalty loop a lower quantile.
    scaled = RequirementMap.from_env(env, floor_gain="quantile", quantile_scaling="penalty")
    a = np.zeros((1, k))
    q, q0 = scaled.quantiles(a)[0], free.quantiles(a)[0]
    pen = scaled.penalty
    np.testing.assert_allclose(q, np.minimum(q0 * pen.mean() / pen, scaled.quantile_range[1]))
    assert np.all(np.diff(q[np.argsort(pen)]) <= 0)
    assert np.all(scaled.quantiles(np.ones((1, k))) <= scaled.quantile_range[1])
    with pytest.raises(ValueError, match="gain_prior_weight"):
        RequirementMap.from_env(env, floor_gain="quantile", gain_prior_weight=-1.0)
    with pytest.raises(ValueError, match="quantile_scaling"):
        RequirementMap.from_env(env, floor_gain="quantile", quantile_scaling="loud")


def _episode_reference(observations: list[np.ndarray], k: int, col: int, w: int, center: float):
    """Independent reference of the episode estimate of L (prior weight 0): every cycle any
    observation has shown (the shown CSI at index t - 1 and the history rows at t - 1 - j,
    delay 1), each counted once, then the mean of their decoded powers."""
    seen: dict[int, np.ndarray] = {}
    for t, obs in enumerate(observations):
        rows = [obs[: 2 * k]] + [obs[col + 2 * k * j : col + 2 * k * (j + 1)] for j in range(w)]
        for j, r in enumerate(rows):
            seen.setdefault(t - 1 - j, decode_gains(r, center))
    return np.mean(list(seen.values()), axis=0)


def test_episode_estimate_of_the_large_scale_gain() -> None:
    from agents.structured import EpisodeTracker, RequirementWrapper

    kw = {"scenario": "default", "csi_delay": 1, "csi_history": 4}
    env = gym.make("sc3env/MultiLoop-v0", **kw)
    opts = {"floor_gain": "quantile", "gain_prior_weight": 0.0, "large_scale": "episode"}
    rmap = RequirementMap.from_env(env, **opts)
    window = RequirementMap.from_env(env, floor_gain="quantile", gain_prior_weight=0.0)
    tracker = EpisodeTracker(rmap)
    k, col = rmap.k, rmap.channel["history_col"]
    obs, _ = env.reset(seed=11)
    seen = [obs]
    large = tracker.update(obs, np.array([True]))
    # At an episode's first step the episode estimate is the window estimate, bitwise.
    np.testing.assert_array_equal(rmap.plan(obs, large).law[0], window.plan(obs).law[0])
    rng = np.random.default_rng(0)
    for _ in range(30):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        seen.append(obs)
        large = tracker.update(obs, np.array([False]))
    ref = _episode_reference(seen, k, col, 4, rmap.center_db)
    np.testing.assert_allclose(large[0], ref, rtol=1e-12)
    # 35 cycles seen now against the window's 5: the estimates differ.
    assert not np.allclose(large[0], window.plan(obs).law[0][0], rtol=1e-3, atol=0.0)
    # A peek at a further observation leaves the state alone; episode_start starts afresh.
    state = [a.copy() for a in tracker._state]
    peeked = tracker.peek(seen[3], 0)
    assert not np.array_equal(peeked, large)
    for a, b in zip(tracker._state, state, strict=True):
        np.testing.assert_array_equal(a, b)
    o2 = obs[None]
    np.testing.assert_array_equal(
        tracker.update(obs, np.array([True])),
        window.window_large_scale(o2, rmap.observed_gains(o2)),
    )
    # The wrapper (training, one env) tracks the same estimate over its episode.
    wrapped = RequirementWrapper(gym.make("sc3env/MultiLoop-v0", **kw), **opts)
    wrapped.reset(seed=11)
    raw_seen = [wrapped._plan.obs[0]]
    for _ in range(30):
        wrapped.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        raw_seen.append(wrapped._plan.obs[0])
    ref = _episode_reference(raw_seen, k, col, 4, rmap.center_db)
    np.testing.assert_allclose(wrapped._plan.law[0][0], ref, rtol=1e-12)
    with pytest.raises(ValueError, match="large_scale"):
        RequirementMap.from_env(env, floor_gain="quantile", large_scale="forever")
    with pytest.raises(ValueError, match="floor_gain"):
        RequirementMap.from_env(env, large_scale="episode")


def test_episode_estimate_in_training_and_deployment_agree() -> None:
    """The vector wrapper (training, auto-reset across episodes) and a loaded agent's
    ``predict`` (deployment, reset by ``episode_start``) see the same policy observations."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.loading import TrainedAgent
    from agents.structured import RequirementVecEnv

    kw = {"scenario": "default", "csi_delay": 1, "csi_history": 4, "horizon": 7}
    opts = {"floor_gain": "quantile", "gain_prior_weight": 0.0, "large_scale": "episode"}
    venv = DummyVecEnv([lambda: gym.make("sc3env/MultiLoop-v0", **kw) for _ in range(2)])
    venv.seed(3)
    rmap = RequirementMap.from_env(venv.envs[0], **opts)
    wrapped = RequirementVecEnv(venv, rmap)
    model = PPO("MlpPolicy", wrapped, n_steps=8, batch_size=8, seed=0, device="cpu")
    config = {
        "env_kwargs": kw,
        "hyperparams": {"structure": "requirement", "structure_kwargs": opts},
    }
    agent = TrainedAgent(model=model, config=config, structure=rmap)
    pobs = wrapped.reset()
    start = np.ones(2, dtype=bool)
    rng = np.random.default_rng(1)
    for _ in range(16):  # two episodes and a bit, with the terminal observations
        raw_obs = wrapped._plan.obs
        # Deployment's features from the same raw observations and episode starts.
        large = agent._tracker.update(raw_obs, start)
        np.testing.assert_array_equal(rmap.observe(rmap.plan(raw_obs, large)), pobs)
        a = rng.uniform(-1, 1, (2, 2 * rmap.k)).astype(np.float32)
        pobs, _, dones, infos = wrapped.step(a)
        start = np.asarray(dones, dtype=bool)
        for i in np.flatnonzero(dones):
            term_raw = infos[i]["terminal_observation"]
            assert term_raw.shape == pobs[i].shape
    assert agent._tracker._state is not None
