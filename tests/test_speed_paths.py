"""The shortcuts of the fast reset and step paths give numpy's own results, bit for bit.

The vectorized SeedSequence -> PCG64 seeding, the raw-output form of the channel-seed draw
and the info dict's deep copy stand in for numpy's and Python's generic paths; each is
checked here against the path it replaces.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from sc3env.core import StepInfo
from sc3env.env import MultiLoopEnv
from sc3env.seeding import RESEED_MIN, draw_seeds, reseed
from sc3env.vector import MultiLoopVectorEnv

_SEEDS = [0, 1, 2, 7, 2**31, 2**32 - 1, 2**32, 2**63 - 1, 2**64 - 1] + [
    int(s) for s in np.random.default_rng(3).integers(0, 2**63, 500, dtype=np.uint64)
]


@pytest.mark.parametrize("spawn_key", [(), (1,), (2, 5)])
def test_reseed_gives_seed_sequence_streams(spawn_key: tuple[int, ...]) -> None:
    gens = [np.random.default_rng(99) for _ in _SEEDS]
    gens[0].random(3)  # a used generator (and a buffered 32-bit value) is reset too
    gens[1].integers(0, 10, dtype=np.uint32)
    assert reseed(gens, _SEEDS, spawn_key)
    for gen, seed in zip(gens, _SEEDS, strict=True):
        ref = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=spawn_key))
        assert gen.bit_generator.state == ref.bit_generator.state
        np.testing.assert_array_equal(gen.standard_normal(5), ref.standard_normal(5))


@pytest.mark.parametrize("seeds", [[-1], [2**64], [1.0], [np.int64(3)], [None]])
def test_reseed_declines_other_seeds(seeds: list) -> None:
    gens = [np.random.default_rng(5) for _ in range(RESEED_MIN)]
    before = gens[0].bit_generator.state
    assert not reseed(gens, seeds + list(range(1, RESEED_MIN)))
    assert not reseed(gens[1:], list(range(1, RESEED_MIN)))  # too few to pay
    assert gens[0].bit_generator.state == before == gens[1].bit_generator.state


def test_draw_seeds_equals_integers() -> None:
    gens = [np.random.default_rng(s) for s in range(300)]
    refs = [np.random.default_rng(s) for s in range(300)]
    gens.append(np.random.Generator(np.random.MT19937(4)))  # not PCG64: integers itself
    refs.append(np.random.Generator(np.random.MT19937(4)))
    for _ in range(3):
        got = draw_seeds(gens)
        want = [r.integers(0, 2**63, size=2).tolist() for r in refs]
        assert got == want
    for gen, ref in zip(gens, refs, strict=True):  # the same draws consumed
        np.testing.assert_array_equal(gen.random(3), ref.random(3))


def test_step_info_deepcopy_is_deepcopy() -> None:
    env = MultiLoopEnv(n_loops=3)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert isinstance(info, StepInfo)
    info["TimeLimit.truncated"] = False  # what SB3's DummyVecEnv adds
    info["terminal_observation"] = np.zeros(2, dtype=np.float32)
    ours = copy.deepcopy([info, info])
    generic = copy.deepcopy([dict(info), dict(info)])
    assert ours[0] is ours[1]  # the memo is honoured
    assert ours[0]["task_bits"] is ours[0]["bits_dl"]  # shared arrays stay shared
    assert generic[0]["task_bits"] is generic[0]["bits_dl"]
    for key, value in info.items():
        got, want = ours[0][key], generic[0][key]
        assert type(got) is type(want)
        if isinstance(value, np.ndarray):
            assert got is not value and got.flags.writeable
            assert got.dtype == want.dtype and got.strides == want.strides
            np.testing.assert_array_equal(got, want)
        else:
            assert got == want


def test_vector_reseeding_reproduces_single_envs() -> None:
    """Re-seeded generators (every reset after the first) give the single envs' episodes."""
    seeds = list(range(7, 7 + RESEED_MIN))
    venv = MultiLoopVectorEnv(num_envs=RESEED_MIN, n_loops=2, horizon=6)
    venv.reset(seed=40)
    obs, _ = venv.reset(seed=seeds)
    for i, seed in enumerate(seeds):
        env = MultiLoopEnv(n_loops=2, horizon=6)
        env.reset(seed=123)
        single, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs[i], single)
