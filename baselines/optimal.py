"""The paper's optimal allocator, Algorithm 1, for one loop and for batches of parameters.

Problem (P1) of the paper (eq. (12))::

    minimize_{p_u, p_d, t_u, t_d, B_u, B_d, f >= 0}  l
    s.t.  l >= n N(v) |det M|^(1/n) / (2^(2 (D - log2|det A|)/n) - 1) + tr(Sigma_v S)  (12b)
          D > log2|det A|                                                         (12c)
          D <= min(rho D_u, D_d)                                                  (12d)
          D_{u/d} <= t_{u/d} R(p_{u/d}, B_{u/d})                                  (12e)
          t_u + alpha D_u / f + t_d <= T                                          (12f)
          B_u + B_d <= B_max,  p_{u/d} <= P_{u/d,max},  f <= f_max               (12g)

Algorithm 1 (Theorem 1): full power and full CPU, ``p* = P_max`` and ``f* = f_max``; the
bandwidths solve (P3), ``min 1/(rho R(B_u)) + 1/R(B_d)`` s.t. ``B_u + B_d <= B_max``; the
times are the closed form (eq. (16)) ``t_u* = T/(rho R_u* G)``, ``t_d* = T/(R_d* G)``,
``t_c* = T alpha/(rho f G)`` with ``G = 1/(rho R_u*) + 1/R_d* + alpha/(rho f)``; the task bits
``D* = T/G`` (eq. (17)); the cost ``l*`` of eq. (18), ``inf`` unless ``D* > log2|det A|``.

(P3) is solved by the fast vectorized solver :func:`baselines.p3.solve_p3` (default) or by the
cvxpy reference :func:`baselines.p3_cvxpy.solve_p3_cvxpy` (``method="cvxpy"``).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Literal

import numpy as np

from baselines.p3 import P3Solution, solve_p3
from sc3env.config import LoopConfig
from sc3env.cycle import (
    Allocation,
    allocation_from_times,
    optimal_allocation_for_bandwidth,
    optimal_times,
)
from sc3env.link import rate_bps

__all__ = [
    "loop_snr_coefficients",
    "optimal_allocation",
    "optimal_allocation_batch",
    "optimal_allocation_sweep",
]

Method = Literal["fast", "cvxpy"]

BATCH_INPUTS = (
    "c_ul_hz",
    "c_dl_hz",
    "rho",
    "alpha_cycles_per_bit",
    "cpu_hz",
    "cycle_s",
    "bandwidth_hz",
)
"""The per-loop inputs of a cycle's allocation that the batch solvers
(:func:`optimal_allocation_batch`, :func:`baselines.sumrate.sum_rate_batch`) take first, in
this order: SNR coefficients, ``rho``, ``alpha``, ``f``, ``T`` and ``B_max``."""


def loop_snr_coefficients(
    loop: LoopConfig,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(c_u, c_d) = (P_u g_u / N0, P_d g_d / N0)`` in hertz at full power: the model's
    :meth:`sc3env.LoopConfig.snr_coefficients_hz` (gains default to the path-loss ones)."""
    return loop.snr_coefficients_hz(gain_ul, gain_dl)


def _positive_array(name: str, value: np.ndarray | float) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        raise ValueError(f"{name} must be finite and > 0")
    return arr


def _solve_p3(
    method: Method,
    c_ul_hz: np.ndarray,
    c_dl_hz: np.ndarray,
    rho: np.ndarray | float,
    bandwidth_hz: np.ndarray | float,
) -> P3Solution:
    if method == "fast":
        return solve_p3(c_ul_hz, c_dl_hz, rho, bandwidth_hz)
    if method == "cvxpy":
        from baselines.p3_cvxpy import solve_p3_cvxpy  # cvxpy only when asked for

        return solve_p3_cvxpy(c_ul_hz, c_dl_hz, rho, bandwidth_hz)
    raise ValueError(f"method must be 'fast' or 'cvxpy', got {method!r}")


def optimal_allocation(
    loop: LoopConfig,
    *,
    method: Method = "fast",
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
    cpu_hz: np.ndarray | float | None = None,
) -> Allocation:
    """Algorithm 1 for one loop: the optimal allocation of (P1) and what it achieves.

    Arguments:
        loop: the loop (``bandwidth_hz`` is ``B_max``, ``cpu_hz`` is ``f_max``).
        method: ``"fast"`` (vectorized safeguarded Newton) or ``"cvxpy"`` (the reference).
        gain_ul, gain_dl: linear power gains (default: the loop's path-loss gains).
        cpu_hz: CPU frequency granted to the loop (default ``f_max``; at most ``f_max``).

    Gains and ``cpu_hz`` may be arrays (broadcast); the returned
    :class:`~sc3env.cycle.Allocation` then holds arrays. Its feasibility is re-checked by
    :func:`sc3env.cycle.evaluate_allocation`.
    """
    f = loop.cpu_hz if cpu_hz is None else _positive_array("cpu_hz", cpu_hz)
    c_u, c_d = loop_snr_coefficients(loop, gain_ul, gain_dl)
    sol = _solve_p3(method, c_u, c_d, loop.rho, loop.bandwidth_hz)
    # Steps 4-6: closed-form times, D*, stability and l* for these bandwidths (the model).
    return optimal_allocation_for_bandwidth(
        loop,
        sol.bandwidth_ul_hz,
        sol.bandwidth_dl_hz,
        cpu_hz=f,
        gain_ul=gain_ul,
        gain_dl=gain_dl,
    )


