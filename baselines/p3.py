"""Fast vectorized solver of the paper's bandwidth problem (P3).

(P3), Theorem 1 (the proof calls it (P4); see docs/model.md)::

    minimize_{B_u, B_d >= 0}   1 / (rho R(B_u; c_u)) + 1 / R(B_d; c_d)
    subject to                 B_u + B_d <= B_max

with ``R(B; c) = B log2(1 + c / B)`` (eq. (4)) and ``c = P g / N0``. The objective is the
UL + DL time per task bit; it is strictly convex and decreasing in each bandwidth, so the
constraint is tight and the problem is the 1-D strictly convex minimization of
``F(B_u) = u(B_u) + v(B_max - B_u)`` with ``u = 1/(rho R_u)`` and ``v = 1/R_d``. Its
derivative ``F'(B_u) = u'(B_u) - v'(B_d)`` runs from ``-inf`` (``B_u -> 0``) to ``+inf``
(``B_u -> B_max``), so the root is unique. We find it by safeguarded Newton on ``F'``: a
Newton step from the current point, replaced by bisection of the sign bracket whenever it
leaves the bracket. All instances of a batch iterate together in numpy until every one has
converged to machine precision (typically 5-8 iterations).

The optimal value ``F*(B_max)`` has derivative ``dF*/dB_max = v'(B_d*) = u'(B_u*)`` (envelope
theorem) and second derivative ``u'' v'' / (u'' + v'')`` (infimal convolution), returned for
the multi-loop solvers that allocate ``B_max`` across loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sc3env.link import rate_bps, rate_derivatives

_EPS = float(np.finfo(float).eps)
_PSI_TOL = 1e-12

__all__ = ["P3Solution", "inverse_rate_derivatives", "p3_objective", "solve_p3"]


@dataclass(frozen=True)
class P3Solution:
    """Solution of (P3) for a batch of instances (arrays of the broadcast shape)."""

    bandwidth_ul_hz: np.ndarray
    bandwidth_dl_hz: np.ndarray
    objective_s_per_bit: np.ndarray
    """``1/(rho R_u*) + 1/R_d*``: UL + DL seconds per task bit at the optimum."""
    marginal_s_per_bit_per_hz: np.ndarray
    """``dF*/dB_max`` (< 0): how much a hertz more of total bandwidth saves."""
    curvature_s_per_bit_per_hz2: np.ndarray
    """``d^2F*/dB_max^2`` (> 0): F* is convex in the total bandwidth."""
    iterations: int


def inverse_rate_derivatives(
    bandwidth_hz: np.ndarray, c_hz: np.ndarray, weight: np.ndarray | float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``w/R``, its first and second derivative in ``B``: ``(w/R, -w R'/R^2,
    w (2 R'^2 - R R'')/R^3)``; the second is > 0 (``1/R`` of a concave ``R`` is convex)."""
    r, r1, r2 = rate_derivatives(bandwidth_hz, c_hz)
    inv = 1.0 / r
    return weight * inv, -weight * r1 * inv * inv, weight * (2.0 * r1 * r1 - r * r2) * inv**3


def p3_objective(
    bandwidth_ul_hz: np.ndarray | float,
    bandwidth_dl_hz: np.ndarray | float,
    c_ul_hz: np.ndarray | float,
    c_dl_hz: np.ndarray | float,
    rho: np.ndarray | float,
) -> np.ndarray:
    """(P3)'s objective ``1/(rho R(B_u)) + 1/R(B_d)`` (s/bit); ``inf`` at zero bandwidth."""
    with np.errstate(divide="ignore"):
        return 1.0 / (np.asarray(rho) * rate_bps(bandwidth_ul_hz, c_ul_hz)) + 1.0 / rate_bps(
            bandwidth_dl_hz, c_dl_hz
        )


def _validate(name: str, x: np.ndarray) -> None:
    if not np.all(np.isfinite(x)) or np.any(x <= 0):
        raise ValueError(f"{name} must be finite and > 0")


