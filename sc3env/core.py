"""The batched simulator core: state and step of a batch of SC³ cells.

One concept (hence its size): the simulator state and its one step path.

:class:`SimCore` holds the channel trace (generated :data:`MAX_CHUNK_CYCLES` cycles at a
time), the observations and the one step path of the env: a fused, vectorized
transcription of the pure functions of :mod:`sc3env.link`, :mod:`sc3env.cycle` and
:mod:`sc3env.action` over ``batch + (K,)`` arrays (checked against them in
``tests/test_env_api.py``). It serves :class:`sc3env.env.MultiLoopEnv` (``batch = ()``,
the batch of one) and :class:`sc3env.vector.MultiLoopVectorEnv` (``batch = (N,)``) alike,
so both give the same bits. Also here: :func:`check_action`, the action check of both;
:class:`StepInfo`, the step's info (a cheap deep copy). A batch re-seeds its generators
through :mod:`sc3env.seeding`.

Per-link arrays of the step are kept in "halves" ``(2,) + batch + (K,)`` (UL block, then
DL block): each block is contiguous, which numpy's element loops run fastest on.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from sc3env import channel as ch
from sc3env.action import (
    KAPPA_CPU,
    KAPPA_SHARE,
    KAPPA_TIME,
    KAPPA_UL,
    action_size,
    action_slices,
    action_to_allocation,
    allocation_to_action,
    as_action_array,
    bandwidth_map,
    softmax,
)
from sc3env.config import LoopConfig
from sc3env.constants import LoopConstants
from sc3env.costs import CostModel, resolve_cost_model
from sc3env.cycle import cycle_bits, optimal_times
from sc3env.link import rate_bps
from sc3env.observation import MAX_CSI_DELAY, encode_gains_db, static_features
from sc3env.scenario import Scenario
from sc3env.seeding import draw_seeds, generators

__all__ = [
    "INFO_KEYS",
    "MAX_CHUNK_CYCLES",
    "SPACE_FIELDS",
    "CoreViews",
    "SimCore",
    "StepInfo",
    "check_action",
]

_LN2 = math.log(2.0)

MAX_CHUNK_CYCLES = 1024
"""Channel traces are generated this many cycles at a time (the whole episode if shorter);
the default of :class:`SimCore`'s ``max_chunk_cycles``."""

INFO_KEYS = (
    "gain_ul",
    "gain_dl",
    "bandwidth_ul_hz",
    "bandwidth_dl_hz",
    "cpu_hz",
    "time_ul_s",
    "time_comp_s",
    "time_dl_s",
    "task_bits",
    "lqr_cost",
    "stable",
    "excess_cost",
    "bits_ul",
    "bits_dl",
)
"""Per-loop arrays in every step's ``info`` (cost models may add more)."""

SPACE_FIELDS = ("cpu_mode", "time_control")
"""Scenario fields (besides the loops and the cost mode) that shape the spaces."""

_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


