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
* loop-cycles/s (env-steps/s times K);
* channel backends (``--backends``, ``docs/channels.md``): for ``gauss_markov`` and ``tdl``
  (Sionna TR 38.901 TDL-A, the ``sionna`` extra), the reset cost per episode (channel
  trace generation included) and the steps/s within an episode and over whole episodes
  (resets included), single env (K = 4) and vector env (``--backend-envs``, K = 4).
  ``--backends-only`` skips the CartPole comparison;
* ``vector_step_over_rng=<x>`` (last line; ``--ratio-only`` prints just it): the time of a
  vector env step (N = 1024, K = 8), amortized over whole episodes *resets included* (the
  episode's channel chunk is generated in ``reset``), over the time to draw that step's own
  random numbers: the Gaussian innovations of one cycle from the same 1024 per-env
  generators, each drawing a chunk of cycles per call as the env does (goal x <= 2). The
  ratio with resets left out (``steps_only``) is printed beside it.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import sc3env  # noqa: F401  (registers sc3env/MultiLoop-v0)
from sc3env import ENV_ID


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


def _backend_rates(make: Callable[[], Any], episodes: int, n_envs: int) -> dict[str, float]:
    """Reset cost (s per episode, the best of ``episodes``), env-steps/s within episodes
    and env-steps/s of whole episodes (resets included) of the env ``make()`` builds."""
    env = make()
    shape = env.action_space.shape
    action = np.zeros(shape, dtype=np.float32)
    horizon = env.unwrapped.scenario.horizon if n_envs == 1 else env.scenario.horizon
    env.reset(seed=0)  # warm-up (imports, caches)
    best_reset = best_step = math.inf
    for i in range(episodes):
        t0 = time.perf_counter()
        env.reset(seed=i + 1)
        t1 = time.perf_counter()
        for _ in range(horizon - 1):  # the last step would autoreset a vector env
            env.step(action)
        t2 = time.perf_counter()
        best_reset = min(best_reset, t1 - t0)
        best_step = min(best_step, (t2 - t1) / (horizon - 1))
    return {
        "reset_s_per_episode": best_reset,
        "env_steps_per_s": n_envs / best_step,
        "env_steps_per_s_with_resets": n_envs * horizon / (best_reset + horizon * best_step),
    }


def backends(episodes: int = 5, n_envs: int = 64, n_loops: int = 4) -> list[tuple[str, float]]:
    """Rows of the backend comparison (``tdl`` only where Sionna is installed)."""
    from sc3env.env import MultiLoopEnv
    from sc3env.vector import MultiLoopVectorEnv

    models = ["gauss_markov"]
    try:
        import sionna.phy  # noqa: F401
    except ImportError:
        print("sionna not installed (pip install 'sc3env[sionna]'): tdl skipped")
    else:
        models.append("tdl")
    rows = []
    for model in models:
        for n in (1, n_envs):
            kw = {"scenario": "default", "n_loops": n_loops, "channel_model": model}
            if n == 1:
                r = _backend_rates(lambda kw=kw: MultiLoopEnv(**kw), episodes, 1)
            else:
                r = _backend_rates(
                    lambda kw=kw, n=n: MultiLoopVectorEnv(num_envs=n, **kw), episodes, n
                )
            label = f"{model}, {'single' if n == 1 else f'vector N={n}'}, K={n_loops}"
            rows += [
                (f"{label}: reset ms/episode", 1e3 * r["reset_s_per_episode"]),
                (f"{label}: env-steps/s", r["env_steps_per_s"]),
                (f"{label}: env-steps/s with resets", r["env_steps_per_s_with_resets"]),
            ]
    return rows


def vector_step_over_rng(
    num_envs: int = 1024, n_loops: int = 8, episodes: int = 5
) -> dict[str, float]:
    """Seconds per vector env step (whole episodes, resets included; and steps only) and
    per cycle of drawing its Gaussian innovations (per-env generators, a chunk per call),
    each the best of ``episodes``, and their ratios."""
    from sc3env.channel import ChannelParams
    from sc3env.core import MAX_CHUNK_CYCLES
    from sc3env.vector import MultiLoopVectorEnv

    env = MultiLoopVectorEnv(num_envs=num_envs, n_loops=n_loops)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(16)]
    horizon = env.scenario.horizon
    n_normals = ChannelParams.from_scenario(env.scenario).innovation_sizes[0]
    cycles = min(horizon + 1, MAX_CHUNK_CYCLES)  # the env's chunk: one call per generator
    rngs = [np.random.default_rng(i) for i in range(num_envs)]
    rows = np.empty((num_envs, cycles * n_normals))
    env.reset(seed=0)  # warm-up
    best_episode = best_steps = best_rng = math.inf
    for i in range(episodes):  # episode and draws interleaved: the same machine load
        t0 = time.perf_counter()
        env.reset(seed=i + 1)
        t1 = time.perf_counter()
        for t in range(horizon):  # ends truncated: the next call is a reset
            env.step(actions[t % 16])
        t2 = time.perf_counter()
        for rng, row in zip(rngs, rows, strict=True):
            rng.standard_normal(out=row)
        t3 = time.perf_counter()
        best_episode = min(best_episode, (t2 - t0) / horizon)
        best_steps = min(best_steps, (t2 - t1) / horizon)
        best_rng = min(best_rng, (t3 - t2) / cycles)
    return {
        "step_s": best_episode,
        "step_s_steps_only": best_steps,
        "rng_s_per_cycle": best_rng,
        "vector_step_over_rng": best_episode / best_rng,
        "steps_only_over_rng": best_steps / best_rng,
    }


def _print_ratio(num_envs: int, n_loops: int, episodes: int) -> dict[str, float]:
    r = vector_step_over_rng(num_envs, n_loops, episodes)
    print(
        f"vector step (N={num_envs}, K={n_loops}): {1e3 * r['step_s']:.3f} ms with resets, "
        f"{1e3 * r['step_s_steps_only']:.3f} ms steps only; its innovations: "
        f"{1e3 * r['rng_s_per_cycle']:.3f} ms; steps_only_over_rng="
        f"{r['steps_only_over_rng']:.2f}"
    )
    print(f"vector_step_over_rng={r['vector_step_over_rng']:.2f}")
    return r


def _best(fn: Callable[[], float], repeats: int) -> float:
    return max(fn() for _ in range(repeats))


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.5, help="per measurement")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (best)")
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--single-loops", type=int, default=4)
    parser.add_argument("--vector-loops", type=int, default=8)
    parser.add_argument("--backends", action="store_true", help="also compare channel backends")
    parser.add_argument("--backends-only", action="store_true", help="only the backends")
    parser.add_argument("--backend-envs", type=int, default=64, help="vector env size there")
    parser.add_argument("--backend-episodes", type=int, default=5, help="episodes (best of)")
    parser.add_argument("--ratio-only", action="store_true", help="only vector_step_over_rng")
    args = parser.parse_args(argv)
    if args.ratio_only:
        return _print_ratio(args.num_envs, args.vector_loops, args.repeats)
    if args.backends or args.backends_only:
        rows_b = backends(args.backend_episodes, args.backend_envs, args.single_loops)
        for name, value in rows_b:
            print(f"{name:58s} {value:14.4g}")
        if args.backends_only:
            return dict(rows_b)

    mine = gym.make(ENV_ID, n_loops=args.single_loops)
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
        ENV_ID,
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
    ratio = _print_ratio(n, k2, args.repeats)
    return {**dict(rows), "vector_step_over_rng": ratio["vector_step_over_rng"]}


if __name__ == "__main__":
    main()
