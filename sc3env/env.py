"""The multi-loop Gymnasium environment: K SC³ loops (virtual users) share one cell.

Orchestration only: the physics are the pure functions of :mod:`sc3env.link`,
:mod:`sc3env.cycle`, :mod:`sc3env.control`, :mod:`sc3env.channel` and :mod:`sc3env.action`.
The step path is a fused, vectorized transcription of them over ``(envs, loops)`` arrays
(checked against them in ``tests/test_env_api.py``); :class:`_Core` holds it and serves both
:class:`MultiLoopEnv` (no batch dims) and :class:`sc3env.vector.MultiLoopVectorEnv`.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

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
from sc3env.control import dynamic_cost, dynamic_entropy_step
from sc3env.cycle import cycle_bits, optimal_times
from sc3env.link import rate_bps
from sc3env.scenario import COST_MODES, Scenario

__all__ = [
    "GAIN_SPAN_DB",
    "INFO_KEYS",
    "MAX_CSI_DELAY",
    "STATIC_FEATURES",
    "CostModel",
    "DynamicCost",
    "LoopConstants",
    "MultiLoopEnv",
    "StationaryCost",
    "resolve_cost_model",
]

_LN2 = math.log(2.0)

GAIN_SPAN_DB = 50.0
"""Observed gains are ``clip((10 log10 g - center_db) / GAIN_SPAN_DB, -1, 1)``."""

MAX_CSI_DELAY = 16
"""Largest ``csi_delay`` (and ``csi_history``); the age feature is ``age / MAX_CSI_DELAY``."""

MAX_CHUNK_CYCLES = 1024
"""Channel traces are generated this many cycles at a time (the whole episode if shorter)."""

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

STATIC_FEATURES = (
    "log2_det_a / n_state",
    "log10(n_state) / 3",
    "log10(rho) / 4",
    "log10(alpha_cycles_per_bit) / 4",
    "log10(cycle_s / 1 ms) / 3",
    "log10(cpu_hz / 1 GHz) / 3",
    "log10(lqr_scale) / 3",
)
"""Static per-loop observation features, each clipped to [-1, 1] (``cpu_hz``: the loop's,
or the pool over K when shared; ``lqr_scale`` floored at 1e-3)."""


@dataclass(frozen=True, eq=False)
class LoopConstants:
    """Per-loop constant arrays ``(K,)`` (radio ones ``(2K,)``: UL then DL), built once.

    The parameters that the step's pure functions read; see :class:`LoopConfig` for the
    meaning of the fields.
    """

    n_state: np.ndarray
    log2_det_a: np.ndarray
    lqr_scale: np.ndarray
    lqr_floor: np.ndarray
    noise_entropy_power: np.ndarray
    det_m_root: np.ndarray
    rho: np.ndarray
    alpha_cycles_per_bit: np.ndarray
    cycle_s: np.ndarray
    cpu_hz: np.ndarray
    """The loops' own CPUs (per-loop mode) or an equal split of the pool (shared mode)."""
    snr_per_gain_hz: np.ndarray
    """``P / N0`` (Hz), (2K,): the SNR coefficient is ``c = g P / N0``."""
    penalty: np.ndarray
    """``unstable_penalty * lqr_scale``: the cap on a loop-cycle's excess cost."""
    bandwidth_hz: float
    cpu_pool_hz: float
    unstable_penalty: float

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> LoopConstants:
        loops = scenario.effective_loops
        arr = scenario.loop_array
        k = len(loops)
        power = np.concatenate([arr("power_ul_w"), arr("power_dl_w")])
        noise = np.array([lp.noise_w_per_hz for lp in loops])
        cpu = np.full(k, scenario.cpu_hz / k) if scenario.cpu_shared else arr("cpu_hz")
        scale = arr("lqr_scale")
        out = cls(
            n_state=arr("n_state"),
            log2_det_a=arr("log2_det_a"),
            lqr_scale=scale,
            lqr_floor=arr("lqr_floor"),
            noise_entropy_power=np.array([lp.noise_entropy_power for lp in loops]),
            det_m_root=np.array([lp.det_m_root for lp in loops]),
            rho=arr("rho"),
            alpha_cycles_per_bit=arr("alpha_cycles_per_bit"),
            cycle_s=arr("cycle_s"),
            cpu_hz=cpu,
            snr_per_gain_hz=power / np.concatenate([noise, noise]),
            penalty=scenario.unstable_penalty * scale,
            bandwidth_hz=float(scenario.bandwidth_hz),
            cpu_pool_hz=float(scenario.cpu_hz),
            unstable_penalty=float(scenario.unstable_penalty),
        )
        for name in out.__dataclass_fields__:
            val = getattr(out, name)
            if isinstance(val, np.ndarray):
                val.setflags(write=False)
        return out

    @property
    def n_loops(self) -> int:
        return int(self.n_state.size)


# -- cost models ---------------------------------------------------------------------------
class CostModel:
    """A cost model: each cycle, per-loop task bits -> per-loop excess cost (finite, >= 0).

    The seam for new models (a simulated plant, say): subclass, register with
    :func:`sc3env.scenario.register_cost_mode`, and select with ``cost_mode=name``.
    Arrays are batched: ``batch + (K,)`` with ``batch = ()`` for one env, ``(N,)`` for N.

    * ``__init__(consts, batch)``; :attr:`obs_features` per-loop observation features.
    * :meth:`reset` with one generator per env (drawn from the env's ``np_random``).
    * :meth:`step` returns the excess cost; :attr:`info` extra per-loop arrays of the step.
    * :meth:`observe`: ``batch + (obs_features * K,)`` values in [-1, 1] (feature-major).
    """

    obs_features: int = 0

    def __init__(self, consts: LoopConstants, batch: tuple[int, ...]) -> None:
        self.consts = consts
        self.batch = batch
        self.info: dict[str, np.ndarray] = {}

    def reset(self, rngs: Sequence[np.random.Generator]) -> None:
        """Start an episode (``rngs``: one per env)."""

    def step(self, task_bits: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def observe(self) -> np.ndarray:
        return np.empty((*self.batch, 0), dtype=np.float32)


class StationaryCost(CostModel):
    """The paper's bound each cycle (eq. (9)), capped at a finite penalty.

    ``e_k = lqr_scale_k / (2^(2 (D_k - log2|det A_k|) / n_k) - 1)`` (:func:`excess_cost`)
    and ``cost_k = min(e_k, P_k)`` with ``P_k = unstable_penalty * lqr_scale_k``. An
    unstable loop-cycle (``D_k <= log2|det A_k|``, eq. (10)) costs ``P_k``.
    """

    def __init__(self, consts: LoopConstants, batch: tuple[int, ...]) -> None:
        super().__init__(consts, batch)
        c = consts
        shape = (*batch, c.n_loops)

        def full(x: np.ndarray | float) -> np.ndarray:
            return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), shape))

        self._coef = full(2.0 * _LN2 / c.n_state)
        # min(s / m, s p) = s / max(m, 1/p) for m = 2^(2 (D - a)/n) - 1 > 0, and for m <= 0
        # (unstable) it gives s p: one maximum caps, and no division by <= 0 occurs.
        self._inv_penalty = full(1.0 / c.unstable_penalty)
        self._z_max = full(700.0)  # e^700 is finite: huge margins give e ~ 0, not overflow
        self._scale = full(c.lqr_scale)
        self._a = full(c.log2_det_a)

    def step(self, task_bits: np.ndarray) -> np.ndarray:
        z = np.subtract(task_bits, self._a)
        np.multiply(z, self._coef, out=z)
        np.minimum(z, self._z_max, out=z)
        np.expm1(z, out=z)
        np.maximum(z, self._inv_penalty, out=z)
        return np.divide(self._scale, z, out=z)


