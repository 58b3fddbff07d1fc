"""Exact coupling of per-loop cost curves over a shared budget: a min-plus dynamic programme.

The cell problem ``min sum_k c_k(b_k)  s.t.  sum_k b_k <= B`` with each ``c_k``
non-increasing (not convex: the penalty cap makes a step or a kink at a loop's requirement)
is solved exactly on the grid ``b_k = i_k Delta``, ``Delta = B / G``. Monotonicity also gives a
certified lower bound on the continuous optimum (``docs/csi.md``): for any feasible ``b_k``,
``i_k = floor(b_k / Delta)`` satisfies ``sum i_k <= G`` and ``c_k(b_k) >= c_k((i_k + 1) Delta)``
(``c_k(B)`` when ``b_k = B``), so the same programme on the shifted values bounds it below.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Coupling", "dp_couple"]


@dataclass(frozen=True)
class Coupling:
    """Result of :func:`dp_couple`; arrays lead with the batch shape of the costs."""

    index: np.ndarray
    """Grid cells of each loop, integer ``batch + (K,)``, ``sum <= G``."""
    value: np.ndarray
    """``sum_k costs[k, index_k]``: the grid optimum (an upper bound on the continuous one)."""
    lower_bound: np.ndarray
    """Certified lower bound on ``min sum_k c_k(b_k)`` over continuous ``sum b_k <= B``."""


def _check(costs: np.ndarray, tol: float) -> np.ndarray:
    c = np.asarray(costs, dtype=float)
    if c.ndim < 2 or c.shape[-1] < 2:
        raise ValueError(f"costs must have shape (..., K, G + 1) with G >= 1, got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("costs must be finite")
    rise = np.diff(c, axis=-1)
    scale = np.maximum(np.abs(c[..., :-1]), 1.0)
    if np.any(rise > tol * scale):
        raise ValueError("costs must be non-increasing along the grid axis (last axis)")
    return c


def _min_plus(costs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward DP: ``V[j]`` = least cost of the first loops within ``j`` cells; returns the
    last table ``batch + (G+1,)`` and the argmins ``batch + (K, G+1)``."""
    *batch, k, g1 = costs.shape
    j = np.arange(g1)
    # M[j, i] = V[j - i] + c[i] for i <= j: the min-plus convolution as one masked array.
    lag = j[:, None] - j[None, :]
    valid = lag >= 0
    lag = np.where(valid, lag, 0)
    choice = np.empty((*batch, k, g1), dtype=np.int64)
    value = np.minimum.accumulate(costs[..., 0, :], axis=-1)  # within j: use at most j
    choice[..., 0, :] = np.argmin(
        np.where(valid, costs[..., 0, None, :], np.inf), axis=-1
    )  # the best i <= j
    for kk in range(1, k):
        m = value[..., lag] + costs[..., kk, None, :]
        m = np.where(valid, m, np.inf)
        best = np.argmin(m, axis=-1)
        choice[..., kk, :] = best
        value = np.take_along_axis(m, best[..., None], axis=-1)[..., 0]
    return value, choice


def dp_couple(costs: np.ndarray, *, tol: float = 1e-9) -> Coupling:
    """Exact grid allocation of ``G`` cells among ``K`` loops and a certified lower bound.

    ``costs``: ``(..., K, G + 1)``, loop ``k``'s cost at ``i Delta`` for ``i = 0..G``,
    non-increasing in ``i`` (relative tolerance ``tol``, else ``ValueError``). Runs in
    ``O(K G^2)`` per cell. Returns :class:`Coupling`: the cells ``index`` minimizing
    ``sum_k costs[k, i_k]`` over ``sum_k i_k <= G``, its ``value`` and the lower bound from
    the shifted costs ``c_k(min(i + 1, G) Delta)``.
    """
    c = _check(costs, tol)
    _, choice = _min_plus(c)
    shifted = np.concatenate([c[..., 1:], c[..., -1:]], axis=-1)
    lower, _ = _min_plus(shifted)
    *batch, k, g1 = c.shape
    index = np.empty((*batch, k), dtype=np.int64)
    budget = np.full(tuple(batch), g1 - 1, dtype=np.int64)
    for kk in range(k - 1, -1, -1):
        i = np.take_along_axis(choice[..., kk, :], budget[..., None], axis=-1)[..., 0]
        index[..., kk] = i
        budget = budget - i
    total = np.take_along_axis(c, index[..., None], axis=-1)[..., 0].sum(axis=-1)
    return Coupling(index=index, value=total, lower_bound=lower[..., -1])
