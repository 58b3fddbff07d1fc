"""Plant models of the simulated loops: the paper's isotropic plant and test plants.

Each is a :class:`~sc3env.control.Plant` (``x' = A x + B u + v``, ``v ~ N(0, Sigma_v)``, stage
cost ``x^T Q x + u^T R u``); :func:`plant_from_loop` gives the plant behind a
:class:`~sc3env.config.LoopConfig`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sc3env.config import LoopConfig
from sc3env.control import Plant

__all__ = ["diagonal_plant", "isotropic_plant", "plant_from_loop", "random_plant", "scalar_plant"]


def isotropic_plant(
    n: int, log2_det_a: float, sigma2: float = 0.01, *, q: float = 1.0, r: float = 0.0
) -> Plant:
    """``A = 2^(log2_det_a / n) I``, ``B = I``, ``Q = q I``, ``R = r I``, ``Sigma_v = sigma2 I``.

    ``isotropic_plant(100, 50, 0.01)`` is the paper's plant (``Plant.paper()``).
    """
    _check_dim("n", n)
    eye = np.eye(n)
    return Plant(
        a=2.0 ** (float(log2_det_a) / n) * eye,
        b=eye,
        q=q * eye,
        r=r * eye,
        sigma_v=sigma2 * eye,
    )


def scalar_plant(a: float = 2.0, sigma2: float = 1.0, *, q: float = 1.0, r: float = 0.0) -> Plant:
    """``x' = a x + u + v``, ``v ~ N(0, sigma2)``: intrinsic rate ``log2|a|`` bits per cycle."""
    return Plant.scalar(a, b=1.0, q=q, r=r, sigma_v=sigma2)


def diagonal_plant(
    a_diag: np.ndarray | Sequence[float], sigma2: float = 0.01, *, q: float = 1.0, r: float = 0.0
) -> Plant:
    """``A = diag(a_diag)``, ``B = I``, ``Q = q I``, ``R = r I``, ``Sigma_v = sigma2 I``."""
    a = np.asarray(a_diag, dtype=float)
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a == 0):
        raise ValueError("a_diag must be a non-empty 1-D array of finite nonzero numbers")
    n = a.size
    eye = np.eye(n)
    return Plant(a=np.diag(a), b=eye, q=q * eye, r=r * eye, sigma_v=sigma2 * eye)


def random_plant(
    n: int,
    log2_det_a: float,
    rng: np.random.Generator | int | None = None,
    *,
    sigma2: float = 0.01,
    coupling: float = 0.5,
    q: float = 1.0,
    r: float = 0.0,
) -> Plant:
    """A random real ``A`` with ``log2|det A| = log2_det_a`` and every eigenvalue unstable.

    ``A = U T U^T`` with ``U`` Haar-orthogonal and ``T`` upper triangular: diagonal
    ``+-2^(a_k)`` with ``a = log2_det_a * Dirichlet(1, ..., 1)`` (so every ``|lambda| > 1`` and
    the data-rate theorem's intrinsic rate ``sum_k log2+|lambda_k|`` equals ``log2|det A|``),
    strictly upper part i.i.d. ``N(0, coupling^2)`` (a non-normal coupling). ``B = I``,
    ``Q = q I``, ``R = r I``, ``Sigma_v = sigma2 I``.
    """
    _check_dim("n", n)
    if not (math.isfinite(log2_det_a) and log2_det_a > 0):
        raise ValueError(f"log2_det_a must be a finite number > 0, got {log2_det_a!r}")
    if not (math.isfinite(coupling) and coupling >= 0):
        raise ValueError(f"coupling must be a finite number >= 0, got {coupling!r}")
    gen = np.random.default_rng(rng)
    logs = log2_det_a * gen.dirichlet(np.ones(n)) if n > 1 else np.array([log2_det_a])
    signs = gen.choice([-1.0, 1.0], size=n)
    t = np.diag(signs * np.exp2(logs)) + np.triu(coupling * gen.standard_normal((n, n)), 1)
    u, rr = np.linalg.qr(gen.standard_normal((n, n)))
    u = u * np.sign(np.diag(rr))
    eye = np.eye(n)
    return Plant(a=u @ t @ u.T, b=eye, q=q * eye, r=r * eye, sigma_v=sigma2 * eye)


def plant_from_loop(loop: LoopConfig | Plant) -> Plant:
    """The plant behind a :class:`~sc3env.config.LoopConfig`.

    Its attached plant if any; otherwise the isotropic plant with the loop's four control
    numbers: ``A = 2^(a/n) I``, ``B = Q = I``, ``R = 0``, ``Sigma_v = (lqr_floor / n) I``. That
    plant has ``lqr_scale = lqr_floor``, so a loop without a plant whose two constants differ
    is refused (attach one with ``LoopConfig.with_plant``).
    """
    if isinstance(loop, Plant):
        return loop
    if not isinstance(loop, LoopConfig):
        raise ValueError(f"plants must be Plant or LoopConfig objects, got {type(loop)!r}")
    if loop.plant is not None:
        return loop.plant
    if not math.isclose(loop.lqr_scale, loop.lqr_floor, rel_tol=1e-9) or loop.lqr_floor <= 0:
        raise ValueError(
            "loop.plant: a loop without a plant needs lqr_scale == lqr_floor > 0 to define the "
            f"isotropic plant (got {loop.lqr_scale!r}, {loop.lqr_floor!r}); attach one with "
            "LoopConfig.with_plant"
        )
    return isotropic_plant(loop.n_state, loop.log2_det_a, loop.lqr_floor / loop.n_state)


def _check_dim(name: str, n: object) -> None:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"{name} must be a positive integer, got {n!r}")
