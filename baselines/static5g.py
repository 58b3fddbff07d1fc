"""The paper's "static configuration" comparison scheme: 5G NR FDD split, slot format 34.

Section IV of the paper: equal FDD bandwidth split ``B_u = B_d = B_max / 2`` and fixed times
``t_u = 6T/7``, ``t_c = T/14``, ``t_d = T/14`` (NR slot format 34, 3GPP TS 38.213), at full
power and full CPU ``f = f_max``. Nothing is optimized; the bits follow from eqs. (3)-(7):
``D_u = min(t_u R_u, t_c f / alpha)`` (the computing slot caps what is processed, eq. (6)),
``D_d = t_d R_d`` and ``D = min(rho D_u, D_d)``.
"""

from __future__ import annotations

import numpy as np

from baselines.optimal import loop_snr_coefficients
from sc3env.config import LoopConfig
from sc3env.cycle import Allocation, allocation_from_times, evaluate_allocation

__all__ = [
    "STATIC_TIME_FRACTIONS",
    "static_5g_allocation",
    "static_5g_batch",
]

STATIC_TIME_FRACTIONS: tuple[float, float, float] = (6.0 / 7.0, 1.0 / 14.0, 1.0 / 14.0)
"""``(t_u, t_c, t_d) / T`` of NR slot format 34 as the paper maps it."""


def static_5g_allocation(
    loop: LoopConfig,
    *,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
) -> Allocation:
    """The static 5G allocation of one loop and what it achieves (see module docstring)."""
    b = loop.bandwidth_hz
    t = loop.cycle_s
    fu, fc, fd = STATIC_TIME_FRACTIONS
    if gain_ul is not None or gain_dl is not None:
        loop_snr_coefficients(loop, gain_ul, gain_dl)  # validates the gains (ValueError)
    return evaluate_allocation(
        loop,
        bandwidth_ul_hz=0.5 * b,
        bandwidth_dl_hz=0.5 * b,
        time_ul_s=fu * t,
        time_comp_s=fc * t,
        time_dl_s=fd * t,
        cpu_hz=loop.cpu_hz,
        gain_ul=gain_ul,
        gain_dl=gain_dl,
    )


def static_5g_batch(
    loop: LoopConfig,
    *,
    bandwidth_hz: np.ndarray | float | None = None,
    cpu_hz: np.ndarray | float | None = None,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
) -> Allocation:
    """The static scheme for one loop with ``B_max``, ``f_max`` or the gains swept (arrays
    broadcast; no Python loop). Returns an :class:`~sc3env.cycle.Allocation` of arrays."""
    b = np.asarray(loop.bandwidth_hz if bandwidth_hz is None else bandwidth_hz, dtype=float)
    f = np.asarray(loop.cpu_hz if cpu_hz is None else cpu_hz, dtype=float)
    for name, v in (("bandwidth_hz", b), ("cpu_hz", f)):
        if not np.all(np.isfinite(v)) or not np.all(v > 0):
            raise ValueError(f"{name} must be finite and > 0")
    c_u, c_d = loop_snr_coefficients(loop, gain_ul, gain_dl)
    b, f, c_u, c_d = np.broadcast_arrays(b, f, c_u, c_d)
    fu, fc, fd = STATIC_TIME_FRACTIONS
    t = loop.cycle_s
    t_u, t_c, t_d = (np.full(b.shape, x * t) for x in (fu, fc, fd))
    return allocation_from_times(loop, 0.5 * b, 0.5 * b, t_u, t_c, t_d, f, c_u, c_d)