class DynamicCost(CostModel):
    """The entropy-power recursion of ``shared/notes/model.md`` section 4 (a modelling choice).

    ``N_{i+1} = |det A|^(2/n) 2^(-2 D_i / n) N_i + N(v)`` (:func:`dynamic_entropy_step`),
    excess ``n |det M|^(1/n) (N_{i+1} - N(v))`` (:func:`dynamic_cost` minus ``tr(Sigma S)``).
    Each episode starts at ``N_0 = N(v)`` (the state known up to one cycle of process noise).
    ``N`` is capped at ``N_cap = (1 + unstable_penalty) N(v)``, so the excess never exceeds
    the stationary penalty ``P_k`` and nothing overflows; capped loop-cycles are flagged in
    ``info["entropy_capped"]``. For constant ``D`` the fixed point gives the paper's bound.
    Observation feature: ``2 log(N / N(v)) / log(1 + unstable_penalty) - 1`` in [-1, 1].
    """

    obs_features = 1

    def __init__(self, consts: LoopConstants, batch: tuple[int, ...]) -> None:
        super().__init__(consts, batch)
        c = consts
        if np.any(c.noise_entropy_power <= 0):
            raise ValueError("lqr_scale must be > 0 for every loop in cost_mode='dynamic'")
        self._nv = c.noise_entropy_power
        self._cap = (1.0 + c.unstable_penalty) * self._nv
        self._log_span = math.log1p(c.unstable_penalty)
        self.entropy = np.broadcast_to(self._nv, (*batch, c.n_loops)).copy()

    def reset(self, rngs: Sequence[np.random.Generator]) -> None:
        self.entropy = np.broadcast_to(self._nv, (*self.batch, self.consts.n_loops)).copy()

    def step(self, task_bits: np.ndarray) -> np.ndarray:
        c = self.consts
        with np.errstate(over="ignore"):  # a huge growth factor only hits the cap below
            n_next = dynamic_entropy_step(
                self.entropy, task_bits, c.n_state, c.log2_det_a, c.noise_entropy_power
            )
        capped = n_next > self._cap
        n_next = np.minimum(n_next, self._cap)
        self.entropy = n_next
        self.info = {"entropy_power": n_next.copy(), "entropy_capped": capped}
        cost = dynamic_cost(n_next, c.n_state, c.det_m_root, c.noise_entropy_power, c.lqr_floor)
        return np.maximum(cost - c.lqr_floor, 0.0)

    def observe(self) -> np.ndarray:
        x = np.log(self.entropy / self._nv) * (2.0 / self._log_span) - 1.0
        return np.clip(x, -1.0, 1.0).astype(np.float32)


def resolve_cost_model(name: str) -> type[CostModel]:
    """The :class:`CostModel` class registered as ``name`` in :data:`COST_MODES`."""
    if name not in COST_MODES:
        raise ValueError(f"cost_mode must be one of {sorted(COST_MODES)}, got {name!r}")
    module, _, attr = COST_MODES[name].partition(":")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"cost_mode {name!r}: cannot load {COST_MODES[name]} ({err})") from err
    if not (isinstance(cls, type) and issubclass(cls, CostModel)):
        raise ValueError(f"cost_mode {name!r}: {COST_MODES[name]} is not a CostModel subclass")
    return cls


# -- the batched core ----------------------------------------------------------------------
def _static_features(scenario: Scenario, consts: LoopConstants) -> np.ndarray:
    c = consts
    feats = np.stack(
        [
            c.log2_det_a / c.n_state,
            np.log10(c.n_state) / 3.0,
            np.log10(c.rho) / 4.0,
            np.log10(c.alpha_cycles_per_bit) / 4.0,
            np.log10(c.cycle_s / 1e-3) / 3.0,
            np.log10(c.cpu_hz / 1e9) / 3.0,
            np.log10(np.maximum(c.lqr_scale, 1e-3)) / 3.0,
        ]
    )
    return np.clip(feats, -1.0, 1.0).astype(np.float32).reshape(-1)


def gain_center_db(scenario: Scenario) -> float:
    """Centre of the observed-gain normalisation: the mean nominal path gain (dB) of the
    scenario's links (fixed when the env is built)."""
    params = ch.ChannelParams.from_scenario(scenario)
    return float(-np.mean(params.static_path_loss_db))


def _np_sum(vals: list[float]) -> float:
    """``np.add.reduce`` of a 1-D float64 array, bit for bit, from its ``tolist()``.

    numpy's pairwise summation (``pairwise_sum`` in its loops): below 8 terms a plain
    loop from ``-0.0``; up to 128, eight interleaved partial sums; beyond, halves at a
    multiple of 8. :class:`_Core` checks it against numpy for its K (and falls back to
    numpy where it ever disagrees); the vector env reduces with numpy itself.
    """
    n = len(vals)
    if n < 8:
        res = -0.0
        for x in vals:
            res += x
        return res
    return _pairwise(vals, 0, n)


