"""Requirement-aware action (and observation) structure for the learning schedulers.

One concept (hence its size): the requirement map between a policy and the env, with its
quantile floors and the wrappers that put it into training and deployment.

Physics-informed, not privileged: everything here is computed from the *observation*
(the observed, possibly delayed or noisy, channel gains) and the scenario's static loop
configurations, never from the env's true state (``current_gain_*``).

**Requirement.** From the observed gains ``g`` each loop's SNR coefficients are
``c = P g / N0`` (:meth:`sc3env.LoopConfig.snr_coefficients_hz`), and the least total
bandwidth that keeps its excess cost at or below the penalty cap (the cost of an unstable
loop-cycle) is :func:`baselines.joint.bandwidth_for_task_bits` at the penalty task bits
``D_P = log2|det A| + n/(2 ln 2) log(1 + 1/unstable_penalty)`` (with the optimal UL/DL split,
Theorem 1). Below it a loop costs its penalty; above it the cost falls steeply.

**Action map** (:class:`RequirementMap`; the policy's action keeps the env's layout and
range, ``Box(-1, 1, (2K,))``):

1. *Floors*: a floored loop's floor is ``floor_scale`` times its requirement, the others'
   is 0; a loop that no bandwidth saves never gets one.
2. *Rest*: the remaining bandwidth ``S = B - sum floors`` (> 0) is split by the policy,
   ``W_k = floor_k + S softmax(KAPPA_SHARE a_share)_k``. So each floored loop gets at least
   its floor whatever the policy does: a deep fade never leaves it unstable by lack of
   bandwidth, and the policy only learns how to share the slack.

   Which loops are floored (``served_rule``): ``"fit"``: all of them when the requirements
   fit in the cell (nearly every cycle), otherwise the set that fits and leaves the least
   penalty unpaid (:meth:`RequirementMap.served_set`). ``"cost"`` (default): of every set
   of floors that fits, the one whose allocation (floors + slack split by the policy's
   softmax) has the least cost under the env's stationary bound at the observed gains
   (:meth:`RequirementMap.estimated_cost`). It is the full set in nearly every cycle, but it
   can give a loop up in a tight cycle, as the joint optimum does. The observation's served
   flags are always those of ``"fit"``.
3. *UL/DL split* of ``W_k``: the exact (P3) optimum (:func:`baselines.p3.solve_p3`, the
   paper's Theorem 1: it maximizes the task bits for any ``W_k``), optionally moved by the
   policy: ``logit(phi) = logit(phi*) + ul_residual KAPPA_UL a_ul`` (``ul_residual = 0``:
   the optimum; ``a_ul`` is ignored).

The result goes through the env's exact inverse map (:func:`sc3env.action.allocation_to_action`,
what ``env.unwrapped.allocation_to_action`` calls), so the wrapped policy still emits a raw env
action and a loaded agent runs on the plain env.

**Observation features** (``features=True``): appended to the env's observation,
``[obs, r_k - 1 (K), served_k (K, +-1), 2 S/B - 1]`` with ``r_k = min(req_k / B, 2)`` (2 where
no bandwidth suffices): the requirement shares the policy would otherwise have to learn
from the gains.

Supported: per-loop CPUs and ``time_control="closed_form"`` (the default scenarios); any cost
mode (the requirement uses the stationary bound's penalty point; in the dynamic mode that is
a heuristic floor). The map is built for one cell's static scenario (its bandwidth, which the
observation does not carry, and loop configurations): ``TrainedAgent.for_env`` rebuilds it for
the env an agent is deployed in.

**Quantile floors** (opt-in, ``floor_gain="quantile"``; the default ``"observed"`` is the
map above, unchanged). Under delayed CSI the observed gain is stale, so a floor sized on it
is too small when the channel fades and too large when the shown cycle was a fade that has
since passed. With ``"quantile"`` each link's floor gain is a low quantile of the causal
schemes' conditional law of this cycle's gain given the observation (``docs/csi.md``,
:class:`baselines.causal.ConditionalLaw`; Rayleigh, MMSE error ``e``, lag ``d`` = the
observation's CSI age): ``g = L p``, ``p ~ (s/2) ncx2(2, 2 m/s)``, ``m = a^(2d) y / L``,
``s = 1 - a^(2d) (1 - e)``. The fading coefficient ``a`` is the scenario's (speed, carrier,
cycle: static configuration). The large-scale gain ``L`` is estimated from the observation
alone (the map stays stateless): the mean observed power over the shown CSI and the
``csi_history`` window, over ``1 - e``, with the nominal path gain of the configured
distances as a prior of weight ``gain_prior_weight`` (default 2; 0: the window alone).
With ``large_scale="episode"`` the sums run instead over every cycle shown since the episode
began (:class:`EpisodeTracker`: the one piece of state, kept per env by the wrappers and by
``TrainedAgent.predict`` and reset at an episode's start; the map itself stays pure, taking
``L`` as an argument of :meth:`RequirementMap.plan`). dB noise is ignored by the law (an
approximation).
The policy picks each loop's quantile with its otherwise unused ``a_ul`` half:
``q_k = q_lo (q_hi/q_lo)^((a_ul,k + 1)/2)`` (``quantile_range = (q_lo, q_hi)``), with
``quantile_scaling="penalty"`` times ``mean_j P_j / P_k`` (capped at ``q_hi``: a loop with a
larger penalty hedges at a lower quantile for the same action; the default ``"none"``
leaves ``q_k`` as it is); the floor
is the loop's requirement at its UL and DL quantile gains (and the loop's UL/DL split is the
(P3) optimum at those gains, so the floor is exactly the requirement there). Floors that do
not fit are served by the ``"fit"`` rule (:meth:`RequirementMap.served_set`; ``served_rule``
is not used). Features: those above at the middle quantile ``sqrt(q_lo q_hi)`` (the policy's
zero action) plus the requirement shares at the predicted mean gain ``L (m + s)`` (``3K +
1``). Never reads ``current_gain_*`` or the shadowing state: only the observation and the
static configuration. Needs ``ul_residual = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy import special
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from baselines.p3 import solve_p3
from baselines.requirement import bandwidth_for_task_bits, penalty_task_bits
from baselines.served_sets import all_subsets, greedy_served
from sc3env.action import KAPPA_SHARE, KAPPA_UL, allocation_to_action
from sc3env.config import loop_array
from sc3env.control import excess_cost
from sc3env.link import rate_bps
from sc3env.observation import decode_csi_age, decode_gains

__all__ = [
    "STRUCTURES",
    "STRUCTURE_DEFAULTS",
    "EpisodeTracker",
    "Plan",
    "RequirementMap",
    "RequirementVecEnv",
    "RequirementWrapper",
    "resolve_structure_kwargs",
    "structure_map",
]

STRUCTURES = ("none", "requirement")
"""Values of the ``structure`` hyperparameter."""
SERVED_RULES = ("cost", "fit")
"""``structure_kwargs.served_rule``: how the floored loops are chosen (RequirementMap)."""
ENUMERATE_MAX_K = 12
"""Up to this many loops the served set of an infeasible cycle is chosen exhaustively."""
COST_ENUMERATE_MAX_K = 8
"""Up to this many loops ``served_rule="cost"`` compares every set of floors (2^K)."""
QUANTILE_SCALINGS = ("none", "penalty")
"""``structure_kwargs.quantile_scaling``: ``"penalty"`` scales each loop's quantile by the
mean penalty over its own (module docstring)."""
FLOOR_GAINS = ("observed", "quantile")
LARGE_SCALE_ESTIMATES = ("window", "episode")
"""``structure_kwargs.large_scale``: the quantile floors' estimate of each link's
large-scale gain ``L``: from the observation's window (stateless) or from every cycle shown
since the episode began (:class:`EpisodeTracker`; module docstring)."""
"""``structure_kwargs.floor_gain``: which gain sizes the floors (module docstring)."""
_PRIOR_WEIGHT = 2.0
"""Pseudo-observations of the nominal path gain in the quantile map's estimate of ``L``
(the default of ``structure_kwargs.gain_prior_weight``). In a deep shadow the prior pulls
the estimate towards the nominal gain: 2 pseudo-observations beside 17 observed cycles
overestimate a 15 dB shadow's ``L`` about fourfold."""