def optimal_allocation_batch(
    *,
    c_ul_hz: np.ndarray | float,
    c_dl_hz: np.ndarray | float,
    rho: np.ndarray | float,
    alpha_cycles_per_bit: np.ndarray | float,
    cpu_hz: np.ndarray | float,
    cycle_s: np.ndarray | float,
    bandwidth_hz: np.ndarray | float,
    n_state: np.ndarray | float,
    log2_det_a: np.ndarray | float,
    lqr_scale: np.ndarray | float,
    lqr_floor: np.ndarray | float,
    method: Method = "fast",
) -> Allocation:
    """Algorithm 1 over arrays of parameters (all broadcast together), without Python loops.

    Every argument is an array (or scalar) of one loop parameter: the SNR coefficients
    ``c = P g / N0`` (Hz) at full power, ``rho``, ``alpha``, the CPU frequency ``f`` (Hz, used
    in full), ``T`` (s), ``B_max`` (Hz), and the control numbers of the bound (eq. (9)).
    Returns an :class:`~sc3env.cycle.Allocation` of arrays of the broadcast shape (``feasible``
    is ``True``: the closed form meets every constraint by construction).
    """
    names = (*BATCH_INPUTS, "n_state", "log2_det_a", "lqr_scale", "lqr_floor")
    values = (
        c_ul_hz,
        c_dl_hz,
        rho,
        alpha_cycles_per_bit,
        cpu_hz,
        cycle_s,
        bandwidth_hz,
        n_state,
        log2_det_a,
        lqr_scale,
        lqr_floor,
    )
    arrays = dict(
        zip(names, np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in values)), strict=True)
    )
    for name in ("c_ul_hz", "c_dl_hz", "alpha_cycles_per_bit", "cpu_hz", "cycle_s"):
        _positive_array(name, arrays[name])
    _positive_array("bandwidth_hz", arrays["bandwidth_hz"])
    rho_ = arrays["rho"]
    if not np.all((rho_ > 0) & (rho_ < 1)):
        raise ValueError("rho must be in the open interval (0, 1)")
    if not np.all(np.isfinite(arrays["n_state"])) or not np.all(arrays["n_state"] >= 1):
        raise ValueError("n_state must be >= 1")
    if not np.all(np.isfinite(arrays["log2_det_a"])):
        raise ValueError("log2_det_a must be finite")
    for name in ("lqr_scale", "lqr_floor"):
        if not np.all(np.isfinite(arrays[name])) or not np.all(arrays[name] >= 0):
            raise ValueError(f"{name} must be finite and >= 0")

    c_u, c_d = arrays["c_ul_hz"], arrays["c_dl_hz"]
    f, alpha, big_t = arrays["cpu_hz"], arrays["alpha_cycles_per_bit"], arrays["cycle_s"]
    sol = _solve_p3(method, c_u, c_d, rho_, arrays["bandwidth_hz"])
    b_u = np.asarray(sol.bandwidth_ul_hz, dtype=float)
    b_d = np.asarray(sol.bandwidth_dl_hz, dtype=float)
    t_u, t_c, t_d, _ = optimal_times(rate_bps(b_u, c_u), rate_bps(b_d, c_d), f, rho_, alpha, big_t)
    params = SimpleNamespace(**arrays)  # the loop parameters, as a LoopConfig names them
    return allocation_from_times(params, b_u, b_d, t_u, t_c, t_d, f, c_u, c_d)


def optimal_allocation_sweep(
    loop: LoopConfig,
    *,
    bandwidth_hz: np.ndarray | float | None = None,
    cpu_hz: np.ndarray | float | None = None,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
    method: Method = "fast",
) -> Allocation:
    """:func:`optimal_allocation_batch` for one loop with some parameters swept.

    ``bandwidth_hz`` (``B_max``), ``cpu_hz`` (``f_max``) and the gains default to the loop's
    values and broadcast together, e.g. ``bandwidth_hz=B[None, :], cpu_hz=F[:, None]`` for the
    grid of the paper's Fig. 4.
    """
    c_u, c_d = loop_snr_coefficients(loop, gain_ul, gain_dl)
    return optimal_allocation_batch(
        c_ul_hz=c_u,
        c_dl_hz=c_d,
        rho=loop.rho,
        alpha_cycles_per_bit=loop.alpha_cycles_per_bit,
        cpu_hz=loop.cpu_hz if cpu_hz is None else cpu_hz,
        cycle_s=loop.cycle_s,
        bandwidth_hz=loop.bandwidth_hz if bandwidth_hz is None else bandwidth_hz,
        n_state=loop.n_state,
        log2_det_a=loop.log2_det_a,
        lqr_scale=loop.lqr_scale,
        lqr_floor=loop.lqr_floor,
        method=method,
    )
