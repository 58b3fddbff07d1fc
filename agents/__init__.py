"""Learning schedulers: stable-baselines3 algorithms, their hyperparameters, save and load.

``agents.trained/`` holds the shipped agents (``load_agent("agents/trained/<name>")``);
``agents.callbacks`` the held-out evaluation that ``train.py`` runs while training;
``agents.structured`` the requirement-aware action structure (hyperparameter ``structure``).
"""

from agents.factory import (
    ALGOS,
    ENV_ID,
    REWARD_TRANSFORMS,
    RewardTransform,
    TrainedAgent,
    apply_overrides,
    load_agent,
    load_hyperparams,
    make_model,
    make_vec_env,
    save_agent,
    structure_of,
)
from agents.structured import STRUCTURES, RequirementMap, RequirementVecEnv, RequirementWrapper

__all__ = [
    "ALGOS",
    "ENV_ID",
    "REWARD_TRANSFORMS",
    "STRUCTURES",
    "RequirementMap",
    "RequirementVecEnv",
    "RequirementWrapper",
    "RewardTransform",
    "TrainedAgent",
    "apply_overrides",
    "load_agent",
    "load_hyperparams",
    "make_model",
    "make_vec_env",
    "save_agent",
    "structure_of",
]