class StepInfo(dict):
    """A step's ``info``: a dict whose deep copy copies its arrays directly. SB3's
    ``DummyVecEnv`` deep-copies every info of every step, and the generic deepcopy of a
    dozen small arrays costs more than the step itself."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any]) -> StepInfo:
        out = StepInfo()
        memo[id(self)] = out
        for key, value in self.items():
            if type(value) is np.ndarray and not value.dtype.hasobject:
                copied = memo.get(id(value))  # shared arrays stay shared, as in deepcopy
                if copied is None:
                    copied = memo[id(value)] = value.copy(order="K")
            else:
                copied = copy.deepcopy(value, memo)
            out[key] = copied
        return out


def check_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``action`` as a float array clipped to [-1, 1]; ValueError on shape or NaN/inf.

    A float32/float64 ndarray already in range comes back as is (not copied: the step
    never writes to it; float32 is widened exactly by the first float64 operation);
    anything else comes back as a new float64 array.
    """
    if type(action) is np.ndarray and action.dtype in _FLOAT_DTYPES:
        a = action
    else:  # refuses complex, string, bool, dict and None actions (ValueError)
        a = np.array(as_action_array(action), dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {a.shape}")
    if a.ndim == 1:  # one env: builtins on a short list beat numpy reductions
        vals = a.tolist()
        total = sum(vals)
        ok = total == total and min(vals) >= -1.0 and max(vals) <= 1.0  # NaN != NaN
    else:
        ok = a.min() >= -1.0 and a.max() <= 1.0  # NaN fails both
    if not ok:
        if not np.all(np.isfinite(a)):
            raise ValueError("action must be finite (got NaN or inf)")
        a = np.clip(a, -1.0, 1.0, dtype=np.float64)
    return a


class SimCore:
    """State and step of a batch of envs (``batch = ()`` for a single env).

    Episode timeline: cycles ``0 .. horizon - 1`` take actions; the observation after the
    last one shows cycle ``horizon``. Channel chunks hold rows for cycles ``c0 - 1 .. c0 +
    C - 1`` (row 0: the cycle before, for delayed CSI). A core holds only plain arrays
    (no views that a copy would have to rebuild): ``copy.deepcopy`` and pickle just work.
    """

    def __init__(
        self,
        scenario: Scenario,
        batch: tuple[int, ...],
        center_db: float,
        max_chunk_cycles: int = MAX_CHUNK_CYCLES,
    ) -> None:
        self.scenario = scenario
        self.batch = batch
        self.k = k = scenario.n_loops
        self.consts = c = LoopConstants.from_scenario(scenario)
        self.params = ch.ChannelParams.from_scenario(scenario)
        self._tdl = None  # channel_model="tdl": Sionna's TDL fading (sc3env/sionna_channel.py)
        if self.params.channel_model == "tdl":
            from sc3env.sionna_channel import TDLFading

            self._tdl = TDLFading(self.params, batch)
        self.cpu_shared = scenario.cpu_shared
        self.time_action = scenario.time_control == "action"
        self.slices = action_slices(
            k, cpu_shared=self.cpu_shared, time_control=scenario.time_control
        )
        self.action_shape = (
            *batch,
            action_size(k, cpu_shared=self.cpu_shared, time_control=scenario.time_control),
        )
        self.cost = resolve_cost_model(scenario.cost_mode)(c, batch)
        self.horizon = int(scenario.horizon)
        self.center_db = float(center_db)
        self.max_chunk_cycles = int(max_chunk_cycles)
        self.chunk_cycles = min(self.horizon + 1, self.max_chunk_cycles)
        self._static = static_features(scenario, c)
        self._init_csi(scenario)
        # Internal per-chunk arrays (never handed out), made once and refilled each chunk.
        self._meas = np.empty((self._csi_pad + 1 + self.chunk_cycles, *batch, 2 * k))
        self._snr = np.empty((self.chunk_cycles + 1, 2, *batch, k))
        n_base = 2 * k + self._static.size + self.cost.obs_features * k
        self._cost_obs = slice(2 * k + self._static.size, n_base)
        # The CSI blocks (age, history) come last: the default layout is today's.
        self._csi_obs = slice(n_base, n_base + self.n_csi_obs)
        self.n_obs = n_base + self.n_csi_obs
        template = np.zeros((*batch, self.n_obs), dtype=np.float32)
        template[..., 2 * k : 2 * k + self._static.size] = self._static
        self._obs_template = template
        self._has_cost_obs = self.cost.obs_features > 0
        # Whole observations are precomputed per chunk when that stays small.
        n_env = math.prod(batch)
        self._full_obs = (
            not self._has_cost_obs and (self.chunk_cycles + 1) * n_env * self.n_obs < 2**21
        )
        self._fast = not (self.cpu_shared or self.time_action)
        # An action (batch + (2K,)) seen in halves (2,) + batch + (K,): reshape, transpose.
        nb = len(batch)
        self._halves_shape = (*batch, 2, k)
        self._halves_perm = (nb, *range(nb), nb + 1)
        # Constants of the fused step, materialised at the step's shapes: same-shape numpy
        # operations are the cheapest there are (no broadcasting, no scalars).
        shape_k, shape_h = (*batch, k), (2, *batch, k)

        def full(x: np.ndarray | float, shape: tuple[int, ...] = shape_k) -> np.ndarray:
            return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), shape))

        def halves(ul: np.ndarray | float, dl: np.ndarray | float) -> np.ndarray:
            return np.stack([full(ul), full(dl)])

        self._kvec = halves(KAPPA_SHARE, -KAPPA_UL)
        self._kvec_flat = self._kvec.reshape(-1).copy()  # one env's action is UL | DL already
        self._inv_weight = halves(_LN2 / c.rho, _LN2)
        self._comp = full(c.alpha_cycles_per_bit / (c.rho * c.cpu_hz))
        self._bandwidth = full(c.bandwidth_hz)
        self._ones = full(1.0)
        self._cycle = full(c.cycle_s)
        self._floor = full(c.lqr_floor)
        self._log2_det_a = full(c.log2_det_a)
        self._cpu = full(c.cpu_hz)
        self._snr_per_gain = c.snr_per_gain_hz.reshape((2, *(1,) * nb, k))
        self._neg_inv_k = -1.0 / k
        self._shape_h = shape_h
        # Scratch buffers of the fused step (never handed out; sliced where used).
        self._x = np.empty(shape_h)  # KAPPA a, then e^(KAPPA a) = [u | v]
        self._one_plus_v = np.empty(shape_k)
        self._y = np.empty(shape_h)  # c/B, then R ln2
        self._g = np.empty(shape_k)
        # [1/(rho R_u) | 1/R_d | alpha/(rho f) | 1/rho]: one product with D gives the times
        # and the UL bits; rows 2, 3 are constant.
        self._per_bit = np.stack(
            [np.empty(shape_k), np.empty(shape_k), self._comp, full(1 / c.rho)]
        )
        self.last_info: dict[str, np.ndarray] | None = None
        self._buffers: dict[str, np.ndarray] = {}  # _scratch's (internal, refilled)
        self._ch_rngs: list[np.random.Generator] | None = None
        self._csi_rngs: list[np.random.Generator] | None = None
        self._cost_rngs: list[np.random.Generator] | None = None

    def _init_csi(self, scenario: Scenario) -> None:
        """CSI settings (``docs/csi.md``): delay, errors, history and the observation blocks."""
        self.csi_delay = int(scenario.csi_delay)
        self.csi_history = int(scenario.csi_history)
        self.csi_noise_std_db = float(scenario.csi_noise_std_db)
        self.csi_nmse = float(scenario.csi_estimation_nmse)
        if self.csi_nmse > 0 and self.params.fading == "none":
            raise ValueError(
                "csi_estimation_nmse > 0 needs small-scale fading ('rayleigh' or 'rician'): "
                "it is the error of an estimate of the diffuse fading"
            )
        flag = scenario.csi_age_feature
        if flag is None:  # opt-in: the default observation stays what agents were trained on
            flag = bool(
                self.csi_delay or self.csi_history or self.csi_noise_std_db or self.csi_nmse
            )
        self.csi_age_feature = bool(flag)
        self.n_csi_obs = (self.k if flag else 0) + 2 * self.k * self.csi_history
        # Measured rows before a chunk's first one that observations may still show.
        self._csi_pad = self.csi_delay + self.csi_history
        # Chunk row r shows the measurement of cycle r - csi_delay: measured row r + shift.
        self._shown_shift = self._csi_pad - self.csi_delay
        # Large-scale gains are kept per cycle only where they vary (mobility, shadowing).
        self._large_varies = self.params.mobility != "none" or self.params.shadowing_varies
        nl = self.params.n_fading_links
        self._csi_normals = (2 * nl * self.k if self.csi_nmse > 0 else 0) + (
            2 * self.k if self.csi_noise_std_db > 0 else 0
        )

    # -- configuration -----------------------------------------------------------------
    def for_options(self, base: Scenario, options: dict[str, Any] | None) -> SimCore:
        """The core for an episode: one of ``base`` (this core if it is), or of ``base``
        with the reset ``options`` applied (ValueError where they change the spaces)."""
        if not options:
            if self.scenario is base:
                return self
            return SimCore(base, self.batch, self.center_db, self.max_chunk_cycles)
        new = SimCore(base.replace(**options), self.batch, self.center_db, self.max_chunk_cycles)
        if new.action_shape != self.action_shape or new.n_obs != self.n_obs:
            raise ValueError(
                "reset options may not change the action or observation space "
                f"(n_loops, loops, {', '.join(SPACE_FIELDS)}, cost_mode): got {sorted(options)}"
            )
        return new

    def action_to_allocation(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """:func:`sc3env.action.action_to_allocation` with this core's configuration."""
        c = self.consts
        return action_to_allocation(
            action,
            n_loops=self.k,
            bandwidth_hz=c.bandwidth_hz,
            cpu_hz=c.cpu_pool_hz if self.cpu_shared else c.cpu_hz,
            cpu_shared=self.cpu_shared,
            time_control=self.scenario.time_control,
            cycle_s=c.cycle_s,
        )

    def allocation_to_action(
        self,
        bandwidth_ul_hz: np.ndarray,
        bandwidth_dl_hz: np.ndarray,
        cpu_hz: np.ndarray | None = None,
        time_fractions: np.ndarray | None = None,
    ) -> np.ndarray:
        """:func:`sc3env.action.allocation_to_action` for this core's action layout (a
        shared CPU defaults to an equal split; ``time_control="action"`` needs
        ``time_fractions``)."""
        b_u = np.asarray(bandwidth_ul_hz, dtype=float)
        if self.cpu_shared:
            if cpu_hz is None:
                cpu_hz = np.full(b_u.shape, self.consts.cpu_pool_hz / self.k)
        else:
            cpu_hz = None
        if self.time_action:
            if time_fractions is None:
                raise ValueError("time_fractions (K, 3) are required with time_control='action'")
        else:
            time_fractions = None
        return allocation_to_action(
            b_u, bandwidth_dl_hz, cpu_hz=cpu_hz, time_fractions=time_fractions
        )

    # -- episode start and channel chunks ------------------------------------------------
    def begin(self, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """Start an episode; ``rngs`` are the envs' ``np_random`` (one per env)."""
        # Dedicated generators, seeded from np_random: the channel (and so the whole
        # trace) depends on the seed only, never on actions.
        # A core keeps its generators from episode to episode and re-seeds them.
        seeds = draw_seeds(rngs)
        ch_seeds = [s[0] for s in seeds]
        self._ch_rngs = generators(self._ch_rngs, ch_seeds)
        # CSI errors: a stream of their own (a child of the channel's seed), so that CSI
        # settings never move the channel and np_random is consumed as without them.
        # Made only where CSI errors draw from it.
        if self._csi_normals:
            self._csi_rngs = generators(self._csi_rngs, ch_seeds, (1,))
        if type(self.cost).reset is CostModel.reset:  # a model without randomness
            cost_rngs: list[np.random.Generator] = []
        else:
            self._cost_rngs = generators(self._cost_rngs, [s[1] for s in seeds])
            cost_rngs = self._cost_rngs
        n_init, m_init = ch.initial_sizes(self.params)
        (n0, m0), (normals, uniforms) = self._draw(n_init, m_init)
        state = ch.initial_state_from(self.params, n0, m0)
        if self._tdl is not None:  # its own stream, a child of the channel seed
            self._tdl.reset(ch_seeds)
            state = self._tdl.initial_state(state)
        self._ch_state = state
        gain0 = ch.power_gain(self.params, state).reshape((*self.batch, 2 * self.k))
        large0 = ch.large_scale_gain(self.params, state)
        self._first_parts = (large0, state.fading, state.los_phase)
        self._abs0 = 0  # episode cycle of the chunk's row 0
        self._start_chunk(gain0, normals, uniforms, first=True)
        self.cost.reset(cost_rngs)
        self.t = 0
        self.last_info = None
        return self._observe(1)

    def _draw(self, n_init: int = 0, m_init: int = 0) -> tuple[tuple[np.ndarray, ...], ...]:
        """One batch of normals and one of uniforms per env: ``n_init`` / ``m_init`` for an
        initial state first, then a chunk's innovations, cycle-major.

        Returns ``((init normals B + (n_init,), init uniforms), (chunk normals (C,) + B +
        (nn,), chunk uniforms (C,) + B + (nu,)))``.
        """
        nn, nu = self.params.innovation_sizes
        c = self.chunk_cycles
        rngs = self._ch_rngs
        if not self.batch:
            x = rngs[0].standard_normal(n_init + c * nn)
            y = rngs[0].random(m_init + c * nu)
            return (x[:n_init], y[:m_init]), (x[n_init:].reshape(c, nn), y[m_init:].reshape(c, nu))
        # Each env fills its own row (the same numbers as a single env draws), and the
        # chunk is a cycle-major view of the rows: no stacking copies. The rows are
        # refilled each chunk (their values are consumed before the next draw): a fresh
        # array of this size (tens of MB at N = 1024) costs a page fault per 4 kB.
        n_env = len(rngs)
        normals = self._scratch("normals", (n_env, n_init + c * nn))
        uniforms = self._scratch("uniforms", (n_env, m_init + c * nu))
        for r, xs, ys in zip(rngs, normals, uniforms, strict=True):
            r.standard_normal(out=xs)
            r.random(out=ys)
        init = (normals[:, :n_init], uniforms[:, :m_init])
        chunk = (
            normals[:, n_init:].reshape(n_env, c, nn).transpose(1, 0, 2),
            uniforms[:, m_init:].reshape(n_env, c, nu).transpose(1, 0, 2),
        )
        return init, chunk

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_buffers"] = {}  # scratch only: a copy or a pickle need not carry it
        return state

    def _scratch(self, name: str, shape: tuple[int, ...], dtype: type = float) -> np.ndarray:
        """An internal buffer of ``shape``, kept from the last call when it fits (never
        handed out: its contents are overwritten by the next call)."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape or buf.dtype != dtype:
            buf = self._buffers[name] = np.empty(shape, dtype=dtype)
        return buf

    def _draw_csi(self, rows: int) -> np.ndarray:
        """CSI-error normals of ``rows`` cycles, ``(rows,) + B + (n,)``, from each env's CSI
        stream (a batch fills row by row: the same numbers as single envs)."""
        n = self._csi_normals
        if not self.batch:
            return self._csi_rngs[0].standard_normal(rows * n).reshape(rows, n)
        out = np.empty((len(self._csi_rngs), rows * n))
        for r, xs in zip(self._csi_rngs, out, strict=True):
            r.standard_normal(out=xs)
        return out.reshape(len(self._csi_rngs), rows, n).transpose(1, 0, 2)

    def _measure(
        self,
        gains: np.ndarray,
        large: np.ndarray,
        fading: np.ndarray | None,
        los_phase: np.ndarray,
        out: np.ndarray,
    ) -> None:
        """Normalized observed gains (float64, in [-1, 1]) of cycles ``(R,) + B + (2K,)``,
        written to ``out`` (of that shape)."""
        rows = gains.shape[0]
        seen_g = gains
        z = self._draw_csi(rows) if self._csi_normals else None
        col = 0
        if self.csi_nmse > 0:
            n_est = 2 * self.params.n_fading_links * self.k
            seen_g = ch.estimated_power(
                self.params, large, fading, los_phase, z[..., :n_est], self.csi_nmse
            ).reshape(gains.shape)
            col = n_est
        seen_db = np.maximum(seen_g, 1e-300, out=out)
        np.log10(seen_db, out=seen_db)
        np.multiply(10.0, seen_db, out=seen_db)
        if self.csi_noise_std_db > 0:
            np.add(seen_db, self.csi_noise_std_db * z[..., col:], out=seen_db)
        encode_gains_db(seen_db, self.center_db)

    def _start_chunk(
        self,
        gain_before: np.ndarray,
        normals: np.ndarray | None = None,
        uniforms: np.ndarray | None = None,
        first: bool = False,
    ) -> None:
        """Generate the next ``chunk_cycles`` cycles of channel (rows 1..C; row 0 is the
        cycle before, ``batch + (2K,)``) from the chunk's draws ``(C,) + B + (n,)`` (drawn
        here if not given); ``first``: the episode's first chunk."""
        if normals is None or uniforms is None:
            _, (normals, uniforms) = self._draw()
        n, k, batch = self.chunk_cycles, self.k, self.batch
        nn, nu = self.params.innovation_sizes
        small = {} if self._tdl is None else self._tdl.chunk(self._ch_state, n)
        # A new array each chunk (info hands out views of it); rows 1..C written in place.
        gains = np.empty((n + 1, *batch, 2 * k))
        gains[0] = gain_before
        self._ch_state, _, parts = ch.simulate(
            self.params,
            self._ch_state,
            normals[..., :nn],
            uniforms[..., :nu],
            parts=True,
            out=gains[1:].reshape((n, *batch, 2, k)),
            work=self._scratch("fading", (n, *batch, self.params.n_fading_links, k), complex),
            **small,
        )
        gains.setflags(write=False)
        self._gains = gains  # rows 0..C, (C + 1,) + B + (2K,)
        # Measured rows: pad + 1 before the chunk's (kept from the last chunk; at an
        # episode's start cycle 0's, shown for the cycles before it too), then the chunk's.
        pad = self._csi_pad
        meas = self._meas
        if not first:
            meas[: pad + 1] = meas[n:]
        self._measure(gains[1:], parts.large, parts.fading, parts.los_phase, meas[pad + 1 :])
        if first:
            large0, fading0, los0 = self._first_parts
            self._measure(gains[:1], large0[None], fading0[None], los0, meas[pad : pad + 1])
            meas[:pad] = meas[pad]
            self._large_seen = large0.reshape((*batch, 2 * k))
            if self._large_varies:
                rows = np.repeat(self._large_seen[None], pad + 1, axis=0)
                self._large_seen = np.concatenate([rows, self._large_rows(parts, n)])
        else:
            self._abs0 += n
            if self._large_varies:
                tail = self._large_seen[-(pad + 1) :]
                self._large_seen = np.concatenate([tail, self._large_rows(parts, n)])
        # The step's SNR operand in halves, (C + 1, 2) + B + (K,): contiguous blocks.
        nb = len(batch)
        perm = (0, 1 + nb, *range(1, 1 + nb), 2 + nb)
        split = gains.reshape((n + 1, *self._halves_shape)).transpose(perm)
        np.multiply(split, self._snr_per_gain, out=self._snr)
        self._csi_rows = self._csi_blocks(n) if self.n_csi_obs else None
        if self._full_obs:
            obs = np.empty((n + 1, *self._obs_template.shape), dtype=np.float32)
            obs[...] = self._obs_template
            shift = self._shown_shift
            obs[1:, ..., : 2 * k] = meas[1 + shift : n + 1 + shift]  # rounded to float32
            if self._csi_rows is not None:
                obs[..., self._csi_obs] = self._csi_rows
            self._obs_rows = obs
        self._row = 1

    def _large_rows(self, parts: ch.TraceParts, n: int) -> np.ndarray:
        return parts.large.reshape((n, *self.batch, 2 * self.k))

    def _csi_blocks(self, n: int) -> np.ndarray:
        """The CSI observation blocks of rows ``0..n``: the age of the shown CSI (K copies,
        ``age / MAX_CSI_DELAY``) and the ``csi_history`` earlier measurements (UL | DL of
        the cycle one older, then two older, ...)."""
        k, pad, delay = self.k, self._csi_pad, self.csi_delay
        out = np.zeros((n + 1, *self.batch, self.n_csi_obs), dtype=np.float32)
        col = 0
        if self.csi_age_feature:
            rows = self._abs0 + np.arange(n + 1)
            age = np.minimum(rows, delay) / MAX_CSI_DELAY  # cycles before 0 show cycle 0
            out[..., :k] = age.reshape((n + 1,) + (1,) * len(self.batch) + (1,))
            col = k
        for j in range(1, self.csi_history + 1):
            lo = pad - delay - j  # >= 0: pad = delay + history
            out[1:, ..., col : col + 2 * k] = self._meas[lo + 1 : lo + n + 1]
            col += 2 * k
        return out

    def _observe(self, row: int) -> np.ndarray:
        if self._full_obs:
            return self._obs_rows[row].copy()
        obs = self._obs_template.copy()
        obs[..., : 2 * self.k] = self._meas[row + self._shown_shift]  # rounded to float32
        if self._csi_rows is not None:
            obs[..., self._csi_obs] = self._csi_rows[row]
        if self._has_cost_obs:
            obs[..., self._cost_obs] = self.cost.observe()
        return obs

    def csi_statistics(self) -> dict[str, Any]:
        """What a causal scheduler may be granted as *known statistics* (``docs/csi.md``):
        the large-scale gain (path loss and shadowing, linear, UL | DL, ``batch + (2K,)``)
        of the cycle whose CSI the current observation shows, and static settings. Never a
        realized small-scale gain."""
        p = self.params
        large = self._large_seen
        if self._large_varies:
            large = large[self._csi_pad + self._row - self.csi_delay]
        return {
            "large_scale_gain": large.copy(),
            "fading": p.fading,
            "fading_coefficient": p.cycle_fading_coefficient.copy(),
            "channel_model": p.channel_model,  # "tdl": lag d has J0(2 pi f_D d T)
            "normalized_doppler": p.doppler_hz * p.cycle_s,  # f_D T per loop
            "rician_k": p.rician_k,
            "duplex": p.duplex,
            "csi_delay": self.csi_delay,
            "csi_noise_std_db": self.csi_noise_std_db,
            "csi_estimation_nmse": self.csi_nmse,
        }

    @property
    def current_gains(self) -> np.ndarray:
        """True gains (UL | DL, ``batch + (2K,)``) of the cycle the next action applies to."""
        return self._gains[self._row].copy()

    # -- one cycle ---------------------------------------------------------------------
    def step(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray | float, dict]:
        """One SC³ cycle of every env for a checked action (:func:`check_action`); returns
        ``(obs, reward, info)``, the reward a float for a single env. Every ``info`` array
        is new (or a read-only view of the channel trace): the caller may keep it."""
        row = self._row
        snr = self._snr[row]
        if self._fast:
            b_u, b_d, cpu, t_u, t_c, t_d, bits_ul, bits_dl, d = self._fast_cycle(a, snr)
        else:
            b_u, b_d, cpu, t_u, t_c, t_d, bits_ul, bits_dl, d = self._general_cycle(a, snr)
        excess = self.cost.step(d)
        gains, k = self._gains[row], self.k
        info = StepInfo(
            {
                "gain_ul": gains[..., :k],
                "gain_dl": gains[..., k:],
                "bandwidth_ul_hz": b_u,
                "bandwidth_dl_hz": b_d,
                "cpu_hz": cpu,
                "time_ul_s": t_u,
                "time_comp_s": t_c,
                "time_dl_s": t_d,
                "task_bits": d,
                "lqr_cost": np.add(excess, self._floor),
                "stable": np.greater(d, self._log2_det_a),
                "excess_cost": excess,
                "bits_ul": bits_ul,
                "bits_dl": bits_dl,
            }
        )
        if self.cost.info:
            info.update(self.cost.info)
        self.last_info = info
        if self.batch:
            reward = np.add.reduce(excess, -1) * self._neg_inv_k
        else:  # the same product, in Python floats
            reward = float(np.add.reduce(excess)) * self._neg_inv_k
        # Next cycle (a new channel chunk when this one is used up).
        self.t += 1
        row += 1
        if row > self.chunk_cycles:
            self._start_chunk(self._gains[-1])
            row = 1
        self._row = row
        return self._observe(row), reward, info

    def _fast_cycle(self, a: np.ndarray, snr: np.ndarray) -> tuple[np.ndarray, ...]:
        """Closed form, per-loop CPU: a fused transcription of bandwidth_map (the same
        operation sequence, so bitwise equal), rate_bps and optimal_times over UL | DL
        halves (checked against them in the tests)."""
        x = self._x
        if self.batch:
            np.multiply(a.reshape(self._halves_shape).transpose(self._halves_perm), self._kvec, x)
        else:  # flat operands: numpy's cheapest call
            np.multiply(a, self._kvec_flat, x.reshape(-1))
        np.exp(x, x)
        u, v = x[0], x[1]
        bw = np.empty(self._shape_h)
        b_u, b_d = bw[0], bw[1]
        # w = softmax(5 a_share); reduce's arguments positional (keywords cost ~1 us more).
        np.divide(u, np.add.reduce(u, -1, None, None, True), b_u)
        np.multiply(b_u, self._bandwidth, b_u)
        np.divide(b_u, np.add(v, self._ones, self._one_plus_v), b_u)  # B_u = B w phi
        np.multiply(b_u, v, b_d)  # B_d = B w (1 - phi) = B_u e^(-KAPPA_UL a_ul)
        # R ln2 = B ln(1 + c/B) (eq. (4)); [1/(rho R_u), 1/R_d] into rows 0, 1 of per_bit.
        y = np.divide(snr, bw, self._y)
        np.log1p(y, y)
        np.multiply(y, bw, y)
        per_bit = self._per_bit
        np.divide(self._inv_weight, y, per_bit[:2])
        # G = 1/(rho R_u) + 1/R_d + alpha/(rho f), D* = T/G, t_u* = D*/(rho R_u),
        # t_d* = D*/R_d, t_c* = D* alpha/(rho f) (Theorem 1, eqs. (16)-(17)).
        g = np.add(per_bit[0], per_bit[1], self._g)
        np.add(g, self._comp, g)
        d = np.divide(self._cycle, g)
        t = np.multiply(per_bit, d)  # t_u, t_d, t_c, D_u = D / rho
        return b_u, b_d, self._cpu.copy(), t[0], t[2], t[1], t[3], d, d  # bits_dl = D

    def _general_cycle(self, a: np.ndarray, snr: np.ndarray) -> tuple[np.ndarray, ...]:
        """Shared CPU and/or action-given times, with the reference functions."""
        k, c, sl = self.k, self.consts, self.slices
        a = np.asarray(a, dtype=np.float64)
        b_u, b_d = bandwidth_map(a[..., sl["share"]], a[..., sl["ul"]], c.bandwidth_hz)
        if self.cpu_shared:
            cpu = c.cpu_pool_hz * softmax(KAPPA_CPU * a[..., sl["cpu"]])
        else:
            cpu = self._cpu.copy()
        c_u, c_d = snr[0], snr[1]
        if self.time_action:
            logits = a[..., sl["time"]].reshape((*a.shape[:-1], k, 3))
            t = c.cycle_s[:, None] * softmax(KAPPA_TIME * logits)
            t_u, t_c, t_d = t[..., 0], t[..., 1], t[..., 2]
            # The compute slot caps what is processed (eq. (6)); D = min(rho D_u, D_d).
            bits_ul, bits_dl, d = cycle_bits(
                b_u, b_d, t_u, t_c, t_d, cpu, c_u, c_d, c.rho, c.alpha_cycles_per_bit
            )
        else:
            t_u, t_c, t_d, d = optimal_times(
                rate_bps(b_u, c_u),
                rate_bps(b_d, c_d),
                cpu,
                c.rho,
                c.alpha_cycles_per_bit,
                c.cycle_s,
            )
            bits_ul, bits_dl = d / c.rho, d.copy()
        return (b_u, b_d, cpu, t_u, np.asarray(t_c), t_d, bits_ul, bits_dl, np.asarray(d, float))


class CoreViews:
    """What :class:`~sc3env.env.MultiLoopEnv` and :class:`~sc3env.vector.MultiLoopVectorEnv`
    show of their :class:`SimCore` (``self._core``), the same for both: a single env's arrays
    are those of a batch of one, without the batch dimensions."""

    _core: SimCore
    metadata: ClassVar[dict[str, Any]]

    def _check_render_mode(self, render_mode: str | None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )

    @property
    def scenario(self) -> Scenario:
        """The scenario of the current episode."""
        return self._core.scenario

    @property
    def loops(self) -> tuple[LoopConfig, ...]:
        """Per-loop configurations as the cell sees them (:attr:`Scenario.effective_loops`)."""
        return self._core.scenario.effective_loops

    @property
    def entropy_state(self) -> np.ndarray | None:
        """Dynamic mode: each loop's entropy power ``N_i`` (``None`` otherwise)."""
        entropy = getattr(self._core.cost, "entropy", None)
        return None if entropy is None else entropy.copy()

    def csi_statistics(self) -> dict[str, Any]:
        """Known CSI statistics for causal schedulers (``docs/csi.md``): the large-scale
        gain of the cycle whose CSI the observation shows (UL | DL, ``batch + (2K,)``), the
        fading model and per-cycle coefficient, and the CSI settings; never a small-scale
        gain."""
        return self._core.csi_statistics()

    def action_to_allocation(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """:func:`sc3env.action.action_to_allocation` with this env's configuration."""
        return self._core.action_to_allocation(action)

    def allocation_to_action(
        self,
        bandwidth_ul_hz: np.ndarray,
        bandwidth_dl_hz: np.ndarray,
        *,
        cpu_hz: np.ndarray | None = None,
        time_fractions: np.ndarray | None = None,
    ) -> np.ndarray:
        """:func:`sc3env.action.allocation_to_action` for this env's action layout.

        With a shared CPU ``cpu_hz`` defaults to an equal split; with
        ``time_control="action"`` ``time_fractions`` (K, 3) is required.
        """
        return self._core.allocation_to_action(
            bandwidth_ul_hz, bandwidth_dl_hz, cpu_hz, time_fractions
        )