def _pairwise(v: list[float], lo: int, n: int) -> float:
    if n < 8:
        res = -0.0
        for i in range(lo, lo + n):
            res += v[i]
        return res
    if n <= 128:
        r = v[lo : lo + 8]
        end = lo + n - n % 8
        for i in range(lo + 8, end, 8):
            for j in range(8):
                r[j] += v[i + j]
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for i in range(end, lo + n):
            res += v[i]
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise(v, lo, n2) + _pairwise(v, lo + n2, n - n2)


def _np_sum_agrees(n: int, trials: int = 64) -> bool:
    """Whether :func:`_np_sum` reproduces ``np.add.reduce`` on random length-``n`` rows
    of wide dynamic range (reordered sums differ on such data almost surely)."""
    rng = np.random.default_rng(n)
    x = rng.standard_normal((trials, n)) * 10.0 ** rng.uniform(-6.0, 6.0, (trials, n))
    ref = np.add.reduce(x, axis=-1)
    return all(_np_sum(row.tolist()) == r for row, r in zip(x, ref.tolist(), strict=True))


_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def _check_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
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
        a = _clipped(a)
    return a


def _clipped(a: np.ndarray) -> np.ndarray:
    """A new float64 array: ``a`` clipped to [-1, 1]; ValueError on NaN/inf."""
    if not np.all(np.isfinite(a)):
        raise ValueError("action must be finite (got NaN or inf)")
    return np.clip(a, -1.0, 1.0, dtype=np.float64)


