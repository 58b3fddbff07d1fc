"""The sequential problem of the dynamic cost mode: a clairvoyant bound and MPC.

One concept (hence its size): the sequential problem (its convex program, the certified
bound and the schemes built on them).

In ``cost_mode="dynamic"`` each loop carries an entropy power ``N`` that evolves as
``N' = min(|det A|^(2/n) 2^(-2 D / n) N + N(v), N_cap)`` (:class:`sc3env.env.DynamicCost`),
and a cycle's excess is ``w (N' / N(v) - 1)`` with ``w = n |det M|^(1/n) N(v)``. The myopic
:class:`~baselines.schemes.JointOptimal` minimizes the next cycle only. This module measures
what planning could add.

**The convex program.** With ``y = log(N / N(v))`` the recursion reads
``y' >= log(exp(c + y - e) + 1)``, ``c = 2 ln2 log2|det A| / n``, ``e = (2 ln2 / n) D``: a
log-sum-exp of affine functions, convex in ``(y, D)``; the cost ``w (exp(y') - 1)`` is convex
and increasing in ``y'``, so the inequality is tight at the optimum. The task bits are
jointly concave in the loop's bandwidths (``docs/model.md``):
``D <= T / (1/(rho R_u) + 1/R_d + alpha/(rho f))`` with ``R = B log2(1 + c/B)``, written
with the relative-entropy cone (``B log(1 + c/B) = -rel_entr(B, B + c)``) and, for the
harmonic sum, ``q <= 1/(sum_i 1/a_i)  <=>  exists z_i >= q^2/a_i, sum_i z_i <= q`` (rotated
second-order cones). The cells' bandwidth ``sum_k (B_u + B_d) <= B`` couples the loops in
each cycle. :func:`solve_sequential` solves it over a window of known gains (cvxpy with
Clarabel). The program ignores the env's cap ``N_cap``: replayed in the env a schedule
costs at most its objective (the cap only lowers costs), and exactly its objective when no
loop-cycle reaches the cap.

**The certified lower bound** (:func:`lagrangian_bound`). For any prices ``lambda_t >= 0``
on the per-cycle bandwidth constraints, ``sum_k L_k(lambda) - sum_t lambda_t B`` is a lower
bound on the cost of every schedule (weak duality), where ``L_k`` is loop ``k``'s own
minimum of ``sum_t excess_t + lambda_t b_t``, *with* the env's cap. A loop schedule that
never reaches the cap is feasible for the convex per-loop program (value ``U_k``). One that
reaches it at some cycle ``s`` pays ``P = w * unstable_penalty`` there, and at every other
cycle at least ``m_t = min_b min(w 2^(2 (a - D_t(b)) / n), P) + lambda_t b`` (since
``N >= N(v)``). So ``L_k >= min(U_k, P + sum_t m_t - max_t m_t)``, with ``m_t`` bounded from
below on a bandwidth grid by monotonicity. At the convex program's own prices the bound
equals its objective (strong duality) whenever the cap cannot pay. The same bound in
expectation (Brown, Smith and Sun, 2010, information relaxations) bounds every causal
policy's expected cost.

**Schemes** (privileged, non-causal: they read the future channel by stepping a copy of the
env, which the channel's independence of actions makes exact):

* :class:`Clairvoyant` plans the whole episode at its first cycle and plays the plan.
* :class:`MPC` re-solves a window of ``H`` cycles every cycle from the env's true state with
  perfect lookahead and plays the first cycle (``H = 1`` is the myopic optimum).

Only the per-loop CPU mode, the closed-form times and single (unbatched) envs are
supported; anything else raises ``ValueError``.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import cvxpy as cp
import numpy as np

from baselines.p3 import solve_p3
from baselines.schemes import SCHEMES, CellState, JointOptimal, Scheme
from sc3env.config import LoopConfig, loop_array
from sc3env.control import dynamic_entropy_step
from sc3env.cycle import optimal_times
from sc3env.env import MultiLoopEnv
from sc3env.link import rate_bps, snr_coefficient_hz

__all__ = [
    "MPC",
    "MPC1",
    "MPC2",
    "MPC5",
    "BoundResult",
    "Clairvoyant",
    "SequentialProblem",
    "SequentialSolution",
    "channel_trace",
    "lagrangian_bound",
    "schedule_cost",
    "solve_sequential",
]

_LN2 = float(np.log(2.0))


# -- the problem ---------------------------------------------------------------------------
_PER_LOOP_FIELDS = (
    "rho",
    "alpha_cycles_per_bit",
    "cycle_s",
    "cpu_hz",
    "n_state",
    "log2_det_a",
    "weight",
)
"""The per-loop ``(K,)`` fields of :class:`SequentialProblem` (validated alike, shared by
every window of a problem)."""


@dataclass(frozen=True, eq=False)
class SequentialProblem:
    """A window of ``T`` cycles of one cell with known channels (arrays ``(T, K)`` / ``(K,)``).

    Built by :meth:`from_loops` or :meth:`from_env`. ``entropy_ratio0`` is each loop's
    ``N_0 / N(v) >= 1`` at the window's start.
    """

    c_ul_hz: np.ndarray
    c_dl_hz: np.ndarray
    rho: np.ndarray
    alpha_cycles_per_bit: np.ndarray
    cycle_s: np.ndarray
    cpu_hz: np.ndarray
    n_state: np.ndarray
    log2_det_a: np.ndarray
    weight: np.ndarray
    """``w = n |det M|^(1/n) N(v)``: the excess is ``w (N'/N(v) - 1)``."""
    bandwidth_hz: float
    unstable_penalty: float
    entropy_ratio0: np.ndarray

    def __post_init__(self) -> None:
        c_u = np.atleast_2d(np.asarray(self.c_ul_hz, dtype=float))
        c_d = np.atleast_2d(np.asarray(self.c_dl_hz, dtype=float))
        if c_u.shape != c_d.shape or c_u.ndim != 2:
            raise ValueError(
                f"c_ul_hz and c_dl_hz must both be (T, K), got {c_u.shape}, {c_d.shape}"
            )
        k = c_u.shape[1]
        if (
            not (np.all(np.isfinite(c_u)) and np.all(np.isfinite(c_d)))
            or c_u.min() <= 0
            or (c_d.min() <= 0)
        ):
            raise ValueError("SNR coefficients c_ul_hz, c_dl_hz must be finite and > 0")
        object.__setattr__(self, "c_ul_hz", c_u)
        object.__setattr__(self, "c_dl_hz", c_d)
        for name in (*_PER_LOOP_FIELDS, "entropy_ratio0"):
            v = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (k,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be {k} finite values, got {v.tolist()}")
            if name not in ("log2_det_a",) and np.any(v <= 0):
                raise ValueError(f"{name} must be > 0, got {v.tolist()}")
            object.__setattr__(self, name, v)
        if np.any(self.entropy_ratio0 < 1.0 - 1e-12):
            raise ValueError("entropy_ratio0 = N_0 / N(v) must be >= 1")
        if not (np.isfinite(self.bandwidth_hz) and self.bandwidth_hz > 0):
            raise ValueError(f"bandwidth_hz must be > 0, got {self.bandwidth_hz!r}")
        if not (np.isfinite(self.unstable_penalty) and self.unstable_penalty > 0):
            raise ValueError(f"unstable_penalty must be > 0, got {self.unstable_penalty!r}")

    @property
    def n_cycles(self) -> int:
        return int(self.c_ul_hz.shape[0])

    @property
    def n_loops(self) -> int:
        return int(self.c_ul_hz.shape[1])

    @property
    def penalty(self) -> np.ndarray:
        """The env's cap on a loop-cycle's excess, ``w * unstable_penalty``, (K,)."""
        return self.weight * self.unstable_penalty

    def window(self, start: int, length: int, entropy_ratio0: np.ndarray) -> SequentialProblem:
        """Cycles ``start .. start + length - 1`` from the given state."""
        sl = slice(start, start + length)
        return SequentialProblem(
            **{**self._loop_fields(), "c_ul_hz": self.c_ul_hz[sl], "c_dl_hz": self.c_dl_hz[sl]},
            entropy_ratio0=entropy_ratio0,
        )

    def _loop_fields(self) -> dict[str, Any]:
        names = (*_PER_LOOP_FIELDS, "bandwidth_hz", "unstable_penalty")
        return {name: getattr(self, name) for name in names}

    @classmethod
    def from_loops(
        cls,
        loops: Sequence[LoopConfig],
        *,
        bandwidth_hz: float,
        gain_ul: np.ndarray,
        gain_dl: np.ndarray,
        unstable_penalty: float = 100.0,
        entropy_ratio0: np.ndarray | None = None,
    ) -> SequentialProblem:
        """From loop configs (per-loop CPUs) and linear power gains ``(T, K)``."""
        g_u = np.atleast_2d(np.asarray(gain_ul, dtype=float))
        g_d = np.atleast_2d(np.asarray(gain_dl, dtype=float))
        if g_u.shape != g_d.shape or g_u.shape[1] != len(loops):
            raise ValueError(
                f"gain_ul and gain_dl must be (T, {len(loops)}), got {g_u.shape}, {g_d.shape}"
            )
        if (
            not (np.all(np.isfinite(g_u)) and np.all(np.isfinite(g_d)))
            or min(g_u.min(), g_d.min()) <= 0
        ):
            raise ValueError("gains must be finite and > 0")

        def arr(f: str) -> np.ndarray:
            return loop_array(loops, f)

        n0 = arr("noise_w_per_hz")
        weight = arr("n_state") * arr("det_m_root") * arr("noise_entropy_power")
        return cls(
            c_ul_hz=snr_coefficient_hz(arr("power_ul_w"), g_u, n0),
            c_dl_hz=snr_coefficient_hz(arr("power_dl_w"), g_d, n0),
            rho=arr("rho"),
            alpha_cycles_per_bit=arr("alpha_cycles_per_bit"),
            cycle_s=arr("cycle_s"),
            cpu_hz=arr("cpu_hz"),
            n_state=arr("n_state"),
            log2_det_a=arr("log2_det_a"),
            weight=weight,
            bandwidth_hz=float(bandwidth_hz),
            unstable_penalty=float(unstable_penalty),
            entropy_ratio0=np.ones(len(loops)) if entropy_ratio0 is None else entropy_ratio0,
        )

    @classmethod
    def from_env(cls, env: Any, n_cycles: int | None = None) -> SequentialProblem:
        """The rest of the env's episode (or ``n_cycles`` of it) from its current state.

        Privileged and non-causal: the gains come from :func:`channel_trace`."""
        core = _check_env(env)
        g_u, g_d = channel_trace(core, n_cycles)
        return cls.from_loops(
            core.loops,
            bandwidth_hz=core.scenario.bandwidth_hz,
            gain_ul=g_u,
            gain_dl=g_d,
            unstable_penalty=core.scenario.unstable_penalty,
            entropy_ratio0=_entropy_ratio(core),
        )


def _check_env(env: Any) -> Any:
    core = getattr(env, "unwrapped", None)
    if not isinstance(core, MultiLoopEnv):
        raise ValueError("sequential schemes run on a single (unbatched) MultiLoop env")
    sc = core.scenario
    if sc.cost_mode != "dynamic":
        raise ValueError(f"sequential schemes need cost_mode='dynamic', got {sc.cost_mode!r}")
    if sc.cpu_shared:
        raise ValueError("sequential schemes support cpu_mode='per_loop' only")
    if sc.time_control != "closed_form":
        raise ValueError("sequential schemes need time_control='closed_form'")
    return core


def _entropy_ratio(core: Any) -> np.ndarray:
    nv = loop_array(core.loops, "noise_entropy_power")
    return np.maximum(np.asarray(core.entropy_state, dtype=float) / nv, 1.0)


def channel_trace(env: Any, n_cycles: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """True UL and DL gains ``(T, K)`` of the env's next ``n_cycles`` cycles (default: the
    rest of the episode), read by stepping a deep copy of it (the channel never depends on
    actions, so any action gives the same trace). Privileged, non-causal."""
    core = env.unwrapped
    left = int(core.scenario.horizon) - int(core.cycle)
    n = left if n_cycles is None else int(n_cycles)
    if not 1 <= n <= left:
        raise ValueError(f"n_cycles must be in [1, {left}] (cycles left), got {n_cycles!r}")
    sim = copy.deepcopy(core)
    action = np.zeros(sim.action_space.shape, dtype=np.float32)
    g_u, g_d = [], []
    for _ in range(n):
        g_u.append(np.array(sim.current_gain_ul, dtype=float))
        g_d.append(np.array(sim.current_gain_dl, dtype=float))
        sim.step(action)
    return np.stack(g_u), np.stack(g_d)


# -- exact evaluation of a schedule ----------------------------------------------------------
def schedule_cost(
    problem: SequentialProblem, bandwidth_ul_hz: np.ndarray, bandwidth_dl_hz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-cycle excess ``(T, K)`` and entropy ratios ``N/N(v)`` ``(T + 1, K)`` of a schedule,
    by the env's recursion with its cap (independent of the convex program)."""
    p = problem
    b_u = np.asarray(bandwidth_ul_hz, dtype=float)
    b_d = np.asarray(bandwidth_dl_hz, dtype=float)
    if b_u.shape != p.c_ul_hz.shape or b_d.shape != p.c_ul_hz.shape:
        raise ValueError(f"bandwidths must be {p.c_ul_hz.shape}, got {b_u.shape}, {b_d.shape}")
    if np.any(b_u < 0) or np.any(b_d < 0) or not np.all(np.isfinite(b_u + b_d)):
        raise ValueError("bandwidths must be finite and >= 0")
    r_u = rate_bps(b_u, p.c_ul_hz)
    r_d = rate_bps(b_d, p.c_dl_hz)
    d = optimal_times(r_u, r_d, p.cpu_hz, p.rho, p.alpha_cycles_per_bit, p.cycle_s)[3]
    ratio = np.empty((p.n_cycles + 1, p.n_loops))
    ratio[0] = p.entropy_ratio0
    cap = 1.0 + p.unstable_penalty
    with np.errstate(over="ignore"):
        for t in range(p.n_cycles):
            nxt = dynamic_entropy_step(ratio[t], d[t], p.n_state, p.log2_det_a, 1.0)
            ratio[t + 1] = np.minimum(nxt, cap)
    return p.weight * (ratio[1:] - 1.0), ratio


# -- the convex program ----------------------------------------------------------------------
class _Program:
    """The convex program over a window of cycles, built from the window's data.

    ``coupled``: the cell's per-cycle bandwidth constraints (else the decoupled per-loop
    programs, each with ``b_t <= B`` and the bandwidth priced at ``price``). ``relax``: rates
    bounded from above (a relaxation, for lower bounds) rather than from below where the
    SNR is high (see :meth:`_rate_constraints`).
    """

    def __init__(
        self,
        p: SequentialProblem,
        *,
        coupled: bool = True,
        relax: bool = False,
        price: np.ndarray | None = None,
        parametrized: bool = False,
    ) -> None:
        k, h = p.n_loops, p.n_cycles
        shape = (k, h)
        self.relax = relax
        self.rate_data = [_RateData(shape, parametrized) for _ in range(2)]
        for data, c in zip(self.rate_data, (p.c_ul_hz, p.c_dl_hz), strict=True):
            data.load((c / p.bandwidth_hz).T, relax)
        y0 = np.log(np.maximum(p.entropy_ratio0, 1.0))[:, None]
        self.y0 = cp.Parameter((k, 1), nonneg=True) if parametrized else cp.Constant(y0)
        self.parametrized = parametrized
        self.b_u = cp.Variable(shape, nonneg=True)  # fractions of the cell bandwidth
        self.b_d = cp.Variable(shape, nonneg=True)
        r_u = cp.Variable(shape, nonneg=True)  # rate / B in nats/s/Hz
        r_d = cp.Variable(shape, nonneg=True)
        self.q = q = cp.Variable(shape, nonneg=True)  # D / n: O(1) for every loop (scaling)
        z = [cp.Variable(shape, nonneg=True) for _ in range(3)]
        self.y = y = cp.Variable(shape, nonneg=True)  # log(N' / N(v)) after each cycle

        def col(v: np.ndarray) -> np.ndarray:
            return np.repeat(np.asarray(v, dtype=float)[:, None], h, axis=1)

        # Task bits per state dimension each link (or the CPU) could carry in the whole
        # cycle: a_u = T rho R_u / n, a_d = T R_d / n, a_c = T rho f / (alpha n).
        per_dim = p.cycle_s * p.bandwidth_hz / (p.n_state * _LN2)
        a_u = cp.multiply(col(per_dim * p.rho), r_u)
        a_d = cp.multiply(col(per_dim), r_d)
        comp = col(p.cycle_s * p.rho * p.cpu_hz / (p.alpha_cycles_per_bit * p.n_state))
        growth = col(2.0 * _LN2 * p.log2_det_a / p.n_state)
        bits_exp = 2.0 * _LN2  # e = (2 ln2 / n) D = 2 ln2 q
        cons = [
            *self.rate_data[0].build(r_u, self.b_u),
            *self.rate_data[1].build(r_d, self.b_d),
            # q <= 1 / (1/a_u + 1/a_d + 1/a_c): z_i >= q^2 / a_i, sum z_i <= q.
            z[0] + z[1] + z[2] <= q,
            cp.multiply(cp.square(q), 1.0 / comp) <= z[2],
        ]
        for zi, a in ((z[0], a_u), (z[1], a_d)):
            # z a >= q^2  <=>  ||(2 q, z - a)|| <= z + a
            lhs = cp.vstack([cp.vec(2 * q, order="F"), cp.vec(zi - a, order="F")])
            cons.append(cp.SOC(cp.vec(zi + a, order="F"), lhs, axis=0))
        y_prev = cp.hstack([self.y0, y[:, :-1]]) if h > 1 else self.y0
        # y' >= log(exp(c + y - e) + 1), as exp(c + y - e - y') + exp(-y') <= 1.
        cons.append(cp.exp(growth + y_prev - bits_exp * q - y) + cp.exp(-y) <= 1.0)
        total = self.b_u + self.b_d
        objective = cp.sum(cp.multiply(col(p.weight), cp.exp(y)))
        if coupled:
            self.bandwidth = cp.sum(total, axis=0) <= 1.0
            cons.append(self.bandwidth)
        else:
            cons.append(total <= 1.0)
            lam = np.zeros(h) if price is None else np.asarray(price, dtype=float)
            objective = objective + cp.sum(total @ lam)
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        self.bandwidth_hz = p.bandwidth_hz
        if parametrized:
            self.update(p)

    def update(self, p: SequentialProblem) -> None:
        """Load the gains and start state of ``p`` (same shape and high-SNR links) into a
        parametrized program."""
        if not self.parametrized:
            raise ValueError("only a parametrized program takes new data")
        for data, c in zip(self.rate_data, (p.c_ul_hz, p.c_dl_hz), strict=True):
            data.load((c / p.bandwidth_hz).T, self.relax)
        self.y0.value = np.log(np.maximum(p.entropy_ratio0, 1.0))[:, None]

    def solve(self) -> None:
        """Solve with Clarabel; settings that end 'inaccurate' or fail are retried with
        other regularizations (the interior point is sensitive on badly scaled cells)."""
        status = "not solved"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # 'inaccurate' is handled here
            for opts in _SOLVER_SETTINGS:
                try:
                    self.problem.solve(solver=cp.CLARABEL, **opts)
                except cp.error.SolverError:
                    status = "solver_error"
                    continue
                status = str(self.problem.status)
                if status == "optimal":
                    break
        if status not in ("optimal", "optimal_inaccurate"):
            raise ValueError(f"the sequential program ended {status}")

    def allocation(self) -> tuple[np.ndarray, np.ndarray]:
        """The solution's bandwidths (Hz), ``(T, K)``."""
        b_u = np.maximum(np.asarray(self.b_u.value).T, 0.0) * self.bandwidth_hz
        b_d = np.maximum(np.asarray(self.b_d.value).T, 0.0) * self.bandwidth_hz
        return b_u, b_d


_SOLVER_SETTINGS: tuple[dict[str, float], ...] = (
    {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9},
    {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "static_regularization_constant": 1e-9},
    {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "static_regularization_constant": 1e-7},
    {},  # Clarabel's defaults (gap 1e-8)
)

HIGH_SNR = 1e6
"""Full-band SNRs ``c / B`` above this enter the exponential cone capped at it, the rest of
the rate as a linear term (see :class:`_RateData`)."""


class _RateData:
    """``r <= b log(1 + gamma / b)`` (nats; ``b`` the bandwidth fraction in [0, 1]) for the
    links of a window.

    With ``gc = min(gamma, HIGH_SNR)``, ``b log(1 + gc/b) + b log(gamma/gc) = b log(gamma/b +
    gamma/gc)`` exceeds the exact rate by ``b log(1 + (gamma/gc - 1)/(gamma/b + 1)) <=
    b^2/gc <= b/gc`` and equals it where ``gamma <= HIGH_SNR``. So it is a relaxation (for
    the bounds, ``relax``), and less ``b/gc`` where ``gamma > HIGH_SNR`` a restriction (the
    primal: feasible schedules); both within ``1/HIGH_SNR`` of the exact rate, and the
    exponential cone only ever sees ``gc`` (above ~1e7 the interior point stalls).
    """

    def __init__(self, shape: tuple[int, int], parametrized: bool) -> None:
        self.parametrized = parametrized
        if parametrized:
            self.gamma = cp.Parameter(shape, nonneg=True)
            self.slope = cp.Parameter(shape, nonneg=True)

    def load(self, gamma: np.ndarray, relax: bool) -> None:
        gc = np.minimum(gamma, HIGH_SNR)
        slope = np.log(gamma / gc)
        if not relax:
            slope = np.maximum(slope - np.where(gamma > gc, 1.0 / gc, 0.0), 0.0)
        if self.parametrized:
            self.gamma.value, self.slope.value = gc, slope
        else:
            self.gamma, self.slope = gc, slope  # constants of the program built next

    def build(self, r: Any, b: Any) -> list[Any]:
        return [r <= -cp.rel_entr(b, b + self.gamma) + cp.multiply(self.slope, b)]


@dataclass(frozen=True)
class SequentialSolution:
    """The convex program's schedule over a window (arrays ``(T, K)``)."""

    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    objective: float
    """The program's value: mean over cycles of the summed excess (cap ignored)."""
    cost: np.ndarray
    """Per-cycle excess of the schedule by :func:`schedule_cost` (the env's recursion)."""
    entropy_ratio: np.ndarray
    """``N / N(v)`` ``(T + 1, K)`` along the schedule (with the env's cap)."""
    price_per_hz: np.ndarray
    """Dual prices of the per-cycle bandwidth constraints, ``(T,)``, in summed excess per Hz
    (the program's objective is the mean over cycles)."""
    status: str

    @property
    def mean_cost(self) -> float:
        """Mean over cycles of the summed excess, as the env would count the schedule."""
        return float(self.cost.sum(axis=1).mean())


def solve_sequential(problem: SequentialProblem) -> SequentialSolution:
    """The offline optimum of the window ``problem`` (all its gains known): the convex program
    of the module docstring, solved with Clarabel."""
    prog = _Program(problem)
    prog.solve()
    b_u, b_d = prog.allocation()
    cost, ratio = schedule_cost(problem, b_u, b_d)
    t = problem.n_cycles
    objective = float(np.sum(problem.weight * (np.exp(prog.y.value.T) - 1.0)) / t)
    price = np.maximum(np.asarray(prog.bandwidth.dual_value, dtype=float), 0.0)
    return SequentialSolution(
        bandwidth_ul_hz=b_u,
        bandwidth_dl_hz=b_d,
        objective=objective,
        cost=cost,
        entropy_ratio=ratio,
        price_per_hz=price / (t * problem.bandwidth_hz),
        status=str(prog.problem.status),
    )


# -- the certified lower bound ---------------------------------------------------------------
@dataclass(frozen=True)
class BoundResult:
    """A lower bound on the mean summed excess of every schedule of the window."""

    bound: float
    """Mean over cycles of the summed excess: no policy's cost on this trace is lower."""
    per_loop: np.ndarray
    """``L_k`` lower bounds (summed over cycles, prices included), (K,)."""
    uncapped: np.ndarray
    """``U_k``: the per-loop convex programs' values, (K,)."""
    capped_alternative: np.ndarray
    """The least a loop schedule that reaches the cap can cost (:func:`_capped_alternative`),
    (K,)."""
    solver_margin: float
    """What was subtracted for the conic solver's tolerance (summed over cycles)."""

    @property
    def cap_can_pay(self) -> bool:
        """Whether reaching the cap could be cheaper for some loop (then the bound is looser
        than the program's objective)."""
        return bool(np.any(self.capped_alternative < self.uncapped))


def _task_bits_on_grid(p: SequentialProblem, grid: np.ndarray) -> np.ndarray:
    """``D_t(b)`` (best split, closed-form times) for total bandwidths ``grid`` (G,) > 0:
    ``(T, K, G)``."""
    sol = solve_p3(
        p.c_ul_hz[..., None], p.c_dl_hz[..., None], p.rho[None, :, None], grid[None, None, :]
    )
    comp = (p.alpha_cycles_per_bit / (p.rho * p.cpu_hz))[None, :, None]
    return p.cycle_s[None, :, None] / (sol.objective_s_per_bit + comp)


def _growth(p: SequentialProblem, bits: np.ndarray) -> np.ndarray:
    """Per-cycle growth factor ``2^(2 (a - D) / n)`` of ``N`` at task bits ``bits``."""
    with np.errstate(over="ignore"):
        return np.exp2((2.0 / p.n_state) * (p.log2_det_a - bits))


def _capped_alternative(
    p: SequentialProblem,
    lam: np.ndarray,
    uncapped: np.ndarray,
    stage: np.ndarray,
    y_star: np.ndarray,
    b_u: np.ndarray,
    b_d: np.ndarray,
    grid_points: int,
    full_band_cycles: Sequence[int] = (0, 1, 2, 3, 5, 8),
) -> np.ndarray:
    """A lower bound, per loop, on ``sum_t excess_t + lam_t b_t`` over the loop schedules
    that reach the cap (summed over the window, ``lam`` per bandwidth fraction), (K,).

    ``uncapped`` is ``U``, the relaxed per-loop program's value, ``stage`` (T, K) its
    optimum's per-cycle terms and ``y_star`` its states after each cycle, so that
    ``C*_t = sum_{u >= t} stage_u`` is the optimal uncapped cost-to-go from the optimum's
    state at ``t`` (principle of optimality); from any higher state, the cap included where
    ``y_star`` is below it, it is no lower (monotone). A schedule that first reaches the cap at
    cycle ``s`` follows the uncapped recursion before ``s``; joined there (state at most the
    cap) to a fixed continuation, of cost ``Cont_s`` from the cap, it is feasible for the
    uncapped program, so its cost before ``s`` is at least ``U - Cont_s``. Cycle ``s`` costs
    ``P``. From ``s + 1`` (state: the cap) the same argument bounds what follows by ``A_s =
    C*_{s+1} + min(0, min_{s' > s} delta_s')``, ``delta_s = P + A_s - Cont_s`` (a backward
    recursion over the next capped cycle). So every capped schedule costs at least
    ``U + min_s delta_s``. Continuations: the whole band for ``j`` cycles, then the
    optimum's bandwidths (best ``j``). The crude ``P + sum_t m_t - max_t m_t`` with
    ``m_t = min_b min(w g_t(b), P) + lam_t b`` (state at least ``N(v)``; on a bandwidth
    grid, by monotonicity) is valid too; the larger of the two is returned."""
    t_len, k = p.c_ul_hz.shape
    cap = 1.0 + p.unstable_penalty
    g_full = _growth(p, _task_bits_on_grid(p, np.array([p.bandwidth_hz]))[..., 0])  # (T, K)
    r_u = rate_bps(b_u, p.c_ul_hz)
    r_d = rate_bps(b_d, p.c_dl_hz)
    d_star = optimal_times(r_u, r_d, p.cpu_hz, p.rho, p.alpha_cycles_per_bit, p.cycle_s)[3]
    g_star = _growth(p, d_star)
    share = (b_u + b_d) / p.bandwidth_hz
    starts = np.arange(t_len)
    # cont[s, k]: a continuation's cost from the cap at cycle s (exact recursion, prices in).
    cont = np.full((t_len, k), np.inf)
    with np.errstate(over="ignore", invalid="ignore"):
        for j in full_band_cycles:
            r = np.full((t_len, k), cap)
            cost = np.zeros((t_len, k))
            for t in range(t_len):
                act = (starts <= t)[:, None]
                use_full = act & (starts + j > t)[:, None]
                g = np.where(use_full, g_full[t], g_star[t])
                r_next = g * r + 1.0
                step = p.weight * (r_next - 1.0) + lam[t] * np.where(use_full, 1.0, share[t])
                cost = np.where(act, cost + step, cost)
                r = np.where(act, r_next, r)
            cont = np.minimum(cont, np.where(np.isnan(cost), np.inf, cost))
    tail = np.cumsum(stage[::-1], axis=0)[::-1]  # C*_t
    # C*_{s+1}, less the solver allowance already taken off U (tails are optimal as nearly).
    slack = np.maximum(tail[0] - uncapped, 0.0)
    c_next = np.vstack([tail[1:], np.zeros((1, k))]) - slack
    # C*_{s+1} bounds the cost-to-go from the cap only if the optimum's state after cycle s
    # (y_star[s]) is at most the cap; elsewhere fall back to 0.
    c_next = np.where(y_star <= np.log(cap) + 1e-9, np.maximum(c_next, 0.0), 0.0)
    run = np.full(k, np.inf)  # min over s' > s of delta_s'
    for s in range(t_len - 1, -1, -1):
        a_s = c_next[s] + np.minimum(0.0, run)
        run = np.minimum(run, p.penalty + a_s - cont[s])
    chained = uncapped + np.minimum(0.0, run)
    # The crude bound.
    grid = np.linspace(0.0, 1.0, grid_points + 1)
    d_hi = _task_bits_on_grid(p, grid[1:] * p.bandwidth_hz)  # (T, K, G)
    g_hi = _growth(p, d_hi.transpose(0, 2, 1)).transpose(0, 2, 1)
    exc = np.minimum(p.weight[None, :, None] * g_hi, p.penalty[None, :, None])
    m = np.min(exc + lam[:, None, None] * grid[None, None, :-1], axis=2)
    m = np.minimum(m, p.penalty[None, :])  # b = 0 at the cap
    crude = p.penalty + m.sum(axis=0) - m.max(axis=0)
    return np.maximum(chained, crude)


def lagrangian_bound(
    problem: SequentialProblem, price_per_hz: np.ndarray, *, grid_points: int = 400
) -> BoundResult:
    """The Lagrangian lower bound of the module docstring at prices ``price_per_hz`` (T,)
    (in summed excess per Hz and cycle, as :attr:`SequentialSolution.price_per_hz`); valid
    for any prices >= 0 and with the env's cap."""
    p = problem
    t_len = p.n_cycles
    lam = np.asarray(price_per_hz, dtype=float).reshape(-1)
    if lam.shape != (t_len,) or not np.all(np.isfinite(lam)) or np.any(lam < 0):
        raise ValueError(f"price_per_hz must be {t_len} finite values >= 0")
    if grid_points < 2:
        raise ValueError("grid_points must be >= 2")
    # Prices in the program's units: the objective summed over cycles, b as a fraction of B.
    lam_frac = lam * t_len * p.bandwidth_hz
    prog = _Program(p, coupled=False, relax=True, price=lam_frac)
    prog.solve()
    b_u, b_d = prog.allocation()
    share = (b_u + b_d) / p.bandwidth_hz
    # The relaxed per-loop programs' values (their objective at the solution), less an
    # allowance for the solver's tolerances (duality gap 1e-9, feasibility 1e-8).
    excess = p.weight * (np.exp(np.asarray(prog.y.value).T) - 1.0)
    per_loop_value = excess.sum(axis=0) + (share * lam_frac[:, None]).sum(axis=0)
    margin = 1e-8 * (1.0 + float(np.abs(per_loop_value).sum()))
    uncapped = per_loop_value - margin / p.n_loops
    # Schedules that reach the cap (first at cycle s): see _capped_alternative.
    stage = excess + share * lam_frac[:, None]
    y_star = np.asarray(prog.y.value).T
    alt = _capped_alternative(p, lam_frac, uncapped, stage, y_star, b_u, b_d, grid_points)
    per_loop = np.minimum(uncapped, alt)
    bound = (float(per_loop.sum()) - float(lam_frac.sum())) / t_len
    return BoundResult(
        bound=bound,
        per_loop=per_loop,
        uncapped=uncapped,
        capped_alternative=alt,
        solver_margin=margin,
    )


# -- schemes ---------------------------------------------------------------------------------
class Clairvoyant(Scheme):
    """The offline optimum of the episode given its whole channel trace (privileged and
    **non-causal**: a reference, not a policy one could deploy).

    At the episode's first cycle it reads the rest of the trace (:func:`channel_trace`),
    solves the convex program (:func:`solve_sequential`) and computes the certified lower
    bound at the program's prices (:func:`lagrangian_bound`); then it plays the plan.
    ``last_plan`` and ``last_bound`` hold them.
    """

    name = "Clairvoyant"
    privileged = True

    def __init__(self, env: Any, *, seed: int | None = None) -> None:
        super().__init__(env, seed=seed)
        _check_env(env)
        self.last_plan: SequentialSolution | None = None
        self.last_bound: BoundResult | None = None
        self.last_problem: SequentialProblem | None = None
        self._start = -1

    def plan(self) -> SequentialSolution:
        core = _check_env(self.env)
        problem = SequentialProblem.from_env(core)
        self.last_problem = problem
        self.last_plan = solve_sequential(problem)
        self.last_bound = lagrangian_bound(problem, self.last_plan.price_per_hz)
        self._start = int(core.cycle)
        return self.last_plan

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        cycle = int(self.env.unwrapped.cycle)
        if self.last_plan is None or cycle == 0 or cycle < self._start:
            self.plan()
        i = cycle - self._start
        assert self.last_plan is not None
        return {
            "bandwidth_ul_hz": self.last_plan.bandwidth_ul_hz[i][None],
            "bandwidth_dl_hz": self.last_plan.bandwidth_dl_hz[i][None],
        }


class WindowPlanner:
    """The receding-horizon step of :class:`MPC` and of its causal twin
    (:class:`baselines.causal_mpc.PredictiveMPC`): one parametrized program per window length
    (compiled once, its data reloaded every cycle), solved; a numerical failure is retried
    with a freshly compiled program, and if that fails too the caller decides the cycle."""

    def __init__(self) -> None:
        self._programs: dict[int, _Program] = {}
        self.fallbacks = 0
        """Cycles whose cached program failed numerically."""

    def first_cycle(self, window: SequentialProblem) -> dict[str, np.ndarray] | None:
        """The first cycle's bandwidths ``(1, K)`` of the window's optimal schedule, or None
        when no program could solve it."""
        length = window.n_cycles
        prog = self._programs.get(length)
        if prog is None:
            prog = self._programs[length] = _Program(window, parametrized=True)
        else:
            prog.update(window)
        try:
            prog.solve()
        except ValueError:
            self.fallbacks += 1
            try:
                prog = _Program(window)
                prog.solve()
            except ValueError:
                return None
        b_u, b_d = prog.allocation()
        return {"bandwidth_ul_hz": b_u[:1], "bandwidth_dl_hz": b_d[:1]}


class Receding:
    """What :class:`MPC` and its causal twin (:class:`baselines.causal_mpc.PredictiveMPC`)
    share of the horizon: ``default_horizon``, its check, and the fixed-horizon variants,
    declared as ``class MPC2(MPC, horizon=2)``: ``default_horizon = 2``, named
    ``"MPC-H2"`` (the base's name with ``-H<horizon>``)."""

    name: ClassVar[str]
    default_horizon: ClassVar[int] = 5

    def __init_subclass__(cls, horizon: int | None = None, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if horizon is not None:
            cls.name = f"{cls.name}-H{horizon}"
            cls.default_horizon = horizon

    def _resolve_horizon(self, horizon: int | None) -> int:
        """``horizon``, or the class's default where None (ValueError unless >= 1)."""
        h = self.default_horizon if horizon is None else horizon
        if isinstance(h, bool) or not isinstance(h, int | np.integer) or h < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        return int(h)


class MPC(Receding, Scheme):
    """Receding-horizon control with perfect lookahead (privileged, non-causal): every cycle
    it solves the convex program over the next ``horizon`` cycles (fewer near the episode's
    end) from the env's true entropy state and plays the first cycle's allocation. With
    ``horizon = 1`` it is the myopic optimum of the served loops (the JointOptimal of the
    dynamic mode when it gives no loop up)."""

    name = "MPC"
    privileged = True

    def __init__(self, env: Any, *, seed: int | None = None, horizon: int | None = None) -> None:
        super().__init__(env, seed=seed)
        _check_env(env)
        self.horizon = self._resolve_horizon(horizon)
        self._planner = WindowPlanner()
        self._myopic = JointOptimal(env)
        self._trace: SequentialProblem | None = None

    @property
    def fallbacks(self) -> int:
        """Cycles whose cached program failed numerically (then re-solved afresh, or, if
        that failed too, decided by the myopic JointOptimal)."""
        return self._planner.fallbacks

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        core = self.env.unwrapped
        cycle = int(core.cycle)
        if self._trace is None or cycle == 0:
            self._trace = SequentialProblem.from_env(core)  # the whole rest of the episode
            self._offset = cycle
        start = cycle - self._offset
        length = min(self.horizon, self._trace.n_cycles - start)
        window = self._trace.window(start, length, _entropy_ratio(core))
        alloc = self._planner.first_cycle(window)
        return self._myopic.allocate(state) if alloc is None else alloc


class MPC1(MPC, horizon=1):
    """:class:`MPC` with ``horizon = 1`` (the myopic optimum, as a check): ``"MPC-H1"``."""


class MPC2(MPC, horizon=2):
    """:class:`MPC` with ``horizon = 2``: ``"MPC-H2"``."""


class MPC5(MPC, horizon=5):
    """:class:`MPC` with ``horizon = 5``: ``"MPC-H5"``."""


SCHEMES.update({cls.name: cls for cls in (Clairvoyant, MPC1, MPC2, MPC5)})
