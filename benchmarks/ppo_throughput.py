"""PPO training throughput on the env beside the same PPO on CartPole, in one process.

What a user feels of the env's speed is how fast an agent trains on it. This benchmark
trains Stable-Baselines3 PPO with the same hyperparameters (``MlpPolicy``, ``n_steps``,
``batch_size``, ``n_epochs``; one torch thread; CPU) on ``sc3env/MultiLoop-v0`` (K = 4,
``default``) and on ``CartPole-v1``, both through ``DummyVecEnv`` with the same number of
envs, and prints the training steps per second of each. The repeats are interleaved (the
order within a pair alternates) and the ratio env / CartPole is taken per pair; the last
line is ``ppo_sps_ratio_median=<x>`` (target >= 0.9) with the ratios of the pairs.

    python -m benchmarks.ppo_throughput [--repeats 5] [--timesteps 4096] [--n-envs 8]

The env's observation (36 values) and action (8) are larger than CartPole's (4 and one
discrete action), so the policy network costs a little more per step on the env: the
ratio measures the env and its size together, which is what training sees.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sc3env import ENV_ID


def _train_rate(env_id: str, n_envs: int, timesteps: int, seed: int) -> float:
    venv = DummyVecEnv([lambda: gym.make(env_id) for _ in range(n_envs)])
    venv.seed(seed)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=256,
        batch_size=256,
        n_epochs=4,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    rate = model.num_timesteps / (time.perf_counter() - t0)
    venv.close()
    return rate


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5, help="interleaved pairs")
    p.add_argument("--timesteps", type=int, default=4096, help="PPO steps per run")
    p.add_argument("--n-envs", type=int, default=8, help="DummyVecEnv envs (train.py: 8)")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.timesteps < 1 or args.n_envs < 1:
        p.error("--repeats, --timesteps and --n-envs must be >= 1")
    torch.set_num_threads(1)
    _train_rate("CartPole-v1", args.n_envs, 512, 0)  # warm-up (imports, allocator)
    _train_rate(ENV_ID, args.n_envs, 512, 0)
    ratios, env_rates, cp_rates = [], [], []
    for r in range(args.repeats):
        order = (ENV_ID, "CartPole-v1") if r % 2 == 0 else ("CartPole-v1", ENV_ID)
        rates = {env_id: _train_rate(env_id, args.n_envs, args.timesteps, r) for env_id in order}
        env_rates.append(rates[ENV_ID])
        cp_rates.append(rates["CartPole-v1"])
        ratios.append(rates[ENV_ID] / rates["CartPole-v1"])
        print(
            f"pair {r}: {ENV_ID} {rates[ENV_ID]:8.0f} steps/s   CartPole-v1 "
            f"{rates['CartPole-v1']:8.0f} steps/s   ratio {ratios[-1]:.3f}",
            flush=True,
        )
    print(
        f"median steps/s: {ENV_ID} {statistics.median(env_rates):.0f}, "
        f"CartPole-v1 {statistics.median(cp_rates):.0f}"
    )
    print(
        f"ppo_sps_ratio_median={statistics.median(ratios):.3f} "
        f"ratios={','.join(f'{x:.3f}' for x in ratios)}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
