"""Learning schedulers: stable-baselines3 algorithms, their hyperparameters, save and load.

``agents.factory`` builds SB3 models and their envs from ``hyperparams.yaml``,
``agents.storage`` saves agents in the safe format, ``agents.loading`` loads them;
``agents.trained/`` holds the shipped agents (``load_agent("agents/trained/<name>")``: JSON and
safetensors only, nothing unpickled; ``trusted=True`` for SB3's pickle-based ``model.zip``);
``agents.callbacks`` the held-out evaluation that ``train.py`` runs while training;
``agents.structured`` the requirement-aware action structure (hyperparameter ``structure``).
"""

from agents.factory import (
    ALGOS,
    ENV_ID,
    REWARD_TRANSFORMS,
    RewardTransform,
    apply_overrides,
    load_hyperparams,
    make_model,
    make_vec_env,
)
from agents.loading import TrainedAgent, is_agent_folder, load_agent, structure_of
from agents.storage import AGENT_FORMAT, AgentFormatError, save_agent, save_agent_atomic
from agents.structured import STRUCTURES, RequirementMap, RequirementVecEnv, RequirementWrapper

__all__ = [
    "AGENT_FORMAT",
    "ALGOS",
    "ENV_ID",
    "REWARD_TRANSFORMS",
    "STRUCTURES",
    "AgentFormatError",
    "RequirementMap",
    "RequirementVecEnv",
    "RequirementWrapper",
    "RewardTransform",
    "TrainedAgent",
    "apply_overrides",
    "is_agent_folder",
    "load_agent",
    "load_hyperparams",
    "make_model",
    "make_vec_env",
    "save_agent",
    "save_agent_atomic",
    "structure_of",
]
