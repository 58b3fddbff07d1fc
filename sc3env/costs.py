"""Cost models of the env: per-loop task bits of a cycle -> per-loop excess cost.

The seam for new models: subclass :class:`CostModel`, register it with
:func:`sc3env.scenario.register_cost_mode` and select it with ``cost_mode=name``. The
paper's stationary bound and the entropy-power recursion live here; the simulated plant
(:mod:`sc3env.plant_sim`) is registered the same way.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Sequence

import numpy as np

from sc3env.constants import LoopConstants
from sc3env.control import dynamic_cost, dynamic_entropy_step
from sc3env.scenario import COST_MODES

__all__ = ["CostModel", "DynamicCost", "StationaryCost", "resolve_cost_model"]

_LN2 = math.log(2.0)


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
    """The entropy-power recursion of ``docs/model.md`` (dynamic cost; a modelling choice).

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
