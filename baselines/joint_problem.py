"""The joint problem's data: :class:`JointProblem` (validated per-loop arrays of a batch of
cells) and :class:`JointSolution`; see :mod:`baselines.joint` for the problem and method."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from baselines.requirement import penalty_task_bits
from sc3env.config import LoopConfig, loop_array
from sc3env.link import snr_coefficient_hz

__all__ = ["JointProblem", "JointSolution", "loop_parameter_arrays"]

_LN2 = float(np.log(2.0))

_LOOP_FIELDS = (
    "power_ul_w",
    "power_dl_w",
    "noise_w_per_hz",
    "rho",
    "alpha_cycles_per_bit",
    "cycle_s",
    "n_state",
    "log2_det_a",
    "lqr_scale",
    "det_m_root",
    "noise_entropy_power",
    "gain_ul",
    "gain_dl",
    "cpu_hz",
)


def loop_parameter_arrays(loops: Sequence[LoopConfig]) -> dict[str, np.ndarray]:
    """The per-loop numbers the joint problem reads, as ``(K,)`` arrays (cacheable)."""
    return {f: loop_array(loops, f) for f in _LOOP_FIELDS}


@dataclass(frozen=True)
class JointProblem:
    """One or a batch of cells: per-loop arrays of shape ``(N, K)`` (or ``(K,)``).

    ``bandwidth_hz`` has shape ``(N,)`` (or scalar). ``cpu_hz`` is each loop's own CPU
    ``(N, K)`` when ``cpu_shared`` is False, and the pool ``(N,)`` when True.
    ``penalty`` (stationary) caps each loop's excess cost (``None``: no cap, ``inf``).
    ``dynamic_log_coef`` (dynamic) is ``log(n |det M|^(1/n) |det A|^(2/n) N_i)`` per loop.
    """

    c_ul_hz: np.ndarray
    c_dl_hz: np.ndarray
    rho: np.ndarray
    alpha_cycles_per_bit: np.ndarray
    cycle_s: np.ndarray
    n_state: np.ndarray
    log2_det_a: np.ndarray
    lqr_scale: np.ndarray
    bandwidth_hz: np.ndarray
    cpu_hz: np.ndarray
    cpu_shared: bool = False
    cost_mode: str = "stationary"
    penalty: np.ndarray | None = None
    dynamic_log_coef: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.cost_mode not in ("stationary", "dynamic"):
            raise ValueError(f"cost_mode must be 'stationary' or 'dynamic', got {self.cost_mode!r}")
        c_ul = np.atleast_1d(np.asarray(self.c_ul_hz, dtype=float))
        batch = c_ul.ndim == 2
        shape = c_ul.shape if batch else (1, c_ul.shape[0])
        n = shape[0]

        def per_loop(name: str, x: np.ndarray | float) -> np.ndarray:
            a = np.broadcast_to(np.asarray(x, dtype=float), shape if batch else shape[1:])
            a = a.reshape(shape).copy()
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite")
            return a

        def per_cell(name: str, x: np.ndarray | float) -> np.ndarray:
            a = np.asarray(x, dtype=float).reshape(-1)
            a = np.broadcast_to(a, (n,)).copy()
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"{name} must be finite and > 0")
            return a

        for name in ("c_ul_hz", "c_dl_hz", "rho", "alpha_cycles_per_bit", "cycle_s", "n_state"):
            a = per_loop(name, getattr(self, name))
            if np.any(a <= 0):
                raise ValueError(f"{name} must be > 0")
            object.__setattr__(self, name, a)
        object.__setattr__(self, "log2_det_a", per_loop("log2_det_a", self.log2_det_a))
        scale = per_loop("lqr_scale", self.lqr_scale)
        if np.any(scale < 0):
            raise ValueError("lqr_scale must be >= 0")
        object.__setattr__(self, "lqr_scale", scale)
        object.__setattr__(self, "bandwidth_hz", per_cell("bandwidth_hz", self.bandwidth_hz))
        if self.cpu_shared:
            object.__setattr__(self, "cpu_hz", per_cell("cpu_hz", self.cpu_hz))
        else:
            cpu = per_loop("cpu_hz", self.cpu_hz)
            if np.any(cpu <= 0):
                raise ValueError("cpu_hz must be > 0")
            object.__setattr__(self, "cpu_hz", cpu)
        pen = np.inf if self.penalty is None else np.asarray(self.penalty, float)
        pen = np.broadcast_to(pen, shape if batch else shape[1:]).reshape(shape).copy()
        if np.any(np.isnan(pen)) or np.any(pen < 0):
            raise ValueError("penalty must be >= 0 (inf for none)")
        object.__setattr__(self, "penalty", pen)
        if self.cost_mode == "dynamic":
            if self.dynamic_log_coef is None:
                raise ValueError("dynamic_log_coef is required in dynamic cost mode")
            object.__setattr__(
                self, "dynamic_log_coef", per_loop("dynamic_log_coef", self.dynamic_log_coef)
            )
        object.__setattr__(self, "_batched", batch)

    @property
    def shape(self) -> tuple[int, int]:
        return self.c_ul_hz.shape

    @classmethod
    def from_loops(
        cls,
        loops: Sequence[LoopConfig],
        *,
        bandwidth_hz: float,
        gain_ul: np.ndarray | None = None,
        gain_dl: np.ndarray | None = None,
        cpu_hz: float | np.ndarray | None = None,
        cpu_shared: bool = False,
        cost_mode: str = "stationary",
        penalty: np.ndarray | float | None = None,
        entropy_state: np.ndarray | None = None,
        params: dict[str, np.ndarray] | None = None,
    ) -> JointProblem:
        """Build the problem of one cell from loop configs and (optionally) current gains.

        ``gain_ul``/``gain_dl`` may carry leading batch dims ``(N, K)``; they default to the
        loops' path-loss gains. ``entropy_state`` (dynamic mode) is each loop's ``N_i``.
        ``params``: :func:`loop_parameter_arrays` of ``loops``, if the caller caches it.
        """
        arr = loop_parameter_arrays(loops) if params is None else params
        g_u = arr["gain_ul"] if gain_ul is None else np.asarray(gain_ul)
        g_d = arr["gain_dl"] if gain_dl is None else np.asarray(gain_dl)
        if cpu_hz is None:
            cpu_hz = arr["cpu_hz"]
        log_coef = None
        if cost_mode == "dynamic":
            ent = arr["noise_entropy_power"] if entropy_state is None else entropy_state
            log_coef = (
                np.log(arr["n_state"] * arr["det_m_root"] * np.asarray(ent))
                + 2.0 * _LN2 * arr["log2_det_a"] / arr["n_state"]
            )
        return cls(
            c_ul_hz=snr_coefficient_hz(arr["power_ul_w"], g_u, arr["noise_w_per_hz"]),
            c_dl_hz=snr_coefficient_hz(arr["power_dl_w"], g_d, arr["noise_w_per_hz"]),
            rho=arr["rho"],
            alpha_cycles_per_bit=arr["alpha_cycles_per_bit"],
            cycle_s=arr["cycle_s"],
            n_state=arr["n_state"],
            log2_det_a=arr["log2_det_a"],
            lqr_scale=arr["lqr_scale"],
            bandwidth_hz=np.asarray(bandwidth_hz, dtype=float),
            cpu_hz=np.asarray(cpu_hz, dtype=float),
            cpu_shared=cpu_shared,
            cost_mode=cost_mode,
            penalty=None if penalty is None else np.asarray(penalty, dtype=float),
            dynamic_log_coef=log_coef,
        )


@dataclass(frozen=True)
class JointSolution:
    """Per-loop allocation of the joint optimum (shapes as the problem's)."""

    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    cpu_hz: np.ndarray
    task_bits: np.ndarray
    cost: np.ndarray
    """Per-loop cost as counted by the objective (capped excess, or dynamic excess)."""
    served: np.ndarray
    """Loops given resources (False: given up, costing their penalty)."""
    objective: np.ndarray
    """Sum of ``cost`` per cell."""
    price_bandwidth_per_hz: np.ndarray
    """Lagrange multiplier of the bandwidth constraint (cost per Hz)."""
    price_cpu_per_hz: np.ndarray
    optimality_gap: np.ndarray
    """Proven bound on ``objective - optimum``; 0 when optimality is proven."""
    newton_iterations: int


def _repeat_cells(prob: JointProblem, idx: np.ndarray) -> JointProblem:
    """The problem restricted to (or repeating) cells ``idx``, for batched sub-solves
    (arrays already validated: rows are copied without a second validation)."""
    if prob._batched and prob.shape[0] == 1 and np.size(idx) == 1 and np.ravel(idx)[0] == 0:
        return prob  # (the one cell itself: its arrays are never written)
    out = object.__new__(JointProblem)
    for f in fields(JointProblem):
        v = getattr(prob, f.name)
        object.__setattr__(out, f.name, v[idx] if isinstance(v, np.ndarray) else v)
    object.__setattr__(out, "_batched", True)
    return out


def _penalty_task_bits(prob: JointProblem) -> np.ndarray:
    """Task bits at which the cost equals the penalty: stationary, :func:`penalty_task_bits`;
    dynamic ``(log_coef - log P) / beta`` (``-inf`` without one: every D is fine)."""
    if prob.cost_mode == "dynamic":
        beta = 2.0 * _LN2 / prob.n_state
        with np.errstate(divide="ignore"):
            return (prob.dynamic_log_coef - np.log(prob.penalty)) / beta
    return penalty_task_bits(prob.log2_det_a, prob.n_state, prob.lqr_scale, prob.penalty)
