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