@dataclass(frozen=True)
class Plan:
    """What the map derives from a batch of observations ``(N, n_obs)`` (arrays ``(N, K)``)."""

    obs: np.ndarray
    c_ul_hz: np.ndarray
    c_dl_hz: np.ndarray
    requirement_hz: np.ndarray
    """Least bandwidth beating the penalty (``inf``: none suffices)."""
    served: np.ndarray
    floor_hz: np.ndarray
    slack_hz: np.ndarray
    """``(N,)``: the bandwidth left after the floors, split by the policy."""
    law: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """``floor_gain="quantile"``: ``(L, m, s)`` ``(N, 2K)`` of each link's conditional law."""
    mean_requirement_hz: np.ndarray | None = None
    """``floor_gain="quantile"``: the requirement at the predicted mean gains."""


def channel_map_kwargs(env: gym.Env) -> dict[str, Any]:
    """What the quantile floors read from ``env``'s static configuration: the fading law
    (per-cycle coefficient, nominal path gain), the CSI settings and the observation layout."""
    from sc3env.channel import ChannelParams

    u = env.unwrapped
    sc = u.scenario
    params = ChannelParams.from_scenario(sc)
    if params.fading != "rayleigh":
        raise ValueError(f"floor_gain='quantile' needs fading='rayleigh', got {params.fading!r}")
    k = int(sc.n_loops)
    base = 9 * k + (k if sc.cost_mode == "dynamic" else 0)
    flag = sc.csi_age_feature
    if flag is None:
        flag = bool(sc.csi_delay or sc.csi_history or sc.csi_noise_std_db or sc.csi_estimation_nmse)
    return {
        "fading_coefficient": [float(a) for a in params.cycle_fading_coefficient],
        "nominal_gain": [float(g) for g in 10.0 ** (-params.static_path_loss_db.reshape(-1) / 10)],
        "csi_delay": int(sc.csi_delay),
        "csi_nmse": float(sc.csi_estimation_nmse),
        "age_col": base if flag else None,
        "history_col": base + (k if flag else 0),
        "csi_history": int(sc.csi_history),
    }


