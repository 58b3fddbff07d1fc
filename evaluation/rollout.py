"""Re-export of :mod:`sc3env.rollout` (its home below the agents; this name is a contract)."""

from sc3env.rollout import ENV_ID, EpisodeResult, PolicyFactory, run_episode

__all__ = ["ENV_ID", "EpisodeResult", "PolicyFactory", "run_episode"]
