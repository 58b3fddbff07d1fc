"""sc3env: task-oriented wireless scheduling for SC³ (sensing-communication-computing-control)
loops.

The model follows Fang et al., "Structured Connectivity for 6G Reflex Arc: Task-Oriented
Virtual User and New Uplink-Downlink Tradeoff" (the paper), with the corrections and the
multi-loop extension of ``docs/model.md``.
"""

import gymnasium

from sc3env.config import LoopConfig
from sc3env.control import (
    Plant,
    entropy_power,
    excess_cost,
    lqr_cost_bound,
    riccati_pair,
    stable_rate,
)
from sc3env.cycle import (
    Allocation,
    cycle_bits,
    evaluate_allocation,
    optimal_allocation_for_bandwidth,
    optimal_times,
    time_per_task_bit_s,
)
from sc3env.env import MultiLoopEnv
from sc3env.link import path_loss_db_paper, path_loss_db_uma, rate_bps
from sc3env.scenario import Scenario
from sc3env.vector import MultiLoopVectorEnv

__version__ = "0.1.0"

ENV_ID = "sc3env/MultiLoop-v0"
"""The Gymnasium id of the multi-loop env (its one definition; import it, don't retype it)."""

gymnasium.register(
    id=ENV_ID,
    entry_point="sc3env.env:MultiLoopEnv",
    vector_entry_point="sc3env.vector:MultiLoopVectorEnv",
    max_episode_steps=None,  # the env truncates itself at the scenario's horizon
    disable_env_checker=False,
)

__all__ = [
    "ENV_ID",
    "Allocation",
    "LoopConfig",
    "MultiLoopEnv",
    "MultiLoopVectorEnv",
    "Plant",
    "Scenario",
    "__version__",
    "cycle_bits",
    "entropy_power",
    "evaluate_allocation",
    "excess_cost",
    "lqr_cost_bound",
    "optimal_allocation_for_bandwidth",
    "optimal_times",
    "path_loss_db_paper",
    "path_loss_db_uma",
    "rate_bps",
    "riccati_pair",
    "stable_rate",
    "time_per_task_bit_s",
]
