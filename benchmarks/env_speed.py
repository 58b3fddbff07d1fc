"""Speed of the multi-loop env beside Gymnasium's CartPole, in one run.

``python -m benchmarks.env_speed`` prints, each the best of a few interleaved repeats (the
order within a pair alternates, so neither side always runs right after the other; on a
shared machine run it a few times, the ratios are what compare):

* single env: steps/s of ``sc3env/MultiLoop-v0`` (K = 4) and of ``CartPole-v1``, both made
  with ``gymnasium.make`` (default wrappers) and stepped with pre-drawn actions (reset on
  episode end); target ratio >= 0.5;
* vector env: env-steps/s of ``MultiLoopVectorEnv`` (N = 1024, K = 8) and of Gymnasium's
  ``CartPoleVectorEnv`` (N = 1024), both from ``gymnasium.make_vec(...,
  vectorization_mode="vector_entry_point")``; target ratio >= 1;
* loop-cycles/s (env-steps/s times K).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym

import sc3env  # noqa: F401  (registers sc3env/MultiLoop-v0)


def _single_rate(env: gym.Env, seconds: float, seed: int = 0) -> float:
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(1024)]
    env.reset(seed=seed)
    n = 0
    t0 = time.perf_counter()
    deadline = t0 + seconds
    while True:
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        n += len(actions)
        now = time.perf_counter()
        if now >= deadline:
            return n / (now - t0)


def _vector_rate(envs: gym.vector.VectorEnv, seconds: float, seed: int = 0) -> float:
    """Env-steps per second (autoreset is the env's own)."""
    envs.action_space.seed(seed)
    actions = [envs.action_space.sample() for _ in range(16)]
    envs.reset(seed=seed)
    n = 0
    t0 = time.perf_counter()
    deadline = t0 + seconds
    while True:
        for a in actions:
            envs.step(a)
        n += len(actions)
        now = time.perf_counter()
        if now >= deadline:
            return n * envs.num_envs / (now - t0)


def _best(fn: Callable[[], float], repeats: int) -> float:
    return max(fn() for _ in range(repeats))


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.5, help="per measurement")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (best)")
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--single-loops", type=int, default=4)
    parser.add_argument("--vector-loops", type=int, default=8)
    args = parser.parse_args(argv)

    mine = gym.make("sc3env/MultiLoop-v0", n_loops=args.single_loops)
    cart = gym.make("CartPole-v1")
    print(f"single env wrappers: {mine}  vs  {cart}")
    s_mine = s_cart = 0.0
    for i in range(args.repeats):
        for which in (0, 1) if i % 2 == 0 else (1, 0):
            if which == 0:
                s_cart = max(s_cart, _single_rate(cart, args.seconds))
            else:
                s_mine = max(s_mine, _single_rate(mine, args.seconds))

    n = args.num_envs
    vmine = gym.make_vec(
        "sc3env/MultiLoop-v0",
        num_envs=n,
        vectorization_mode="vector_entry_point",
        n_loops=args.vector_loops,
    )
    vcart = gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
    v_mine = v_cart = 0.0
    for i in range(args.repeats):
        for which in (0, 1) if i % 2 == 0 else (1, 0):
            if which == 0:
                v_cart = max(v_cart, _vector_rate(vcart, args.seconds))
            else:
                v_mine = max(v_mine, _vector_rate(vmine, args.seconds))

    k1, k2 = args.single_loops, args.vector_loops
    rows = [
        (f"single: sc3env/MultiLoop-v0 steps/s (K={k1})", s_mine),
        ("single: CartPole-v1 steps/s", s_cart),
        ("single: ratio (target >= 0.5)", s_mine / s_cart),
        ("single: loop-cycles/s", s_mine * k1),
        (f"vector: MultiLoopVectorEnv env-steps/s (N={n}, K={k2})", v_mine),
        (f"vector: CartPoleVectorEnv env-steps/s (N={n})", v_cart),
        ("vector: ratio (target >= 1)", v_mine / v_cart),
        ("vector: loop-cycles/s", v_mine * k2),
    ]
    for name, value in rows:
        print(f"{name:58s} {value:14.4g}")
    return dict(rows)


if __name__ == "__main__":
    main()
