"""One SC³ cycle: an allocation -> bits, task bits and LQR cost (paper eqs. (3)-(9), (16)-(18)).

Array functions broadcast over loops; :func:`evaluate_allocation` wraps them for one
:class:`~sc3env.config.LoopConfig` and reports which constraint, if any, fails.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sc3env.config import LoopConfig
from sc3env.control import excess_cost
from sc3env.link import rate_bps

__all__ = [
    "Allocation",
    "allocation_from_times",
    "cycle_bits",
    "evaluate_allocation",
    "optimal_allocation_for_bandwidth",
    "optimal_times",
    "time_per_task_bit_s",
]

# Relative slack when checking "<=" constraints of a computed allocation (float rounding).
FEASIBILITY_RTOL = 1e-9


def time_per_task_bit_s(
    rate_ul_bps: np.ndarray | float,
    rate_dl_bps: np.ndarray | float,
    cpu_hz: np.ndarray | float,
    rho: np.ndarray | float,
    alpha_cycles_per_bit: np.ndarray | float,
) -> np.ndarray:
    """``G = 1/(rho R_u) + 1/R_d + alpha/(rho f)``: seconds of UL + compute + DL per task bit.

    The denominator of eqs. (16)-(17). ``inf`` when either rate is zero.
    """
    ru = np.asarray(rate_ul_bps, dtype=float)
    rd = np.asarray(rate_dl_bps, dtype=float)
    rho = np.asarray(rho, dtype=float)
    with np.errstate(divide="ignore"):
        return (
            1.0 / (rho * ru)
            + 1.0 / rd
            + np.asarray(alpha_cycles_per_bit) / (rho * np.asarray(cpu_hz, dtype=float))
        )


def optimal_times(
    rate_ul_bps: np.ndarray | float,
    rate_dl_bps: np.ndarray | float,
    cpu_hz: np.ndarray | float,
    rho: np.ndarray | float,
    alpha_cycles_per_bit: np.ndarray | float,
    cycle_s: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form optimal times for given rates (Theorem 1, eqs. (16)-(17)).

    ``t_u* = T / (rho R_u G)``, ``t_c* = T alpha / (rho f G)``, ``t_d* = T / (R_d G)`` and
    ``D* = T / G``, with ``G`` from :func:`time_per_task_bit_s`. They balance the links,
    ``rho t_u R_u = t_d R_d = D*`` (Lemma 1), and fill the cycle, ``t_u + t_c + t_d = T``.
    Where a rate is zero nothing can be carried: ``D* = 0`` and the whole cycle is given to
    the UL (``t_u = T``, ``t_c = t_d = 0``).

    Returns ``(time_ul_s, time_comp_s, time_dl_s, task_bits)``.
    """
    ru = np.asarray(rate_ul_bps, dtype=float)
    rd = np.asarray(rate_dl_bps, dtype=float)
    rho = np.asarray(rho, dtype=float)
    f = np.asarray(cpu_hz, dtype=float)
    t = np.asarray(cycle_s, dtype=float)
    g = time_per_task_bit_s(ru, rd, f, rho, alpha_cycles_per_bit)
    ok = (ru > 0) & (rd > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(ok, t / g, 0.0)
        t_u = np.where(ok, d / (rho * ru), t)
        t_d = np.where(ok, d / rd, 0.0)
    t_c = np.where(ok, d * np.asarray(alpha_cycles_per_bit) / (rho * f), 0.0)
    return t_u, t_c, t_d, d


def cycle_bits(
    bandwidth_ul_hz: np.ndarray | float,
    bandwidth_dl_hz: np.ndarray | float,
    time_ul_s: np.ndarray | float,
    time_comp_s: np.ndarray | float,
    time_dl_s: np.ndarray | float,
    cpu_hz: np.ndarray | float,
    snr_coef_ul_hz: np.ndarray | float,
    snr_coef_dl_hz: np.ndarray | float,
    rho: np.ndarray | float,
    alpha_cycles_per_bit: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bits carried in one cycle for given bandwidths and times (eqs. (3)-(7)).

    ``bits_ul = min(t_u R_u, t_c f / alpha)``: raw sensing bits that are both uploaded and
    processed within the compute slot (the slot caps processing, eq. (6));
    ``bits_dl = t_d R_d``; task bits ``D = min(rho bits_ul, bits_dl)`` (eq. (7)).
    """
    r_u = rate_bps(bandwidth_ul_hz, snr_coef_ul_hz)
    r_d = rate_bps(bandwidth_dl_hz, snr_coef_dl_hz)
    processed = np.asarray(time_comp_s) * np.asarray(cpu_hz) / np.asarray(alpha_cycles_per_bit)
    bits_ul = np.minimum(np.asarray(time_ul_s) * r_u, processed)
    bits_dl = np.asarray(time_dl_s) * r_d
    return bits_ul, bits_dl, np.minimum(np.asarray(rho) * bits_ul, bits_dl)


@dataclass(frozen=True)
class Allocation:
    """One loop's (or an array of loops') decisions for a cycle and what they achieve."""

    bandwidth_ul_hz: Any
    bandwidth_dl_hz: Any
    time_ul_s: Any
    time_comp_s: Any
    time_dl_s: Any
    cpu_hz: Any
    bits_ul: Any
    """Raw UL bits uploaded and processed in the cycle."""
    bits_dl: Any
    """DL bits delivered in the cycle."""
    task_bits: Any
    """``D = min(rho bits_ul, bits_dl)`` (eq. (7))."""
    lqr_cost: Any
    """The bound of eq. (9); ``inf`` when unstable."""
    stable: Any
    """``D > log2|det A|`` (eq. (10))."""
    excess_cost: Any
    """Cost above the full-information floor ``tr(Sigma S)``; ``inf`` when unstable."""
    feasible: bool = True
    violations: tuple[str, ...] = ()
    """Names of the constraints that fail (empty when feasible)."""

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist() if v.ndim else v.item()
            elif isinstance(v, np.generic):
                out[k] = v.item()
        out["violations"] = list(self.violations)
        return out


_OUTCOME_FIELDS = ("bits_ul", "bits_dl", "task_bits", "lqr_cost", "stable", "excess_cost")
"""The fields of an :class:`Allocation` that follow from its six decisions (the first fields)."""


def allocation_from_times(
    params: LoopConfig | Any,
    bandwidth_ul_hz: np.ndarray | float,
    bandwidth_dl_hz: np.ndarray | float,
    time_ul_s: np.ndarray | float,
    time_comp_s: np.ndarray | float,
    time_dl_s: np.ndarray | float,
    cpu_hz: np.ndarray | float,
    snr_coef_ul_hz: np.ndarray | float,
    snr_coef_dl_hz: np.ndarray | float,
) -> Allocation:
    """The bits (:func:`cycle_bits`), then the bound of eq. (9), of bandwidths and times that
    meet the constraints by construction: an :class:`Allocation` holding the arguments as
    given (``feasible``, nothing checked; :func:`evaluate_allocation` checks).

    ``params``: a :class:`~sc3env.config.LoopConfig`, or any object with its attributes
    ``rho, alpha_cycles_per_bit, n_state, log2_det_a, lqr_scale, lqr_floor`` (arrays of
    loops, e.g. a :class:`types.SimpleNamespace`).
    """
    bits_ul, bits_dl, d = cycle_bits(
        bandwidth_ul_hz,
        bandwidth_dl_hz,
        time_ul_s,
        time_comp_s,
        time_dl_s,
        cpu_hz,
        snr_coef_ul_hz,
        snr_coef_dl_hz,
        params.rho,
        params.alpha_cycles_per_bit,
    )
    excess = excess_cost(d, params.n_state, params.log2_det_a, params.lqr_scale)
    return Allocation(
        bandwidth_ul_hz=bandwidth_ul_hz,
        bandwidth_dl_hz=bandwidth_dl_hz,
        time_ul_s=time_ul_s,
        time_comp_s=time_comp_s,
        time_dl_s=time_dl_s,
        cpu_hz=cpu_hz,
        bits_ul=bits_ul,
        bits_dl=bits_dl,
        task_bits=d,
        lqr_cost=excess + params.lqr_floor,
        stable=d > params.log2_det_a,
        excess_cost=excess,
    )


def _check_constraints(
    loop: LoopConfig,
    b_u: np.ndarray,
    b_d: np.ndarray,
    t_u: np.ndarray,
    t_c: np.ndarray,
    t_d: np.ndarray,
    f: np.ndarray,
) -> tuple[str, ...]:
    tol = 1.0 + FEASIBILITY_RTOL
    checks = {
        "bandwidth_ul_hz >= 0": np.all(b_u >= 0),
        "bandwidth_dl_hz >= 0": np.all(b_d >= 0),
        "time_ul_s >= 0": np.all(t_u >= 0),
        "time_comp_s >= 0": np.all(t_c >= 0),
        "time_dl_s >= 0": np.all(t_d >= 0),
        "cpu_hz >= 0": np.all(f >= 0),
        "bandwidth_ul_hz + bandwidth_dl_hz <= bandwidth_hz (eq. 12f)": np.all(
            b_u + b_d <= loop.bandwidth_hz * tol
        ),
        "time_ul_s + time_comp_s + time_dl_s <= cycle_s (eq. 8)": np.all(
            t_u + t_c + t_d <= loop.cycle_s * tol
        ),
        "cpu_hz <= loop cpu_hz (eq. 12f)": np.all(f <= loop.cpu_hz * tol),
    }
    return tuple(name for name, ok in checks.items() if not ok)


def evaluate_allocation(
    loop: LoopConfig,
    *,
    bandwidth_ul_hz: np.ndarray | float,
    bandwidth_dl_hz: np.ndarray | float,
    time_ul_s: np.ndarray | float,
    time_comp_s: np.ndarray | float,
    time_dl_s: np.ndarray | float,
    cpu_hz: np.ndarray | float | None = None,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
) -> Allocation:
    """Evaluate any allocation of one loop: bits, task bits, LQR cost and feasibility.

    Channel gains default to the loop's path-loss gains; pass ``gain_ul``/``gain_dl``
    (linear power gains) to evaluate under another channel. ``cpu_hz`` defaults to the loop's
    ``f_max``. Arrays broadcast (for example a sweep over bandwidths of one loop).
    """
    f = np.asarray(loop.cpu_hz if cpu_hz is None else cpu_hz, dtype=float)
    arrays = [np.asarray(x, dtype=float) for x in (bandwidth_ul_hz, bandwidth_dl_hz)]
    b_u, b_d = arrays
    t_u, t_c, t_d = (np.asarray(x, dtype=float) for x in (time_ul_s, time_comp_s, time_dl_s))
    for name, val in (
        ("bandwidth_ul_hz", b_u),
        ("bandwidth_dl_hz", b_d),
        ("time_ul_s", t_u),
        ("time_comp_s", t_c),
        ("time_dl_s", t_d),
        ("cpu_hz", f),
    ):
        if not np.all(np.isfinite(val)):
            raise ValueError(f"{name} must be finite")
    c_u, c_d = loop.snr_coefficients_hz(gain_ul, gain_dl)
    violations = _check_constraints(loop, b_u, b_d, t_u, t_c, t_d, f)
    decisions = (b_u, b_d, t_u, t_c, t_d, f)
    # What the decisions achieve, clipped at 0, reported with the decisions as given.
    achieved = allocation_from_times(loop, *(np.maximum(x, 0.0) for x in decisions), c_u, c_d)
    return Allocation(
        *(_out(x) for x in decisions),
        **{name: _out(getattr(achieved, name)) for name in _OUTCOME_FIELDS},
        feasible=not violations,
        violations=violations,
    )


def optimal_allocation_for_bandwidth(
    loop: LoopConfig,
    bandwidth_ul_hz: np.ndarray | float,
    bandwidth_dl_hz: np.ndarray | float,
    *,
    cpu_hz: np.ndarray | float | None = None,
    gain_ul: np.ndarray | float | None = None,
    gain_dl: np.ndarray | float | None = None,
) -> Allocation:
    """Given bandwidths, the optimal times (closed form, eqs. (16)-(17)) and what they achieve."""
    f = loop.cpu_hz if cpu_hz is None else cpu_hz
    c_u, c_d = loop.snr_coefficients_hz(gain_ul, gain_dl)
    t_u, t_c, t_d, _ = optimal_times(
        rate_bps(bandwidth_ul_hz, c_u),
        rate_bps(bandwidth_dl_hz, c_d),
        f,
        loop.rho,
        loop.alpha_cycles_per_bit,
        loop.cycle_s,
    )
    return evaluate_allocation(
        loop,
        bandwidth_ul_hz=bandwidth_ul_hz,
        bandwidth_dl_hz=bandwidth_dl_hz,
        time_ul_s=t_u,
        time_comp_s=t_c,
        time_dl_s=t_d,
        cpu_hz=f,
        gain_ul=gain_ul,
        gain_dl=gain_dl,
    )


def _out(x: np.ndarray) -> Any:
    x = np.asarray(x)
    return x.item() if x.ndim == 0 else x
