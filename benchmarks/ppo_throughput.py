"""PPO training throughput on the env beside the same PPO on CartPole, in one process.

What a user feels of the env's speed is how fast an agent trains on it. This benchmark
trains Stable-Baselines3 PPO with the same hyperparameters (``MlpPolicy``, ``n_steps``,
``batch_size``, ``n_epochs``; one torch thread; CPU) and the same number of envs on three
arms, and prints the training steps per second of each:

* ``sc3env/MultiLoop-v0`` (K = 4, ``default``) as ``train.py`` and ``agents.make_vec_env``
  build it by default: the envs stepped as one batch (:class:`agents.batched.BatchedVecEnv`,
  bitwise the same training as the per-env stack, a tested contract);
* the same env through SB3's ``DummyVecEnv`` of ``gym.make`` (one env at a time: what a
  generic Gymnasium user gets);
* ``CartPole-v1`` through ``DummyVecEnv`` (SB3's usual way of training it).

The repeats are interleaved (the arms' order rotates) and the ratios are taken per repeat.
The last line is ``ppo_sps_ratio_median=<x>`` (target >= 0.9): the median over repeats of
the training path's steps/s over CartPole's, with the ratios of the repeats and the median
of the ``DummyVecEnv`` arm's ratio beside it (``dummy_ratio_median``).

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
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from agents.factory import make_vec_env
from sc3env import ENV_ID

ARMS = ("batched", "dummy", "cartpole")
"""The env as ``train.py`` trains it, the env one by one in ``DummyVecEnv``, CartPole."""


def _make_venv(arm: str, n_envs: int, seed: int) -> VecEnv:
    if arm == "batched":
        return make_vec_env({}, n_envs=n_envs, seed=seed, batched=True)
    env_id = ENV_ID if arm == "dummy" else "CartPole-v1"
    venv = DummyVecEnv([lambda: gym.make(env_id) for _ in range(n_envs)])
    venv.seed(seed)
    return venv


def _train_rate(arm: str, n_envs: int, timesteps: int, seed: int) -> float:
    venv = _make_venv(arm, n_envs, seed)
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
    p.add_argument("--n-envs", type=int, default=8, help="envs per arm (train.py: 8)")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.timesteps < 1 or args.n_envs < 1:
        p.error("--repeats, --timesteps and --n-envs must be >= 1")
    torch.set_num_threads(1)
    for arm in ARMS:  # warm-up (imports, allocator)
        _train_rate(arm, args.n_envs, 512, 0)
    rates: dict[str, list[float]] = {arm: [] for arm in ARMS}
    ratios, dummy_ratios = [], []
    for r in range(args.repeats):
        order = ARMS[r % 3 :] + ARMS[: r % 3]  # rotate: no arm always runs first
        got = {arm: _train_rate(arm, args.n_envs, args.timesteps, r) for arm in order}
        for arm in ARMS:
            rates[arm].append(got[arm])
        ratios.append(got["batched"] / got["cartpole"])
        dummy_ratios.append(got["dummy"] / got["cartpole"])
        print(
            f"repeat {r}: {ENV_ID} batched {got['batched']:6.0f} steps/s, DummyVecEnv "
            f"{got['dummy']:6.0f}; CartPole-v1 {got['cartpole']:6.0f}; ratios "
            f"{ratios[-1]:.3f} / {dummy_ratios[-1]:.3f}",
            flush=True,
        )
    med = {arm: statistics.median(v) for arm, v in rates.items()}
    print(
        f"median steps/s: {ENV_ID} batched {med['batched']:.0f}, DummyVecEnv "
        f"{med['dummy']:.0f}; CartPole-v1 {med['cartpole']:.0f}"
    )
    print(
        f"ppo_sps_ratio_median={statistics.median(ratios):.3f} "
        f"ratios={','.join(f'{x:.3f}' for x in ratios)} "
        f"dummy_ratio_median={statistics.median(dummy_ratios):.3f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
