"""Learning schedulers: stable-baselines3 algorithms, their hyperparameters, save and load."""

from agents.factory import (
    ALGOS,
    ENV_ID,
    TrainedAgent,
    load_agent,
    load_hyperparams,
    make_model,
    make_vec_env,
    save_agent,
)

__all__ = [
    "ALGOS",
    "ENV_ID",
    "TrainedAgent",
    "load_agent",
    "load_hyperparams",
    "make_model",
    "make_vec_env",
    "save_agent",
]