def solve_p3(
    c_ul_hz: np.ndarray | float,
    c_dl_hz: np.ndarray | float,
    rho: np.ndarray | float,
    bandwidth_hz: np.ndarray | float,
    *,
    max_iter: int = 100,
    x0: np.ndarray | None = None,
) -> P3Solution:
    """Solve (P3) for every instance of a broadcast batch (see module docstring).

    Arguments:
        c_ul_hz, c_dl_hz: ``P g / N0`` of the UL and DL (Hz), > 0.
        rho: information-extraction ratio (the UL weight is ``1/rho``), > 0.
        bandwidth_hz: ``B_max`` (Hz), > 0.
        max_iter: iteration cap (bisection alone needs ~60 to reach machine precision).
        x0: optional warm start, the UL fraction ``B_u / B_max`` in (0, 1) (for example the
            previous solution when only ``bandwidth_hz`` changed a little).
    """
    c_u, c_d, rho_a, w = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (c_ul_hz, c_dl_hz, rho, bandwidth_hz))
    )
    for name, x in (("c_ul_hz", c_u), ("c_dl_hz", c_d), ("rho", rho_a), ("bandwidth_hz", w)):
        _validate(name, x)
    wu = 1.0 / rho_a
    # Start from the optimum for rates linear in bandwidth at the equal-split spectral
    # efficiencies: B_u / B_d = sqrt(r_d / (rho r_u)).
    r_u0 = np.log1p(2.0 * c_u / w)
    r_d0 = np.log1p(2.0 * c_d / w)
    ratio = np.sqrt(r_d0 / (rho_a * r_u0))
    x = ratio / (1.0 + ratio)  # B_u / B_max
    if x0 is not None:
        x0 = np.broadcast_to(np.asarray(x0, dtype=float), x.shape)
        x = np.where((x0 > 0) & (x0 < 1), x0, x)
    lo = np.zeros_like(x)
    hi = np.ones_like(x)
    done = np.zeros(x.shape, dtype=bool)
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        _, du, ddu = inverse_rate_derivatives(x * w, c_u, wu)
        _, dv, ddv = inverse_rate_derivatives((1.0 - x) * w, c_d)
        # Root of psi(x) = log(-u') - log(-v'), decreasing in x: the log makes the
        # power-law-like marginals nearly linear, so Newton converges across scales.
        psi = np.log(du / dv)
        dpsi = w * (ddu / du + ddv / dv)
        lo = np.where(psi > 0, x, lo)
        hi = np.where(psi < 0, x, hi)
        step = psi / dpsi
        x_new = x - step
        inside = (x_new > lo) & (x_new < hi)
        # A Newton step at rounding level means converged: there the sign of psi is
        # noise and the bracket can no longer be trusted.
        small = np.abs(step) <= 32.0 * _EPS * np.maximum(x, 1.0 - x)
        # |psi| is the relative mismatch of the two marginals (KKT residual).
        done |= small | (np.abs(psi) <= _PSI_TOL)
        x = np.where(
            done, np.where(small & inside, x_new, x), np.where(inside, x_new, 0.5 * (lo + hi))
        )
        if np.all(done):
            break
    bu = x * w
    bd = (1.0 - x) * w
    fu, du, ddu = inverse_rate_derivatives(bu, c_u, wu)
    fd, dv, ddv = inverse_rate_derivatives(bd, c_d)
    return P3Solution(
        bandwidth_ul_hz=bu,
        bandwidth_dl_hz=bd,
        objective_s_per_bit=fu + fd,
        # At the optimum u' = v'; the average is the better-conditioned estimate.
        marginal_s_per_bit_per_hz=0.5 * (du + dv),
        curvature_s_per_bit_per_hz2=1.0 / (1.0 / ddu + 1.0 / ddv),
        iterations=iterations,
    )
