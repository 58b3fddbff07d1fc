"""Seeding a batch of envs' generators: numpy's ``SeedSequence -> PCG64`` initialization,
vectorized over generators.

A vector env of N envs reseeds 3 generators per env on every seeded reset (channel, CSI
error, plant: ``sc3env.core``). ``np.random.default_rng(SeedSequence(s, spawn_key=k))``
costs about 40 us per generator, 0.1 s at N = 1024: more than the whole reset's physics.
:func:`pcg64_states` computes the same PCG64 states with numpy's own published algorithms
(SeedSequence's hashmix/mix pool of 4 words, ``generate_state``, ``pcg64_set_seed``) over
arrays of seeds, a few us per generator, and :func:`reseed` puts them into existing
generators. Stream compatibility of ``SeedSequence`` and ``PCG64`` is a numpy guarantee;
``tests/test_speed_paths.py`` checks the states and the streams against numpy for hundreds
of seeds and spawn keys, and anything outside what is vectorized here (seeds that are not
ints in ``[0, 2^64)``, other bit generators, small batches) goes through numpy itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["RESEED_MIN", "draw_seeds", "generators", "pcg64_states", "reseed"]

_M32 = 0xFFFFFFFF
_HASH_A, _MULT_A, _HASH_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_M128 = (1 << 128) - 1


def pcg64_states(seeds: np.ndarray, spawn_key: tuple[int, ...]) -> list[dict[str, Any]]:
    """``PCG64(SeedSequence(s, spawn_key=spawn_key)).state`` for uint64 seeds ``s``: numpy's
    algorithms (pool of 4 words, hashmix/mix, generate_state, pcg64_set_seed) over arrays,
    which costs a few us per generator instead of ~40 (the same states:
    ``tests/test_speed_paths.py``). A seed below 2^64 has at most 2 of the pool's 4
    entropy words; the others hash as 0, exactly as numpy pads them."""
    hc = _HASH_A

    def hashmix(v: np.ndarray) -> np.ndarray:
        nonlocal hc
        v = v ^ np.uint32(hc)
        hc = (hc * _MULT_A) & _M32
        v = v * np.uint32(hc)
        return v ^ (v >> np.uint32(16))

    def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.uint32(_MIX_L) * x - np.uint32(_MIX_R) * y
        return r ^ (r >> np.uint32(16))

    zero = np.zeros(seeds.shape, dtype=np.uint32)
    words = [
        (seeds & np.uint64(_M32)).astype(np.uint32),
        (seeds >> np.uint64(32)).astype(np.uint32),
    ]
    words += [zero, zero] + [np.full(seeds.shape, w, dtype=np.uint32) for w in spawn_key]
    pool = [hashmix(w) for w in words[:4]]
    for i_src in range(4):
        for i_dst in range(4):
            if i_src != i_dst:
                pool[i_dst] = mix(pool[i_dst], hashmix(pool[i_src]))
    for w in words[4:]:
        for i_dst in range(4):
            pool[i_dst] = mix(pool[i_dst], hashmix(w))
    hb, state32 = _HASH_B, []
    for i in range(8):  # generate_state(4, np.uint64): 8 words, little-endian pairs
        v = pool[i % 4] ^ np.uint32(hb)
        hb = (hb * _MULT_B) & _M32
        v = v * np.uint32(hb)
        state32.append((v ^ (v >> np.uint32(16))).astype(np.uint64))
    w64 = [(state32[2 * j] | (state32[2 * j + 1] << np.uint64(32))).tolist() for j in range(4)]
    states = []
    for s_hi, s_lo, i_hi, i_lo in zip(*w64, strict=True):  # pcg64_set_seed, 128-bit
        inc = ((((i_hi << 64) | i_lo) << 1) | 1) & _M128
        state = ((inc + ((s_hi << 64) | s_lo)) * _PCG_MULT + inc) & _M128
        states.append(
            {
                "bit_generator": "PCG64",
                "state": {"state": state, "inc": inc},
                "has_uint32": 0,
                "uinteger": 0,
            }
        )
    return states


RESEED_MIN = 16
"""From this many generators on, :func:`reseed` beats making new ones (its numpy calls cost
a fixed few hundred us, a new generator ~40 us)."""


def reseed(
    gens: Sequence[np.random.Generator], seeds: Sequence[int], spawn_key: tuple[int, ...] = ()
) -> bool:
    """Put each PCG64 generator of ``gens`` in the state of
    ``np.random.default_rng(np.random.SeedSequence(seed, spawn_key=spawn_key))`` (the same
    stream), which is what a batch's reset can afford; ``False``, and nothing done, where a
    seed is not an int in ``[0, 2^64)`` or where new generators cost less (fewer than
    :data:`RESEED_MIN`)."""
    if len(gens) != len(seeds) or len(seeds) < RESEED_MIN:
        return False
    if not all(type(s) is int and 0 <= s < 2**64 for s in seeds):
        return False
    if not all(type(w) is int and 0 <= w < 2**32 for w in spawn_key):  # one word each
        return False
    states = pcg64_states(np.array(seeds, dtype=np.uint64), spawn_key)
    for gen, state in zip(gens, states, strict=True):
        gen.bit_generator.state = state
    return True


def generators(
    gens: list[np.random.Generator] | None, seeds: list[int], spawn_key: tuple[int, ...] = ()
) -> list[np.random.Generator]:
    """``gens`` re-seeded (:func:`reseed`), or new generators of ``seeds`` (the first time,
    or where :func:`reseed` declines)."""
    if gens is None or not reseed(gens, seeds, spawn_key):
        gens = [
            np.random.default_rng(np.random.SeedSequence(s, spawn_key=spawn_key)) for s in seeds
        ]
    return gens


def draw_seeds(rngs: Sequence[np.random.Generator]) -> list[list[int]]:
    """``rng.integers(0, 2**63, size=2)`` of each generator, as ints. For PCG64 (its raw
    output is its 64-bit output) that is the raw output shifted right once: numpy's bounded
    draw (Lemire's) of ``[0, 2^63)`` never rejects and returns ``(x 2^63) >> 64``."""
    out = []
    for rng in rngs:
        bg = rng.bit_generator
        if type(bg) is np.random.PCG64:
            out.append((bg.random_raw(2) >> np.uint64(1)).tolist())
        else:
            out.append(rng.integers(0, 2**63, size=2).tolist())
    return out
