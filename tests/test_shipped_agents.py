"""The agents shipped in agents/trained load, run on the env they were trained on, and act
deterministically (evaluate.py and `make run` rely on them without training)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sc3env  # noqa: F401
from agents import load_agent

SHIPPED = sorted(
    p.parent for p in (Path(__file__).parents[1] / "agents" / "trained").glob("*/config.json")
)


def test_both_modes_are_shipped() -> None:
    names = {p.name for p in SHIPPED}
    assert {"ppo_default_stationary", "ppo_default_dynamic"} <= names


@pytest.mark.parametrize("folder", SHIPPED, ids=lambda p: p.name)
def test_shipped_agent_acts_on_its_env(folder: Path) -> None:
    agent = load_agent(folder)
    env = gym.make("sc3env/MultiLoop-v0", **agent.env_kwargs)
    assert agent.observation_shape == env.observation_space.shape
    obs, _ = env.reset(seed=123)
    for _ in range(10):
        action, _ = agent.predict(obs, deterministic=True)
        again, _ = agent.predict(obs, deterministic=True)
        np.testing.assert_array_equal(action, again)
        assert env.action_space.contains(action)
        obs, reward, terminated, _, info = env.step(action)
        assert np.isfinite(reward) and not terminated
    # A trained scheduler keeps every loop of the default cell stable on an ordinary trace.
    assert np.all(info["stable"])


@pytest.mark.parametrize("folder", SHIPPED, ids=lambda p: p.name)
def test_shipped_agent_is_in_the_safe_format(folder: Path) -> None:
    # Loading reads JSON and safetensors only: no pickle ships with the agent's safe files.
    from agents.storage import AGENT_FORMAT, SAFE_FILES, verify_manifest

    manifest = verify_manifest(folder, SAFE_FILES)
    assert manifest["format"] == AGENT_FORMAT
    assert not (folder / "vecnormalize.pkl").exists()
    assert load_agent(folder).obs_rms is not None  # normalized in training: statistics kept


@pytest.mark.parametrize("folder", SHIPPED, ids=lambda p: p.name)
def test_shipped_agent_reproduces_the_pickle_based_actions(folder: Path) -> None:
    # reference_actions.npz: observations and the actions of the old pickle-based load
    # (SB3 model.zip + vecnormalize.pkl), recorded when the agent was converted.
    with np.load(folder / "reference_actions.npz", allow_pickle=False) as ref:
        obs, actions = ref["observations"], ref["actions"]
    assert obs.shape[0] >= 500 and np.ptp(actions) > 0.1  # a real, varied reference
    agent = load_agent(folder)
    got, _ = agent.predict(obs, deterministic=True)
    np.testing.assert_array_equal(got, actions)
    one, _ = agent.predict(obs[7], deterministic=True)
    np.testing.assert_allclose(one, actions[7], atol=1e-6)  # one row: BLAS rounding only
    # The trusted path (SB3's model.zip, kept for it) agrees with the safe one.
    trusted, _ = load_agent(folder, trusted=True).predict(obs[:64], deterministic=True)
    np.testing.assert_array_equal(trusted, actions[:64])
