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
    p.parent for p in (Path(__file__).parents[1] / "agents" / "trained").glob("*/model.zip")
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