class _Core:
    """State and step of a batch of envs (``batch = ()`` for a single env).

    Episode timeline: cycles ``0 .. horizon - 1`` take actions; the observation after the
    last one shows cycle ``horizon``. Channel chunks hold rows for cycles ``c0 - 1 .. c0 +
    C - 1`` (row 0: the cycle before, for delayed CSI).
    """

    def __init__(self, scenario: Scenario, batch: tuple[int, ...], center_db: float) -> None:
        self.scenario = scenario
        self.batch = batch
        self.k = k = scenario.n_loops
        self.consts = c = LoopConstants.from_scenario(scenario)
        self.params = ch.ChannelParams.from_scenario(scenario)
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
        self.chunk_cycles = min(self.horizon + 1, MAX_CHUNK_CYCLES)
        self._static = _static_features(scenario, c)
        self._init_csi(scenario)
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
        n_env = int(np.prod(batch)) if batch else 1
        self._full_obs = (
            not self._has_cost_obs and (self.chunk_cycles + 1) * n_env * self.n_obs < 2**21
        )
        self._fast = not (self.cpu_shared or self.time_action)
        self._bw_only = self.action_shape[-1] == 2 * k
        # Constants of the fused step, materialised at the batch shape: same-shape numpy
        # operations are the cheapest there are (no broadcasting, no scalars).
        shape_k, shape_2k = (*batch, k), (*batch, 2 * k)

        def full(x: np.ndarray | float, shape: tuple[int, ...]) -> np.ndarray:
            return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), shape))

        self._kvec = full(
            np.concatenate([np.full(k, KAPPA_SHARE), np.full(k, -KAPPA_UL)]), shape_2k
        )
        self._inv_weight = full(np.concatenate([_LN2 / c.rho, np.full(k, _LN2)]), shape_2k)
        self._comp = full(c.alpha_cycles_per_bit / (c.rho * c.cpu_hz), shape_k)
        self._inv_rho = full(1.0 / c.rho, shape_k)
        self._bandwidth = full(c.bandwidth_hz, shape_k)
        self._ones = full(1.0, shape_k)
        self._cycle = full(c.cycle_s, shape_k)
        self._floor = full(c.lqr_floor, shape_k)
        self._log2_det_a = full(c.log2_det_a, shape_k)
        self._cpu = full(c.cpu_hz, shape_k)
        self._neg_inv_k = -1.0 / k
        self._shape_2k = shape_2k
        # Scratch buffers of the fused step (never handed out) and views into them.
        self._x = np.empty(shape_2k)  # KAPPA a, then e^(KAPPA a) = [u | v]
        self._one_plus_v = np.empty(shape_k)
        self._y = np.empty(shape_2k)  # c/B, then R ln2
        self._inv = np.empty(shape_2k)  # [1/(rho R_u) | 1/R_d]
        self._g = np.empty(shape_k)
        self._make_views()
        # The stationary cost inline (same operations as StationaryCost.step).
        self._inline_cost = type(self.cost) is StationaryCost
        # Python-side sums replace np.add.reduce for one env where they agree bit for bit.
        self._py_sum = not batch and _np_sum_agrees(k)
        self.last_info: dict[str, np.ndarray] | None = None

    _VIEWS = ("_u", "_v", "_inv_u", "_inv_d", "_gains_ul", "_gains_dl")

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
        # Large-scale gains are kept per cycle only where they vary (mobility, shadowing).
        self._large_varies = self.params.mobility != "none" or self.params.shadowing_varies
        nl = self.params.n_fading_links
        self._csi_normals = (2 * nl * self.k if self.csi_nmse > 0 else 0) + (
            2 * self.k if self.csi_noise_std_db > 0 else 0
        )

    def _make_views(self) -> None:
        """Views into the scratch buffers and the chunk's gains (made once, not per step)."""
        k = self.k
        self._u = self._x[..., :k]
        self._v = self._x[..., k:]
        self._inv_u = self._inv[..., :k]
        self._inv_d = self._inv[..., k:]
        if hasattr(self, "_gains"):
            self._gains_ul = self._gains[..., :k]
            self._gains_dl = self._gains[..., k:]

    def __getstate__(self) -> dict[str, Any]:
        # Copies (copy.deepcopy, pickle) do not keep views views: rebuild them instead.
        state = self.__dict__.copy()
        for name in self._VIEWS:
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._make_views()

    # -- episode start and channel chunks ------------------------------------------------
    def begin(self, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """Start an episode; ``rngs`` are the envs' ``np_random`` (one per env)."""
        # Dedicated generators, seeded from np_random: the channel (and so the whole
        # trace) depends on the seed only, never on actions.
        seeds = [rng.integers(0, 2**63, size=2) for rng in rngs]
        self._ch_rngs = [np.random.default_rng(int(s[0])) for s in seeds]
        # CSI errors: a stream of their own (a child of the channel's seed), so that CSI
        # settings never move the channel and np_random is consumed as without them.
        self._csi_rngs = [
            np.random.default_rng(np.random.SeedSequence(int(s[0]), spawn_key=(1,))) for s in seeds
        ]
        if type(self.cost).reset is CostModel.reset:  # a model without randomness
            cost_rngs: list[np.random.Generator] = []
        else:
            cost_rngs = [np.random.default_rng(int(s[1])) for s in seeds]
        n_init, m_init = ch.initial_sizes(self.params)
        (n0, m0), (normals, uniforms) = self._draw(n_init, m_init)
        state = ch.initial_state_from(self.params, n0, m0)
        self._ch_state = state
        gain0 = ch.power_gain(self.params, state).reshape((*self.batch, 2 * self.k))
        large0 = ch.large_scale_gain(self.params, state)
        self._meas = None  # measured CSI rows (the first chunk measures cycle 0 too)
        self._first_parts = (large0, state.fading, state.los_phase)
        self._abs0 = 0  # episode cycle of the chunk's row 0
        self._start_chunk(gain0, normals, uniforms)
        self.cost.reset(cost_rngs)
        self.t = 0
        self.last_info = None
        return self._observe(1)

    def _draw(self, n_init: int = 0, m_init: int = 0) -> tuple[tuple[np.ndarray, ...], ...]:
        """One batch of normals and one of uniforms per env: ``n_init`` / ``m_init`` for an
        initial state first, then a chunk's innovations, cycle-major.

        Returns ``((init normals B + (n_init,), init uniforms), (chunk normals (C,) + B +
        (nn + csi,), chunk uniforms (C,) + B + (nu,)))``.
        """
        nn, nu = self.params.innovation_sizes
        csi = 0  # CSI noise has its own stream (_draw_csi); the channel draws only its own
        c = self.chunk_cycles
        rngs = self._ch_rngs
        if not self.batch:
            x = rngs[0].standard_normal(n_init + c * (nn + csi))
            y = rngs[0].random(m_init + c * nu)
            return (x[:n_init], y[:m_init]), (
                x[n_init:].reshape(c, nn + csi),
                y[m_init:].reshape(c, nu),
            )
        # Each env fills its own row (the same numbers as a single env draws), and the
        # chunk is a cycle-major view of the rows: no stacking copies.
        n_env = len(rngs)
        normals = np.empty((n_env, n_init + c * (nn + csi)))
        uniforms = np.empty((n_env, m_init + c * nu))
        for r, xs, ys in zip(rngs, normals, uniforms, strict=True):
            r.standard_normal(out=xs)
            r.random(out=ys)
        init = (normals[:, :n_init], uniforms[:, :m_init])
        chunk = (
            normals[:, n_init:].reshape(n_env, c, nn + csi).transpose(1, 0, 2),
            uniforms[:, m_init:].reshape(n_env, c, nu).transpose(1, 0, 2),
        )
        return init, chunk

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
    ) -> np.ndarray:
        """Normalized observed gains (float64, in [-1, 1]) of cycles ``(R,) + B + (2K,)``."""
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
        seen_db = 10.0 * np.log10(np.maximum(seen_g, 1e-300))
        if self.csi_noise_std_db > 0:
            seen_db = seen_db + self.csi_noise_std_db * z[..., col:]
        seen = np.subtract(seen_db, self.center_db, out=seen_db)
        np.divide(seen, GAIN_SPAN_DB, out=seen)
        np.maximum(seen, -1.0, out=seen)
        np.minimum(seen, 1.0, out=seen)
        return seen

    def _start_chunk(
        self,
        gain_before: np.ndarray,
        normals: np.ndarray | None = None,
        uniforms: np.ndarray | None = None,
    ) -> None:
        """Generate the next ``chunk_cycles`` cycles of channel (rows 1..C; row 0 is the
        cycle before) from the chunk's draws ``(C,) + B + (n,)`` (drawn here if not given)."""
        if normals is None or uniforms is None:
            _, (normals, uniforms) = self._draw()
        n = self.chunk_cycles
        nn, nu = self.params.innovation_sizes
        self._ch_state, gains, parts = ch.simulate(
            self.params, self._ch_state, normals[..., :nn], uniforms[..., :nu], parts=True
        )
        gains = gains.reshape((n, *self.batch, 2 * self.k))
        meas_new = self._measure(gains, parts.large, parts.fading, parts.los_phase)
        pad = self._csi_pad
        if self._meas is None:  # episode start: measure cycle 0, shown for earlier cycles too
            large0, fading0, los0 = self._first_parts
            m0 = self._measure(gain_before[None], large0[None], fading0[None], los0)
            self._meas = np.concatenate([np.repeat(m0, pad + 1, axis=0), meas_new])
            self._large_seen = large0.reshape((*self.batch, 2 * self.k))
            if self._large_varies:
                rows = np.repeat(self._large_seen[None], pad + 1, axis=0)
                self._large_seen = np.concatenate([rows, self._large_rows(parts, n)])
        else:
            self._abs0 += n
            self._meas = np.concatenate([self._meas[-(pad + 1) :], meas_new])
            if self._large_varies:
                tail = self._large_seen[-(pad + 1) :]
                self._large_seen = np.concatenate([tail, self._large_rows(parts, n)])
        gains = np.concatenate([gain_before[None], gains])
        gains.setflags(write=False)
        self._gains = gains
        self._gains_ul = gains[..., : self.k]  # views: info rows without per-step slicing
        self._gains_dl = gains[..., self.k :]
        self._snr = gains * self.consts.snr_per_gain_hz
        # Observed gains of row r: the measurement of cycle r - csi_delay (self._meas row
        # pad + r - delay), rounded to float32; row 0 is never observed.
        delay = self.csi_delay
        chan = np.zeros(gains.shape, dtype=np.float32)
        chan[1:] = self._meas[pad + 1 - delay : pad + n + 1 - delay]
        self._chan_obs = chan
        self._csi_rows = self._csi_blocks(n) if self.n_csi_obs else None
        if self._full_obs:
            obs = np.empty((n + 1, *self._obs_template.shape), dtype=np.float32)
            obs[...] = self._obs_template
            obs[..., : 2 * self.k] = chan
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
        obs[..., : 2 * self.k] = self._chan_obs[row]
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
        """One SC³ cycle for a checked action (:func:`_check_action`); returns ``(obs,
        reward, info)``. The batch path: :meth:`single_step` is its twin for one env (the
        same operations element for element, hence the same bits)."""
        row = self._row
        snr = self._snr[row]
        if self._fast:
            b_u, b_d, cpu, t_u, t_c, t_d, bits_ul, bits_dl, d = self._fast_cycle(a, snr)
        else:
            b_u, b_d, cpu, t_u, t_c, t_d, bits_ul, bits_dl, d = self._general_cycle(a, snr)
        excess = self.cost.step(d)
        info = {
            "gain_ul": self._gains_ul[row],
            "gain_dl": self._gains_dl[row],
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
        if self.cost.info:
            info.update(self.cost.info)
        self.last_info = info
        if self.batch:
            reward = np.add.reduce(excess, -1) * self._neg_inv_k
        elif self._py_sum:
            reward = _np_sum(excess.tolist()) * self._neg_inv_k
        else:
            reward = float(np.add.reduce(excess)) * self._neg_inv_k
        self._advance(row)
        return self._observe(self._row), reward, info

    def _advance(self, row: int) -> None:
        """Next cycle (a new channel chunk when this one is used up)."""
        self.t += 1
        row += 1
        if row > self.chunk_cycles:
            self._start_chunk(self._gains[-1])
            row = 1
        self._row = row

    def _fast_cycle(self, a: np.ndarray, snr: np.ndarray) -> tuple[np.ndarray, ...]:
        """Closed form, per-loop CPU: a fused transcription of bandwidth_map (the same
        operation sequence, so bitwise equal), rate_bps and optimal_times over flat UL|DL
        arrays (checked against them in the tests)."""
        k = self.k
        x, u, v = self._x, self._u, self._v
        np.multiply(a, self._kvec, x)
        np.exp(x, x)
        bw = np.empty(self._shape_2k)
        b_u = bw[..., :k]
        b_d = bw[..., k:]
        if self.batch:
            den = np.add.reduce(u, axis=-1, keepdims=True)
        elif self._py_sum:
            den = _np_sum(u.tolist())
        else:
            den = np.add.reduce(u)
        np.divide(u, den, b_u)  # loop shares w = softmax(KAPPA_SHARE a_share)
        np.multiply(b_u, self._bandwidth, b_u)
        np.divide(b_u, np.add(v, self._ones, self._one_plus_v), b_u)  # B_u = B w phi
        np.multiply(b_u, v, b_d)  # B_d = B w (1 - phi) = B_u e^(-KAPPA_UL a_ul)
        # R ln2 = B ln(1 + c/B) (eq. (4)); inv = [1/(rho R_u), 1/R_d].
        y = np.divide(snr, bw, self._y)
        np.log1p(y, y)
        np.multiply(y, bw, y)
        np.divide(self._inv_weight, y, self._inv)
        inv_u, inv_d = self._inv_u, self._inv_d
        # G = 1/(rho R_u) + 1/R_d + alpha/(rho f), D* = T/G, t_u* = D*/(rho R_u),
        # t_d* = D*/R_d, t_c* = D* alpha/(rho f) (Theorem 1, eqs. (16)-(17)).
        g = np.add(inv_u, inv_d, self._g)
        np.add(g, self._comp, g)
        d = np.divide(self._cycle, g)
        t_u = np.multiply(inv_u, d)
        t_c = np.multiply(self._comp, d)
        t_d = np.multiply(inv_d, d)
        bits_ul = np.multiply(self._inv_rho, d)
        return b_u, b_d, self._cpu.copy(), t_u, t_c, t_d, bits_ul, d, d  # bits_dl = D

    def single_step(self) -> Any:
        """The step of one env as a closure over this core's arrays (no attribute look-ups
        on the hot path): ``f(action) -> (obs, reward, terminated, truncated, info)``,
        the action unchecked. The same operations as :meth:`step` (closed form, per-loop
        CPU, stationary cost inlined); other configurations go through :meth:`step`."""
        if self.batch:
            raise ValueError("single_step is for a core without batch dims")
        shape = self.action_shape
        if not (self._fast and self._inline_cost and self._py_sum and self._full_obs):

            def generic(action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
                obs, reward, info = self.step(_check_action(action, shape))
                return obs, float(reward), False, self.t >= self.horizon, info

            return generic

        core = self
        k = self.k
        ndarray, float_dtypes, np_array, float64 = np.ndarray, _FLOAT_DTYPES, np.array, np.float64
        multiply, divide, add, exp, log1p = np.multiply, np.divide, np.add, np.exp, np.log1p
        subtract, minimum, maximum, expm1, greater = (
            np.subtract,
            np.minimum,
            np.maximum,
            np.expm1,
            np.greater,
        )
        empty, np_sum = np.empty, _np_sum
        x, u, v, one_plus_v, y, inv, inv_u, inv_d, g = (
            self._x,
            self._u,
            self._v,
            self._one_plus_v,
            self._y,
            self._inv,
            self._inv_u,
            self._inv_d,
            self._g,
        )
        kvec, bandwidth, ones = self._kvec, self._bandwidth, self._ones
        inv_weight = self._inv_weight
        comp, cycle, inv_rho, cpu = self._comp, self._cycle, self._inv_rho, self._cpu
        floor, log2_det_a, neg_inv_k = self._floor, self._log2_det_a, self._neg_inv_k
        cost = self.cost
        c_a, c_coef, c_zmax, c_invp, c_scale = (
            cost._a,
            cost._coef,
            cost._z_max,
            cost._inv_penalty,
            cost._scale,
        )
        horizon, chunk = self.horizon, self.chunk_cycles
        shape_2k = self._shape_2k

        def step(action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
            # _check_action, inlined.
            if type(action) is ndarray and action.dtype in float_dtypes:
                a = action
            else:
                a = np_array(as_action_array(action), dtype=float64)
            if a.shape != shape:
                raise ValueError(f"action must have shape {shape}, got {a.shape}")
            vals = a.tolist()
            total = sum(vals)
            if not (total == total and min(vals) >= -1.0 and max(vals) <= 1.0):
                a = _clipped(a)
            row = core._row
            # _fast_cycle, inlined.
            multiply(a, kvec, x)
            exp(x, x)
            bw = empty(shape_2k)
            b_u = bw[:k]
            b_d = bw[k:]
            divide(u, np_sum(u.tolist()), b_u)
            multiply(b_u, bandwidth, b_u)
            divide(b_u, add(v, ones, one_plus_v), b_u)
            multiply(b_u, v, b_d)
            divide(core._snr[row], bw, y)
            log1p(y, y)
            multiply(y, bw, y)
            divide(inv_weight, y, inv)
            add(inv_u, inv_d, g)
            add(g, comp, g)
            d = divide(cycle, g)
            # StationaryCost.step, inlined.
            z = subtract(d, c_a)
            multiply(z, c_coef, z)
            minimum(z, c_zmax, out=z)
            expm1(z, z)
            maximum(z, c_invp, out=z)
            excess = divide(c_scale, z, z)
            info = {
                "gain_ul": core._gains_ul[row],
                "gain_dl": core._gains_dl[row],
                "bandwidth_ul_hz": b_u,
                "bandwidth_dl_hz": b_d,
                "cpu_hz": cpu.copy(),
                "time_ul_s": multiply(inv_u, d),
                "time_comp_s": multiply(comp, d),
                "time_dl_s": multiply(inv_d, d),
                "task_bits": d,
                "lqr_cost": add(excess, floor),
                "stable": greater(d, log2_det_a),
                "excess_cost": excess,
                "bits_ul": multiply(inv_rho, d),
                "bits_dl": d,
            }
            core.last_info = info
            t = core.t = core.t + 1
            row += 1
            if row > chunk:
                core._start_chunk(core._gains[-1])
                row = 1
            core._row = row
            reward = np_sum(excess.tolist()) * neg_inv_k
            return core._obs_rows[row].copy(), reward, False, t >= horizon, info

        return step

    def _general_cycle(self, a: np.ndarray, snr: np.ndarray) -> tuple[np.ndarray, ...]:
        """Shared CPU and/or action-given times, with the reference functions."""
        k, c, sl = self.k, self.consts, self.slices
        a = np.asarray(a, dtype=np.float64)
        b_u, b_d = bandwidth_map(a[..., sl["share"]], a[..., sl["ul"]], c.bandwidth_hz)
        if self.cpu_shared:
            cpu = c.cpu_pool_hz * softmax(KAPPA_CPU * a[..., sl["cpu"]])
        else:
            cpu = self._cpu.copy()
        c_u, c_d = snr[..., :k], snr[..., k:]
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


def _scenario_from_kwargs(
    scenario: str | Scenario,
    n_loops: int | None,
    cost_mode: str | None,
    time_control: str | None,
    overrides: dict[str, Any],
) -> Scenario:
    kw = dict(overrides)
    if n_loops is not None:
        kw["n_loops"] = n_loops
    if cost_mode is not None:
        kw["cost_mode"] = cost_mode
    if time_control is not None:
        kw["time_control"] = time_control
    return Scenario.load(scenario, **kw)


# -- the env -------------------------------------------------------------------------------
class MultiLoopEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    ## Description

    K sensing-communication-computing-control (SC³) loops share one cell. Each loop is a
    *virtual user*: its sensor uploads raw data to the computing center (UL), which
    computes a command and sends it to the actuator (DL), once per control cycle (Fang et
    al., the paper; ``shared/notes/model.md``). A loop stays stable only if the task
    information ``D = min(rho D_u, D_d)`` delivered per cycle exceeds its intrinsic entropy
    rate ``log2|det A|``, and its LQR cost falls as ``D`` grows (the paper's eq. (9)). Each
    step is one SC³ cycle of every loop: the agent splits the cell's bandwidth (and, where
    shared, the computing center's CPU) among the loops' ULs and DLs; within each loop's
    cycle, time follows the paper's closed form (Theorem 1) unless
    ``time_control="action"``. Channels vary from cycle to cycle (path loss, log-normal
    shadowing, Gauss-Markov Rayleigh/Rician fading, optional mobility) and never depend on
    the actions: the same seed gives every scheme the same channels.

    ## Action Space

    ``Box(-1, 1, (A,), float32)``, ``A = 2K`` (+K with a shared CPU, +3K with
    ``time_control="action"``), laid out ``[a_share (K), a_ul (K), a_cpu (K), a_time (3K,
    loop-major ul, comp, dl)]`` and mapped (:mod:`sc3env.action`) to

    - bandwidth ``B_u,k = B w_k phi_k``, ``B_d,k = B w_k (1 - phi_k)`` with loop shares
      ``w = softmax(5 a_share)`` (any two within a factor e^10; at least
      ``e^-10 / (e^-10 + K - 1)``) and UL fractions ``phi = sigmoid(6 a_ul)`` in
      ``[0.0025, 0.9975]``; the whole cell bandwidth is always allocated;
    - CPU ``f = f_max softmax(5 a_cpu)`` (shared computing center);
    - times ``(t_u, t_c, t_d)_k = T_k softmax(5 a_time[k])``; bits are then
      ``D_u = min(t_u R_u, t_c f / alpha)`` (the compute slot caps processing), ``D_d = t_d
      R_d``.

    Out-of-range values are clipped; NaN/inf or a wrong shape raise ``ValueError``.
    ``env.unwrapped.allocation_to_action(B_u, B_d, cpu_hz=..., time_fractions=...)`` gives
    the action that realises an allocation (relative 1e-6 after float32 rounding).

    ## Observation Space

    ``Box(-1, 1, (9K + C,) or (10K + C,), float32)``, feature-major blocks of K loops
    (``C`` = 0 unless CSI features are on, below):

    | Index          | Observation (per loop k)                                   | Min | Max |
    |----------------|------------------------------------------------------------|-----|-----|
    | 0 .. K-1       | UL gain ``(10 log10 g_u - c0) / 50 dB``                     | -1  | 1   |
    | K .. 2K-1      | DL gain ``(10 log10 g_d - c0) / 50 dB``                     | -1  | 1   |
    | 2K .. 3K-1     | ``log2_det_a / n_state``                                    | -1  | 1   |
    | 3K .. 4K-1     | ``log10(n_state) / 3``                                      | -1  | 1   |
    | 4K .. 5K-1     | ``log10(rho) / 4``                                          | -1  | 1   |
    | 5K .. 6K-1     | ``log10(alpha_cycles_per_bit) / 4``                         | -1  | 1   |
    | 6K .. 7K-1     | ``log10(cycle_s / 1 ms) / 3``                               | -1  | 1   |
    | 7K .. 8K-1     | ``log10(cpu_hz / 1 GHz) / 3`` (pool / K when shared)        | -1  | 1   |
    | 8K .. 9K-1     | ``log10(lqr_scale) / 3``                                    | -1  | 1   |
    | 9K .. 10K-1    | dynamic mode: ``2 log(N / N(v)) / log(1 + penalty) - 1``    | -1  | 1   |
    | next K         | CSI features on: age of the shown CSI, ``age / 16``         | 0   | 1   |
    | next 2K W      | ``csi_history=W``: UL, DL gains of the cycle 1, ..., W older | -1  | 1   |

    All clipped to [-1, 1]. ``c0`` (``env.unwrapped.gain_center_db``) is the scenario's mean
    nominal path gain in dB, fixed when the env is built. The gains are those of the cycle
    the next action applies to, or with ``csi_delay=d`` (0..16) those of ``d`` cycles
    before (at an episode's start the first cycle's, and the age says so: ``min(d, t +
    1)`` before action ``t``). CSI errors change only what is seen, never the channel (a
    random stream of their own): ``csi_estimation_nmse=e`` shows the power of an MMSE
    estimate of the diffuse fading with normalized error ``e``; ``csi_noise_std_db`` adds
    Gaussian noise in dB. The CSI features (the age block, then the history) appear when
    ``csi_age_feature=True``, or by default (``None``) when any of ``csi_delay``,
    ``csi_history``, ``csi_noise_std_db``, ``csi_estimation_nmse`` is set: the default
    observation is unchanged. ``env.unwrapped.csi_statistics()`` gives what causal schemes
    may be granted as known statistics (``docs/csi.md``). True gains:
    ``env.unwrapped.current_gain_ul`` / ``_dl``.

    ## Rewards

    ``-sum_k excess_k / K``: the cost above each loop's full-information floor
    ``tr(Sigma S)``. ``cost_mode="stationary"``: the paper's bound per cycle, capped at
    ``P_k = unstable_penalty * lqr_scale_k`` (default 100): an unstable loop-cycle costs
    ``P_k`` and has ``info["stable"] = False``. ``cost_mode="dynamic"``: the entropy-power
    recursion of the note's section 4, from ``N_0 = N(v)``, its state capped at
    ``(1 + unstable_penalty) N(v)`` (flag ``info["entropy_capped"]``).

    Units: the reward is minus the *mean* excess per loop of one cycle. Reports
    (``evaluate.py compare``, column ``summed_excess_cost``) and TensorBoard's
    ``eval/summed_excess_cost`` show the *summed* excess ``sum_k excess_k`` (``-K`` times
    the reward); ``*/env_reward_per_cycle`` is the reward itself and SB3's
    ``rollout/ep_rew_mean`` an episode's sum of it (``horizon`` times the per-cycle value).

    ## Starting State

    Each reset draws a new channel trace (initial fading, shadowing, positions and all the
    innovations) from a generator seeded from ``np_random``; the dynamic state starts at
    ``N(v)``.

    ## Episode End

    Truncation after ``horizon`` cycles (default 200). ``terminated`` is always ``False``:
    an unstable loop is penalised, not terminal.

    ## Info

    Per-loop arrays (shape ``(K,)``): ``gain_ul``, ``gain_dl`` (true linear power gains of
    the cycle), ``bandwidth_ul_hz``, ``bandwidth_dl_hz``, ``cpu_hz``, ``time_ul_s``,
    ``time_comp_s``, ``time_dl_s``, ``task_bits``, ``lqr_cost`` (excess + floor),
    ``stable``, ``excess_cost``, ``bits_ul`` (raw UL bits uploaded and processed),
    ``bits_dl``; dynamic mode adds ``entropy_power``, ``entropy_capped``.

    ## Arguments

    ```python
    >>> import gymnasium as gym, sc3env
    >>> env = gym.make("sc3env/MultiLoop-v0", n_loops=4, scenario="default")
    >>> obs, info = env.reset(seed=0, options={"fading": "rician"})

    ```

    | Parameter      | Type                | Default     | Description                       |
    |----------------|---------------------|-------------|-----------------------------------|
    | `n_loops`      | `int \\| None`       | `None`      | K (None: the preset's, default 4) |
    | `scenario`     | `str \\| Scenario`   | `"default"` | preset, TOML/YAML path, Scenario  |
    | `cost_mode`    | `str \\| None`       | `None`      | `"stationary"` or `"dynamic"`     |
    | `time_control` | `str \\| None`       | `None`      | `"closed_form"` or `"action"`     |
    | `render_mode`  | `str \\| None`       | `None`      | `"ansi"` or `"rgb_array"`         |
    | `**overrides`  |                     |             | Scenario / per-loop fields        |

    Presets: ``paper`` (the paper's single loop, static channel), ``default`` (4
    heterogeneous loops), ``dense`` (16). ``None`` for ``cost_mode``/``time_control`` keeps
    the scenario's (``"stationary"``/``"closed_form"`` in all presets). Another ``n_loops``
    cycles the preset's loops (distances varied) and scales the cell's bandwidth and shared
    CPU with it. Per-loop overrides take a scalar or K values (``loop_cpu_hz`` for each
    loop's CPU).

    ``reset(options={...})`` overrides scenario fields for that episode (not those that
    change the spaces).

    ## Vectorized environment

    ``gym.make_vec("sc3env/MultiLoop-v0", num_envs=N, vectorization_mode="vector_entry_point")``
    gives :class:`sc3env.vector.MultiLoopVectorEnv`, batched numpy, equal to N single envs
    seeded alike (autoreset ``NEXT_STEP``).

    ## Version History

    * v0: Initial release.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        n_loops: int | None = None,
        scenario: str | Scenario = "default",
        cost_mode: str | None = None,
        time_control: str | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._base_scenario = _scenario_from_kwargs(
            scenario, n_loops, cost_mode, time_control, overrides
        )
        self.gain_center_db = gain_center_db(self._base_scenario)
        self._core = _Core(self._base_scenario, (), self.gain_center_db)
        self.action_space = spaces.Box(-1.0, 1.0, self._core.action_shape, dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, (self._core.n_obs,), dtype=np.float32)
        self._step = self._core.single_step()

    def __getstate__(self) -> dict[str, Any]:
        # The step closure is rebuilt on the copy's own core (copy.deepcopy, pickle).
        state = self.__dict__.copy()
        state.pop("_step", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._step = self._core.single_step()

    # -- public views --------------------------------------------------------------------
    @property
    def scenario(self) -> Scenario:
        """The scenario of the current episode."""
        return self._core.scenario

    @property
    def loops(self) -> tuple[LoopConfig, ...]:
        """Per-loop configurations as the cell sees them (:attr:`Scenario.effective_loops`)."""
        return self._core.scenario.effective_loops

    @property
    def n_loops(self) -> int:
        return self._core.k

    @property
    def current_gain_ul(self) -> np.ndarray:
        """True UL linear power gains of the cycle the next action is applied to, (K,)."""
        return self._core.current_gains[: self._core.k]

    @property
    def current_gain_dl(self) -> np.ndarray:
        """True DL linear power gains of the cycle the next action is applied to, (K,)."""
        return self._core.current_gains[self._core.k :]

    @property
    def entropy_state(self) -> np.ndarray | None:
        """Dynamic mode: each loop's entropy power ``N_i`` (``None`` otherwise)."""
        entropy = getattr(self._core.cost, "entropy", None)
        return None if entropy is None else entropy.copy()

    @property
    def cycle(self) -> int:
        """Cycles completed in this episode."""
        return self._core.t

    def csi_statistics(self) -> dict[str, Any]:
        """Known CSI statistics for causal schedulers (``docs/csi.md``): the large-scale
        gain of the cycle whose CSI the observation shows (UL | DL, ``(2K,)``), the fading
        model and per-cycle coefficient, and the CSI settings; never a small-scale gain."""
        return self._core.csi_statistics()

    def action_to_allocation(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """:func:`sc3env.action.action_to_allocation` with this env's configuration."""
        return _action_to_allocation(self._core, action)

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
        return _allocation_to_action(
            self._core, bandwidth_ul_hz, bandwidth_dl_hz, cpu_hz, time_fractions
        )

    # -- Gymnasium API -------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        core = _core_for_options(self._core, self._base_scenario, options, (), self.gain_center_db)
        if core is not self._core:
            self._core = core
            self._step = core.single_step()
        obs = core.begin([self.np_random])
        return obs, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return self._step(action)

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='ansi' or 'rgb_array'"
            )
            return None
        if self.render_mode == "ansi":
            return render_ansi(self._core)
        return render_rgb(self._core)


# -- helpers shared with the vector env ----------------------------------------------------
_SPACE_FIELDS = ("cpu_mode", "time_control")


def _core_for_options(
    core: _Core,
    base: Scenario,
    options: dict[str, Any] | None,
    batch: tuple[int, ...],
    center_db: float,
) -> _Core:
    """The core for an episode: the constructor's scenario, or it with ``options`` applied."""
    if not options:
        if core.scenario is base:
            return core
        return _Core(base, batch, center_db)
    scenario = base.replace(**options)
    new = _Core(scenario, batch, center_db)
    if new.action_shape != core.action_shape or new.n_obs != core.n_obs:
        raise ValueError(
            "reset options may not change the action or observation space "
            f"(n_loops, loops, {', '.join(_SPACE_FIELDS)}, cost_mode): got {sorted(options)}"
        )
    return new


def _action_to_allocation(core: _Core, action: np.ndarray) -> dict[str, np.ndarray]:
    """:func:`sc3env.action.action_to_allocation` with the configuration of ``core``."""
    c = core.consts
    return action_to_allocation(
        action,
        n_loops=core.k,
        bandwidth_hz=c.bandwidth_hz,
        cpu_hz=c.cpu_pool_hz if core.cpu_shared else c.cpu_hz,
        cpu_shared=core.cpu_shared,
        time_control=core.scenario.time_control,
        cycle_s=c.cycle_s,
    )


def _allocation_to_action(
    core: _Core,
    bandwidth_ul_hz: np.ndarray,
    bandwidth_dl_hz: np.ndarray,
    cpu_hz: np.ndarray | None,
    time_fractions: np.ndarray | None,
) -> np.ndarray:
    b_u = np.asarray(bandwidth_ul_hz, dtype=float)
    if core.cpu_shared:
        if cpu_hz is None:
            cpu_hz = np.full(b_u.shape, core.consts.cpu_pool_hz / core.k)
    else:
        cpu_hz = None
    if core.time_action:
        if time_fractions is None:
            raise ValueError("time_fractions (K, 3) are required with time_control='action'")
    else:
        time_fractions = None
    return allocation_to_action(b_u, bandwidth_dl_hz, cpu_hz=cpu_hz, time_fractions=time_fractions)


def _last_rows(core: _Core) -> dict[str, np.ndarray] | None:
    info = core.last_info
    if info is None:
        return None
    if core.batch:
        return {k: np.asarray(v)[0] for k, v in info.items()}
    return info


def render_ansi(core: _Core) -> str:
    """A text table of the last cycle (the first env of a batch)."""
    info = _last_rows(core)
    head = f"cycle {core.t}/{core.horizon}  scenario {core.scenario.name}  K={core.k}"
    if info is None:
        return head + "  (no step yet)\n"
    lines = [
        head,
        f"{'loop':>4} {'B_u kHz':>9} {'B_d kHz':>9} {'f GHz':>7} {'D bits':>9} "
        f"{'excess':>10} {'stable':>6} {'g_u dB':>8} {'g_d dB':>8}",
    ]
    for i in range(core.k):  # rendering only, not the step path
        lines.append(
            f"{i:>4} {info['bandwidth_ul_hz'][i] / 1e3:9.2f} "
            f"{info['bandwidth_dl_hz'][i] / 1e3:9.2f} "
            f"{info['cpu_hz'][i] / 1e9:7.3f} {info['task_bits'][i]:9.1f} "
            f"{info['excess_cost'][i]:10.4g} {bool(info['stable'][i])!s:>6} "
            f"{10 * math.log10(info['gain_ul'][i]):8.1f} {10 * math.log10(info['gain_dl'][i]):8.1f}"
        )
    lines.append(f"reward {-float(np.mean(info['excess_cost'])):.6g}")
    return "\n".join(lines) + "\n"


def render_rgb(core: _Core) -> np.ndarray:
    """Per-loop allocation (UL/DL bandwidth) and excess-cost bars, as an RGB array."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    info = _last_rows(core)
    k = core.k
    fig = Figure(figsize=(6.4, 3.6), dpi=80)
    canvas = FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    idx = np.arange(k)
    if info is not None:
        bu = np.asarray(info["bandwidth_ul_hz"]) / 1e3
        bd = np.asarray(info["bandwidth_dl_hz"]) / 1e3
        ax1.bar(idx, bu, color="tab:blue", label="UL")
        ax1.bar(idx, bd, bottom=bu, color="tab:orange", label="DL")
        ex = np.asarray(info["excess_cost"])
        colors = np.where(np.asarray(info["stable"]), "tab:green", "tab:red")
        ax2.bar(idx, ex, color=list(colors))
        ax1.legend(loc="upper right", fontsize=7)
    ax1.set_title("bandwidth (kHz)", fontsize=9)
    ax2.set_title(f"excess cost, cycle {core.t}", fontsize=9)
    for ax in (ax1, ax2):
        ax.set_xlabel("loop", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