def static_map_kwargs(env: gym.Env, what: str) -> dict[str, Any]:
    """The static configuration a requirement-aware map reads from ``env`` (``loops`` and
    the cell's numbers); ``ValueError`` naming ``what`` for a setup it cannot handle."""
    u = env.unwrapped
    sc = u.scenario
    if sc.cpu_shared or sc.time_control != "closed_form":
        raise ValueError(
            f"{what} supports per-loop CPUs and time_control='closed_form' only "
            f"(got cpu_shared={sc.cpu_shared}, time_control={sc.time_control!r})"
        )
    return {
        "loops": u.loops,
        "bandwidth_hz": float(sc.bandwidth_hz),
        "center_db": float(u.gain_center_db),
        "unstable_penalty": float(sc.unstable_penalty),
        "n_obs": int(u.observation_space.shape[-1]),
    }


class RequirementMap:
    """Policy action + observation -> env action, with requirement floors (module docstring).

    Pure and batched: every method takes observations ``(N, n_obs)`` or ``(n_obs,)``.
    """

    def __init__(
        self,
        loops: Any,
        *,
        bandwidth_hz: float,
        center_db: float,
        unstable_penalty: float,
        n_obs: int,
        features: bool = True,
        floor_scale: float = 1.0,
        ul_residual: float = 0.0,
        served_rule: str = "cost",
        floor_gain: str = "observed",
        quantile_range: Any = (1e-3, 0.5),
        gain_prior_weight: float = _PRIOR_WEIGHT,
        quantile_scaling: str = "none",
        large_scale: str = "window",
        channel: dict[str, Any] | None = None,
    ) -> None:
        loops = tuple(loops)
        if not loops:
            raise ValueError("need at least one loop")
        if not floor_scale > 0 or not math.isfinite(floor_scale):
            raise ValueError(f"floor_scale must be finite and > 0, got {floor_scale!r}")
        if not ul_residual >= 0 or not math.isfinite(ul_residual):
            raise ValueError(f"ul_residual must be finite and >= 0, got {ul_residual!r}")
        self.loops = loops
        self.k = len(loops)
        self.bandwidth_hz = float(bandwidth_hz)
        self.center_db = float(center_db)
        self.unstable_penalty = float(unstable_penalty)
        self.n_obs = int(n_obs)
        self.features = bool(features)
        if served_rule not in SERVED_RULES:
            raise ValueError(f"served_rule must be one of {SERVED_RULES}, got {served_rule!r}")
        self.floor_scale = float(floor_scale)
        self.ul_residual = float(ul_residual)
        self.served_rule = served_rule
        if floor_gain not in FLOOR_GAINS:
            raise ValueError(f"floor_gain must be one of {FLOOR_GAINS}, got {floor_gain!r}")
        self.floor_gain = floor_gain
        q_lo, q_hi = (float(q) for q in quantile_range)
        if not 0.0 < q_lo <= q_hi < 1.0:
            raise ValueError(f"quantile_range must be 0 < lo <= hi < 1, got {quantile_range!r}")
        self.quantile_range = (q_lo, q_hi)
        if not gain_prior_weight >= 0 or not math.isfinite(gain_prior_weight):
            raise ValueError(
                f"gain_prior_weight must be finite and >= 0, got {gain_prior_weight!r}"
            )
        self.gain_prior_weight = float(gain_prior_weight)
        if quantile_scaling not in QUANTILE_SCALINGS:
            raise ValueError(
                f"quantile_scaling must be one of {QUANTILE_SCALINGS}, got {quantile_scaling!r}"
            )
        self.quantile_scaling = quantile_scaling
        if large_scale not in LARGE_SCALE_ESTIMATES:
            raise ValueError(
                f"large_scale must be one of {LARGE_SCALE_ESTIMATES}, got {large_scale!r}"
            )
        if large_scale == "episode" and floor_gain != "quantile":
            raise ValueError(
                "large_scale='episode' is an estimate of the quantile floors: "
                "it needs floor_gain='quantile'"
            )
        self.large_scale = large_scale
        self.channel = None
        if floor_gain == "quantile":
            if channel is None:
                raise ValueError(
                    "floor_gain='quantile' needs the channel (RequirementMap.from_env)"
                )
            if self.ul_residual > 0:
                raise ValueError("floor_gain='quantile' uses a_ul for the quantiles: ul_residual=0")
            self.channel = dict(channel)
            a = np.asarray(channel["fading_coefficient"], dtype=float)
            self._a_link = np.concatenate([a, a])
            self._nominal = np.asarray(channel["nominal_gain"], dtype=float)

        def arr(f: str) -> np.ndarray:
            return loop_array(loops, f)

        # c = P g / N0 per unit gain (LoopConfig.snr_coefficients_hz at g = 1).
        unit = [lp.snr_coefficients_hz(1.0, 1.0) for lp in loops]
        self.c_per_gain_ul = np.array([float(u) for u, _ in unit])
        self.c_per_gain_dl = np.array([float(d) for _, d in unit])
        self.rho = arr("rho")
        self.cycle_s = arr("cycle_s")
        self.gamma_s_per_bit = arr("alpha_cycles_per_bit") / (self.rho * arr("cpu_hz"))
        scale = arr("lqr_scale")
        self.n_state = arr("n_state")
        self.log2_det_a = arr("log2_det_a")
        self.lqr_scale = scale
        self.penalty = self.unstable_penalty * scale
        pen = np.maximum(self.penalty, 1e-300)
        self._quantile_scale = float(np.mean(pen)) / pen  # quantile_scaling="penalty"
        # Task bits where the stationary excess equals the penalty unstable_penalty * s (a
        # loop with s = 0 costs nothing once stable: its point is the stability edge).
        self.task_bits_req = penalty_task_bits(
            self.log2_det_a,
            self.n_state,
            scale,
            np.where(scale > 0, self.penalty, np.inf),
            strict=True,
        )
        if self.k <= ENUMERATE_MAX_K:
            self._subsets = all_subsets(self.k)
            # Normalized so that the bandwidth tie-break (< 1e-9) never outweighs a penalty.
            pen = self.penalty / max(float(self.penalty.max()), 1e-300)
            self._subset_penalty = self._subsets.astype(float) @ np.maximum(pen, 1e-6)

    def same_configuration(self, other: RequirementMap) -> bool:
        """Whether ``other`` maps every observation and policy action as this map does: the
        same options and the same static arrays (a map holds nothing else)."""
        mine, theirs = vars(self), vars(other)
        if mine.keys() != theirs.keys():
            return False
        for key, x in mine.items():
            y = theirs[key]
            if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
                if not np.array_equal(x, y):
                    return False
            elif x != y:
                return False
        return True

    # -- construction ------------------------------------------------------------------
    @classmethod
    def from_env(cls, env: gym.Env, **options: Any) -> RequirementMap:
        """The map for ``env``'s scenario (static configuration only)."""
        if options.get("floor_gain") == "quantile" and "channel" not in options:
            options = {**options, "channel": channel_map_kwargs(env)}
        return cls(**static_map_kwargs(env, "structure 'requirement'"), **options)

    @property
    def n_features(self) -> int:
        if not self.features:
            return 0
        return (3 if self.floor_gain == "quantile" else 2) * self.k + 1

    def observation_space(self) -> spaces.Box:
        """The policy's observation space: the env's plus the features."""
        return spaces.Box(-1.0, 1.0, (self.n_obs + self.n_features,), dtype=np.float32)

    # -- the map -----------------------------------------------------------------------
    def plan(self, observation: np.ndarray, large: np.ndarray | None = None) -> Plan:
        """Decode gains, requirements, served set and floors from observations.

        ``large`` ``(N, 2K)``: the quantile floors' large-scale gains, when the caller
        tracks them over the episode (:class:`EpisodeTracker`); ``None``: the
        observation's window estimate (:meth:`window_large_scale`)."""
        obs = np.atleast_2d(np.asarray(observation, dtype=np.float32))
        if obs.shape[-1] != self.n_obs:
            raise ValueError(f"observation must have last dimension {self.n_obs}, got {obs.shape}")
        k = self.k
        g = self.observed_gains(obs)
        if self.floor_gain == "quantile":
            return self._quantile_plan(obs, g, large)
        c_u = self.c_per_gain_ul * g[:, :k]
        c_d = self.c_per_gain_dl * g[:, k:]
        req = bandwidth_for_task_bits(
            c_u, c_d, self.rho, self.gamma_s_per_bit, self.cycle_s, self.task_bits_req
        )
        req = np.asarray(req, dtype=float) * self.floor_scale
        served = self.served_set(req)
        floor = np.where(served, req, 0.0)
        slack = self.bandwidth_hz - floor.sum(axis=1)
        return Plan(obs, c_u, c_d, req, served, floor, slack)

    def observed_gains(self, obs: np.ndarray) -> np.ndarray:
        """The observed (shown) gains ``(N, 2K)`` of observations ``(N, n_obs)``."""
        return decode_gains(obs[:, : 2 * self.k], self.center_db)

    def csi_age(self, obs: np.ndarray) -> np.ndarray:
        """Each observation's CSI age in cycles ``(N,)`` (float): its age feature, or the
        configured delay where the observation has none (quantile floors)."""
        ch = self.channel
        if ch["age_col"] is None:
            return np.full(obs.shape[0], float(ch["csi_delay"]))
        return decode_csi_age(obs[:, ch["age_col"]])

    # -- quantile floors (floor_gain="quantile") ---------------------------------------
    def window_power(self, obs: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, int]:
        """Sum ``(N, 2K)`` of the observed powers over the shown CSI and the
        ``csi_history`` window (divided by ``1 - e``, the MMSE estimate's mean power), and
        the number of cycles in it."""
        ch = self.channel
        k = self.k
        col = ch["history_col"]
        powers = [gains]
        for j in range(ch["csi_history"]):
            powers.append(
                decode_gains(obs[:, col + 2 * k * j : col + 2 * k * (j + 1)], self.center_db)
            )
        return np.sum(powers, axis=0) / (1.0 - ch["csi_nmse"]), len(powers)

    def large_scale_estimate(self, power_sum: np.ndarray, count: np.ndarray | int) -> np.ndarray:
        """``L`` from a sum of observed powers over ``count`` cycles and the nominal path
        gain's ``gain_prior_weight`` pseudo-observations."""
        w0 = self.gain_prior_weight
        return (power_sum + w0 * self._nominal) / (count + w0)

    def window_large_scale(self, obs: np.ndarray, gains: np.ndarray) -> np.ndarray:
        """The stateless estimate of ``L`` ``(N, 2K)``: the observation's window alone."""
        return self.large_scale_estimate(*self.window_power(obs, gains))

    def conditional_law(
        self, obs: np.ndarray, gains: np.ndarray, large: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(L, m, s)`` ``(N, 2K)``: each link's law ``g = L p``, ``p ~ (s/2) ncx2(2, 2m/s)``
        given the observation (module docstring); ``large``: ``L`` if the caller has it."""
        ch = self.channel
        e = ch["csi_nmse"]
        if large is None:
            large = self.window_large_scale(obs, gains)
        age = self.csi_age(obs)[:, None]
        a2d = np.power(self._a_link[None], 2.0 * age)
        s = np.maximum(1.0 - a2d * (1.0 - e), 0.0)
        return large, a2d * gains / large, s

    def quantile_gains(
        self, law: tuple[np.ndarray, np.ndarray, np.ndarray], q: np.ndarray
    ) -> np.ndarray:
        """Gains ``(N, 2K)`` at the per-loop lower quantiles ``q`` ``(N, K)``."""
        large, m, s = law
        qq = np.concatenate([q, q], axis=1)
        tiny = s < 1e-9 * np.maximum(m, 1e-300)
        s_ = np.where(tiny, 1.0, s)
        p = 0.5 * s_ * special.chndtrix(qq, 2.0, 2.0 * m / s_)
        return large * np.where(tiny, m, np.maximum(p, 1e-300))

    def _requirement(self, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.k
        c_u = self.c_per_gain_ul * gains[:, :k]
        c_d = self.c_per_gain_dl * gains[:, k:]
        req = bandwidth_for_task_bits(
            c_u, c_d, self.rho, self.gamma_s_per_bit, self.cycle_s, self.task_bits_req
        )
        return c_u, c_d, np.asarray(req, dtype=float) * self.floor_scale

    def quantiles(self, a_q: np.ndarray) -> np.ndarray:
        """Per-loop quantile levels for the policy's ``a_ul`` half in [-1, 1]."""
        q_lo, q_hi = self.quantile_range
        t = 0.5 * (np.clip(a_q, -1.0, 1.0) + 1.0)
        q = q_lo * (q_hi / q_lo) ** t
        if self.quantile_scaling == "penalty":
            # Marginal outage cost P_k q_k / beta_k equal across loops (Rayleigh: a floor's
            # bandwidth grows by beta_k per e-fold of its quantile): q_k ~ 1 / P_k.
            q = np.minimum(q * self._quantile_scale, q_hi)
        return q

    def _quantile_plan(self, obs: np.ndarray, gains: np.ndarray, large: np.ndarray | None) -> Plan:
        law = self.conditional_law(obs, gains, large)
        large, m, s = law
        n = obs.shape[0]
        ref = self.quantiles(np.zeros((n, self.k)))
        # One requirement solve for the middle-quantile gains and the mean gains.
        both = np.concatenate([self.quantile_gains(law, ref), large * (m + s)])
        c_u, c_d, req = self._requirement(both)
        c_u, c_d, req, mean_req = c_u[:n], c_d[:n], req[:n], req[n:]
        served = self.served_set(req)
        floor = np.where(served, req, 0.0)
        slack = self.bandwidth_hz - floor.sum(axis=1)
        return Plan(obs, c_u, c_d, req, served, floor, slack, law, mean_req)

    def _quantile_allocation(
        self, plan: Plan, a: np.ndarray, p: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        gains = self.quantile_gains(plan.law, self.quantiles(a[:, self.k :]))
        c_u, c_d, req = self._requirement(gains)
        served = self.served_set(req)
        floor = np.where(served, req, 0.0)
        slack = np.maximum(self.bandwidth_hz - floor.sum(axis=1), 0.0)
        sol = solve_p3(c_u, c_d, self.rho, floor + slack[:, None] * p)
        return (
            np.asarray(sol.bandwidth_ul_hz, dtype=float),
            np.asarray(sol.bandwidth_dl_hz, dtype=float),
        )

    def served_set(self, requirement_hz: np.ndarray) -> np.ndarray:
        """Loops whose floors are granted ``(N, K)``: all when they fit together (with some
        slack); otherwise the set whose floors fit that leaves the least penalty unpaid (the
        given-up loops cost their penalty ``unstable_penalty * lqr_scale``), ties to the
        smaller total floor; exhaustive for ``K <= ENUMERATE_MAX_K``, else the most loops by
        ascending requirement."""
        req = requirement_hz
        cap = self.bandwidth_hz * (1.0 - 1e-6)
        finite = np.isfinite(req)
        if self.k > ENUMERATE_MAX_K:
            return greedy_served(req, cap)
        subsets = self._subsets  # (2^K, K) bool
        total = np.where(finite, req, 2.0 * cap) @ subsets.T.astype(float)  # (N, 2^K)
        fits = total < cap
        # Score: penalty kept (served) first, then less bandwidth (tie-break < any penalty).
        score = np.where(fits, self._subset_penalty[None] - 1e-9 * total / cap, -np.inf)
        return subsets[np.argmax(score, axis=1)]

    def observe(self, plan: Plan) -> np.ndarray:
        """The policy's observations ``(N, n_obs + n_features)`` (float32)."""
        if not self.features:
            return plan.obs.copy()
        share = np.where(
            np.isfinite(plan.requirement_hz), plan.requirement_hz / self.bandwidth_hz, 2.0
        )
        feats = np.concatenate(
            [
                np.minimum(share, 2.0) - 1.0,
                np.where(plan.served, 1.0, -1.0),
                (2.0 * plan.slack_hz / self.bandwidth_hz - 1.0)[:, None],
            ]
            + (
                []
                if plan.mean_requirement_hz is None
                else [np.minimum(self._share(plan.mean_requirement_hz), 2.0) - 1.0]
            ),
            axis=1,
        )
        return np.concatenate([plan.obs, np.clip(feats, -1.0, 1.0).astype(np.float32)], axis=1)

    def _share(self, req: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(req), req / self.bandwidth_hz, 2.0)

    def allocation(self, plan: Plan, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(B_u, B_d)`` ``(N, K)`` for policy actions ``(N, 2K)`` (or ``(2K,)``)."""
        k = self.k
        a = np.clip(np.atleast_2d(np.asarray(action, dtype=np.float64)), -1.0, 1.0)
        if a.shape != (plan.obs.shape[0], 2 * k):
            raise ValueError(f"action must have shape {(plan.obs.shape[0], 2 * k)}, got {a.shape}")
        logits = KAPPA_SHARE * a[:, :k]
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        p = e / e.sum(axis=1, keepdims=True)
        if self.floor_gain == "quantile":
            return self._quantile_allocation(plan, a, p)
        if self.served_rule == "cost" and k <= COST_ENUMERATE_MAX_K:
            b_u, b_d = self._cheapest_floors(plan, p)
        else:
            total = plan.floor_hz + plan.slack_hz[:, None] * p
            sol = solve_p3(plan.c_ul_hz, plan.c_dl_hz, self.rho, total)
            b_u = np.asarray(sol.bandwidth_ul_hz, dtype=float)
            b_d = np.asarray(sol.bandwidth_dl_hz, dtype=float)
        total = b_u + b_d
        if self.ul_residual > 0:
            logit = np.log(b_u) - np.log(b_d) + self.ul_residual * KAPPA_UL * a[:, k:]
            phi = 1.0 / (1.0 + np.exp(-logit))
            b_u, b_d = total * phi, total * (1.0 - phi)
        return b_u, b_d

    def _cheapest_floors(self, plan: Plan, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``served_rule="cost"``: over every set of floored loops whose floors fit, the
        allocation ``floors + slack * p`` (P3 splits) of least estimated cost; ties go to
        the set with more floors (the full set whenever it is as cheap)."""
        req = plan.requirement_hz[:, None, :]  # (N, 1, K)
        sub = self._subsets[None]  # (1, M, K)
        floors = np.where(sub, np.where(np.isfinite(req), req, 0.0), 0.0)  # (N, M, K)
        total = floors.sum(axis=2)
        cap = self.bandwidth_hz * (1.0 - 1e-6)
        fits = (total < cap) & ~np.any(sub & ~np.isfinite(req), axis=2)
        slack = np.where(fits, self.bandwidth_hz - total, self.bandwidth_hz)
        w = np.where(fits[..., None], floors, 0.0) + slack[..., None] * p[:, None, :]
        c_u, c_d = plan.c_ul_hz[:, None, :], plan.c_dl_hz[:, None, :]
        sol = solve_p3(c_u, c_d, self.rho, w)
        bu = np.asarray(sol.bandwidth_ul_hz, dtype=float)
        bd = np.asarray(sol.bandwidth_dl_hz, dtype=float)
        cost = self.estimated_cost(c_u, c_d, bu, bd).sum(axis=2)
        # Ties (within rounding) go to the set with more floors.
        missing = (self.k - sub[0].sum(axis=1))[None]
        score = np.where(fits, cost * (1.0 + 1e-12 * missing) + 1e-300 * missing, np.inf)
        pick = np.argmin(score, axis=1)
        rows = np.arange(w.shape[0])
        return bu[rows, pick], bd[rows, pick]

    def estimated_cost(
        self, c_ul_hz: np.ndarray, c_dl_hz: np.ndarray, b_u: np.ndarray, b_d: np.ndarray
    ) -> np.ndarray:
        """Per-loop excess cost the stationary bound gives an allocation (capped at the
        penalty) at the observed gains: the env's reward model, eq. (9), Theorem 1 times."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            g = (
                1.0 / (self.rho * rate_bps(b_u, c_ul_hz))
                + 1.0 / rate_bps(b_d, c_dl_hz)
                + self.gamma_s_per_bit
            )
            d = self.cycle_s / g
        e = excess_cost(d, self.n_state, self.log2_det_a, self.lqr_scale)
        return np.minimum(e, self.penalty)

    def env_action(self, plan: Plan, action: np.ndarray) -> np.ndarray:
        """The raw env action ``(N, 2K)`` float32 realizing :meth:`allocation`."""
        b_u, b_d = self.allocation(plan, action)
        return allocation_to_action(b_u, b_d)

    def to_config(self) -> dict[str, Any]:
        return {
            "features": self.features,
            "floor_scale": self.floor_scale,
            "ul_residual": self.ul_residual,
            "served_rule": self.served_rule,
            "floor_gain": self.floor_gain,
            "quantile_range": list(self.quantile_range),
            "gain_prior_weight": self.gain_prior_weight,
            "quantile_scaling": self.quantile_scaling,
            "large_scale": self.large_scale,
        }


STRUCTURE_DEFAULTS: dict[str, Any] = {
    "features": True,
    "floor_scale": 1.0,
    "ul_residual": 0.0,
    "served_rule": "cost",
    "floor_gain": "observed",
    "quantile_range": [1e-3, 0.5],
    "gain_prior_weight": _PRIOR_WEIGHT,
    "quantile_scaling": "none",
    "large_scale": "window",
}
"""Defaults of ``structure_kwargs`` (``train.py`` records them resolved in ``config.json``)."""


class EpisodeTracker:
    """The quantile floors' episode-long estimate of each link's large-scale gain ``L``
    (``structure_kwargs.large_scale="episode"``), per env of a batch.

    The window estimate (the default) sees 1 + ``csi_history`` cycles, strongly correlated
    at walking speeds, so in a deep shadow its ``L`` is off by tens of percent and the
    floors are sized for the wrong quantiles. This tracker sums the observed powers of
    every distinct cycle shown since the episode began: an episode's first observation
    contributes its whole window (the shown CSI and the ``csi_history`` earlier cycles, all
    measured before the first decision), each later one the cycle it newly shows (new when
    ``t - age`` advances, ``age`` the observation's CSI age). ``L`` is
    :meth:`RequirementMap.large_scale_estimate` of the sums, so at an episode's first step
    it equals the window estimate exactly. Causal like the map: it reads observations only,
    as the causal schemes' online statistics do (:mod:`baselines.causal`). A batch of
    another size starts every row afresh.
    """

    def __init__(self, rmap: RequirementMap) -> None:
        if rmap.large_scale != "episode":
            raise ValueError("EpisodeTracker needs a map with large_scale='episode'")
        self.rmap = rmap
        self._state: tuple[np.ndarray, ...] | None = None  # (sum, count, t, shown)

    def reset(self) -> None:
        self._state = None

    def _age(self, obs: np.ndarray) -> np.ndarray:
        return self.rmap.csi_age(obs).astype(np.int64)

    def _advance(
        self, obs: np.ndarray, fresh: np.ndarray, state: tuple[np.ndarray, ...] | None
    ) -> tuple[np.ndarray, ...]:
        rm = self.rmap
        gains = rm.observed_gains(obs)
        window, count0 = rm.window_power(obs, gains)
        t_new = np.zeros(obs.shape[0], dtype=np.int64)
        if state is None:
            return window, np.full(obs.shape[0], float(count0)), t_new, t_new - self._age(obs)
        total, count, t, shown = state
        t_new = np.where(fresh, 0, t + 1)
        shown_new = t_new - self._age(obs)
        new = ~fresh & (shown_new > shown)
        one = gains / (1.0 - rm.channel["csi_nmse"])
        total = np.where(fresh[:, None], window, np.where(new[:, None], total + one, total))
        count = np.where(fresh, float(count0), count + new)
        return total, count, t_new, np.where(fresh | new, shown_new, shown)

    def update(
        self, observation: np.ndarray, episode_start: np.ndarray | None = None
    ) -> np.ndarray:
        """Take this step's observations ``(N, n_obs)`` (``episode_start``: rows whose
        episode begins with them) and return the estimate of ``L`` ``(N, 2K)``."""
        obs = np.atleast_2d(np.asarray(observation, dtype=np.float32))
        n = obs.shape[0]
        state = self._state
        if state is None or state[0].shape[0] != n:
            state = None
            fresh = np.ones(n, dtype=bool)
        elif episode_start is None:
            fresh = np.zeros(n, dtype=bool)
        else:
            fresh = np.broadcast_to(np.asarray(episode_start, dtype=bool).reshape(-1), (n,))
        self._state = self._advance(obs, fresh, state)
        return self.rmap.large_scale_estimate(self._state[0], self._state[1][:, None])

    def peek(self, observation: np.ndarray, row: int) -> np.ndarray:
        """The estimate ``(1, 2K)`` for one more observation of row ``row``'s episode (a
        terminal observation), leaving the state as it is."""
        obs = np.atleast_2d(np.asarray(observation, dtype=np.float32))
        if self._state is None:
            state, fresh = None, np.ones(1, dtype=bool)
        else:
            state = tuple(a[row : row + 1] for a in self._state)
            fresh = np.zeros(1, dtype=bool)
        total, count, _, _ = self._advance(obs, fresh, state)
        return self.rmap.large_scale_estimate(total, count[:, None])


def episode_tracker(rmap: RequirementMap | None) -> EpisodeTracker | None:
    """A tracker for ``rmap`` if its floors use the episode estimate, else ``None``."""
    if rmap is None or rmap.large_scale != "episode":
        return None
    return EpisodeTracker(rmap)


def resolve_structure_kwargs(options: dict[str, Any] | None) -> dict[str, Any]:
    """``options`` over :data:`STRUCTURE_DEFAULTS`; unknown keys raise ``ValueError``."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(STRUCTURE_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown structure_kwargs {unknown}; known: {sorted(STRUCTURE_DEFAULTS)}")
    return {**STRUCTURE_DEFAULTS, **options}


def structure_map(
    structure: str | None, env_kwargs: dict[str, Any], options: dict[str, Any] | None = None
) -> RequirementMap | None:
    """The map for a ``structure`` hyperparameter (``None`` for ``"none"``)."""
    name = "none" if structure in (None, "") else str(structure)
    if name not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    if name == "none":
        return None
    from sc3env import ENV_ID

    env = gym.make(ENV_ID, **env_kwargs)
    try:
        return RequirementMap.from_env(env, **resolve_structure_kwargs(options))
    finally:
        env.close()


class RequirementWrapper(gym.Wrapper):
    """One env with the requirement map: the agent's action is the policy action; the
    observation has the features appended (``features=True``). ``info["env_action"]`` is
    the raw action the env received."""

    def __init__(self, env: gym.Env, rmap: RequirementMap | None = None, **options: Any) -> None:
        super().__init__(env)
        self.rmap = rmap if rmap is not None else RequirementMap.from_env(env, **options)
        self.observation_space = self.rmap.observation_space()
        self.action_space = env.action_space
        self._plan: Plan | None = None
        self._tracker = episode_tracker(self.rmap)

    def _make_plan(self, obs: np.ndarray, start: bool) -> Plan:
        if self._tracker is None:
            return self.rmap.plan(obs)
        return self.rmap.plan(obs, self._tracker.update(obs, np.array([start])))

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._plan = self._make_plan(obs, True)
        return self.rmap.observe(self._plan)[0], info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._plan is None:
            raise RuntimeError("call reset() before step()")
        env_action = self.rmap.env_action(self._plan, action)[0]
        obs, reward, terminated, truncated, info = self.env.step(env_action)
        info["env_action"] = env_action
        self._plan = self._make_plan(obs, False)
        return self.rmap.observe(self._plan)[0], reward, terminated, truncated, info


class RequirementVecEnv(VecEnvWrapper):
    """The same map over an SB3 VecEnv, batched in the learner's process (one requirement
    solve for all envs per step). Terminal observations get the features too."""

    def __init__(self, venv: VecEnv, rmap: RequirementMap) -> None:
        super().__init__(venv, observation_space=rmap.observation_space())
        self.rmap = rmap
        self._plan: Plan | None = None
        self._tracker = episode_tracker(rmap)

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        if self._tracker is None:
            self._plan = self.rmap.plan(obs)
        else:
            start = np.ones(obs.shape[0], dtype=bool)
            self._plan = self.rmap.plan(obs, self._tracker.update(obs, start))
        return self.rmap.observe(self._plan)

    def step_async(self, actions: np.ndarray) -> None:
        if self._plan is None:
            raise RuntimeError("call reset() before step()")
        self.venv.step_async(self.rmap.env_action(self._plan, actions))

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        tracker = self._tracker
        for i, info in enumerate(infos):
            term = info.get("terminal_observation")
            if term is not None:
                # The terminal observation closes its episode: its estimate, not the next's.
                large = None if tracker is None else tracker.peek(term, i)
                info["terminal_observation"] = self.rmap.observe(self.rmap.plan(term, large))[0]
        if tracker is None:
            self._plan = self.rmap.plan(obs)
        else:
            # A done env's observation is its next episode's first (SB3 resets it).
            self._plan = self.rmap.plan(obs, tracker.update(obs, np.asarray(dones, dtype=bool)))
        return self.rmap.observe(self._plan), rewards, dones, infos
