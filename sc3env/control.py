"""The control side of an SC³ loop: Riccati pair, entropy power, the LQR cost bound.

Everything here follows the paper's Section II (eqs. (9)-(11)) with the typos fixed
(``docs/model.md``, "One loop"):

* Riccati pair (eq. (11), read as)  ``M = S B (R + B^T S B)^+ B^T S``,
  ``S = Q + A^T (S - M) A``.
* Entropy power of the process noise  ``N(v) = exp(2 h(v) / n) / (2 pi e)``; for Gaussian
  ``v ~ N(0, Sigma)`` this is ``det(Sigma)^(1/n)``.
* Cost bound (eq. (9))  ``l(D) = n N(v) |det M|^(1/n) / (2^(2 (D - log2|det A|) / n) - 1)
  + tr(Sigma S)``, finite only when ``D > log2|det A|`` (eq. (10)).

The bound's two constants are called ``lqr_scale = n N(v) |det M|^(1/n)`` and
``lqr_floor = tr(Sigma S)`` throughout the package.

The functions over rates are pure numpy and broadcast over arrays of loops.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg

__all__ = [
    "Plant",
    "dynamic_cost",
    "dynamic_entropy_step",
    "entropy_power",
    "excess_cost",
    "lqr_cost_bound",
    "riccati_pair",
    "stable_rate",
]

_LN2 = float(np.log(2.0))


def _as_matrix(name: str, x: np.ndarray | float, n: int | None = None) -> np.ndarray:
    a = np.atleast_2d(np.asarray(x, dtype=float))
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name} must have {n} rows to match A, got shape {a.shape}")
    return a


def _check_psd(name: str, x: np.ndarray, *, strict: bool) -> None:
    if x.shape[0] != x.shape[1]:
        raise ValueError(f"{name} must be square, got shape {x.shape}")
    if not np.allclose(x, x.T, rtol=1e-10, atol=1e-12 * max(1.0, float(np.abs(x).max()))):
        raise ValueError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(x)
    tol = 1e-12 * max(1.0, float(np.abs(eig).max()))
    if strict and eig.min() <= tol:
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue {eig.min():.3g})")
    if not strict and eig.min() < -tol:
        raise ValueError(
            f"{name} must be positive semidefinite (smallest eigenvalue {eig.min():.3g})"
        )


def riccati_pair(
    a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Solve the paper's Riccati pair (eq. (11), typo fixed) for ``(S, M)``.

    Solves ``S = Q + A^T (S - M) A`` with ``M = S B (R + B^T S B)^+ B^T S``: the discrete
    algebraic Riccati equation of LQR in control form, ``S`` the cost-to-go matrix and ``M``
    the part of it that control removes.

    * ``R`` positive definite: scipy's DARE solver (Schur method), with its residual checked.
    * ``R = 0`` (the paper's case) and ``B`` square and invertible: control cancels the state
      in one step, ``M = S`` and so ``S = Q``.
    * ``R`` singular otherwise: the DARE with a pseudo-inverse, by fixed-point iteration of
      the Riccati map from ``S = Q`` (monotone for a stabilizable pair).

    Raises ``ValueError`` when ``(A, B)`` is not stabilizable, in which case no finite
    cost-to-go exists.
    """
    a = _as_matrix("A", a)
    n = a.shape[0]
    if a.shape != (n, n):
        raise ValueError(f"A must be square, got shape {a.shape}")
    b = _as_matrix("B", b, n)
    m = b.shape[1]
    q = _as_matrix("Q", q, n)
    r = _as_matrix("R", r, m)
    if q.shape != (n, n):
        raise ValueError(f"Q must be {n}x{n}, got shape {q.shape}")
    if r.shape != (m, m):
        raise ValueError(f"R must be {m}x{m} to match B, got shape {r.shape}")
    _check_psd("Q", q, strict=False)
    _check_psd("R", r, strict=False)
    if not is_stabilizable(a, b):
        raise ValueError("(A, B) is not stabilizable: no finite LQR cost exists")

    r_pd = np.linalg.eigvalsh(r).min() > 1e-12 * max(1.0, float(np.abs(r).max()))
    if r_pd:
        s = scipy.linalg.solve_discrete_are(a, b, q, r)
    elif m == n and np.linalg.matrix_rank(b) == n:
        # R = 0 with B invertible: the controller can cancel A x exactly, M = S => S = Q.
        s = q.copy()
    else:
        s = q.copy()
        for _ in range(100_000):
            s_new = q + a.T @ (s - _m_of(s, b, r)) @ a
            if np.allclose(s_new, s, rtol=1e-13, atol=1e-13):
                s = s_new
                break
            s = s_new
        else:
            raise ValueError("Riccati iteration with singular R did not converge")
    s = 0.5 * (s + s.T)
    mm = _m_of(s, b, r)
    return s, 0.5 * (mm + mm.T)


def _m_of(s: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    return s @ b @ np.linalg.pinv(r + b.T @ s @ b) @ b.T @ s


def is_stabilizable(a: np.ndarray, b: np.ndarray) -> bool:
    """PBH test: ``rank [A - lambda I, B] = n`` for every eigenvalue with ``|lambda| >= 1``."""
    n = a.shape[0]
    for lam in np.linalg.eigvals(a):
        if abs(lam) >= 1.0 - 1e-12:
            mat = np.hstack([a - lam * np.eye(n), b])
            if np.linalg.matrix_rank(mat, tol=1e-9 * max(1.0, np.abs(mat).max())) < n:
                return False
    return True


def entropy_power(sigma_v: np.ndarray) -> float:
    """``N(v) = exp(2 h(v)/n) / (2 pi e) = det(Sigma)^(1/n)`` for Gaussian noise (eq. (9))."""
    sigma_v = np.atleast_2d(np.asarray(sigma_v, dtype=float))
    n = sigma_v.shape[0]
    sign, logdet = np.linalg.slogdet(sigma_v)
    if sign <= 0:
        raise ValueError("Sigma_v must be positive definite for a finite entropy power")
    return float(np.exp(logdet / n))


def excess_cost(
    task_bits: np.ndarray | float,
    n_state: np.ndarray | float,
    log2_det_a: np.ndarray | float,
    lqr_scale: np.ndarray | float,
) -> np.ndarray:
    """Cost above the full-information floor: ``lqr_scale / (2^(2 (D - a)/n) - 1)``.

    ``inf`` where ``D <= log2|det A|`` (eq. (10): no code-controller stabilizes the loop).
    Computed with ``expm1`` so that it stays accurate for ``D`` just above the edge and for
    large ``n``. Broadcasts over arrays of loops.
    """
    d = np.asarray(task_bits, dtype=float)
    margin = d - np.asarray(log2_det_a, dtype=float)
    z = (2.0 * _LN2 / np.asarray(n_state, dtype=float)) * margin
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        out = np.asarray(lqr_scale, dtype=float) / np.expm1(z)
    return np.where(margin > 0, out, np.inf)


def lqr_cost_bound(
    task_bits: np.ndarray | float,
    n_state: np.ndarray | float,
    log2_det_a: np.ndarray | float,
    lqr_scale: np.ndarray | float,
    lqr_floor: np.ndarray | float,
) -> np.ndarray:
    """The paper's bound (eq. (9)/(15)): ``excess_cost(D) + tr(Sigma S)``; ``inf`` if unstable."""
    return excess_cost(task_bits, n_state, log2_det_a, lqr_scale) + np.asarray(lqr_floor)


def stable_rate(task_bits: np.ndarray | float, log2_det_a: np.ndarray | float) -> np.ndarray:
    """Stability test of eq. (10): ``D > log2|det A|`` (strict)."""
    return np.asarray(task_bits) > np.asarray(log2_det_a)


def dynamic_entropy_step(
    entropy: np.ndarray,
    task_bits: np.ndarray,
    n_state: np.ndarray | float,
    log2_det_a: np.ndarray | float,
    noise_entropy_power: np.ndarray | float,
) -> np.ndarray:
    """One cycle of the entropy-power recursion (note section 4).

    ``N_{i+1} = |det A|^(2/n) 2^(-2 D_i / n) N_i + N(v)``. Its fixed point for constant ``D``
    is ``N(v) / (1 - 2^(-2 (D - a)/n))``, which reproduces the paper's bound (see
    :func:`dynamic_cost`).
    """
    n = np.asarray(n_state, dtype=float)
    growth = np.exp2((2.0 / n) * (np.asarray(log2_det_a) - np.asarray(task_bits)))
    return growth * np.asarray(entropy) + np.asarray(noise_entropy_power)


def dynamic_cost(
    entropy_next: np.ndarray,
    n_state: np.ndarray | float,
    det_m_root: np.ndarray | float,
    noise_entropy_power: np.ndarray | float,
    lqr_floor: np.ndarray | float,
) -> np.ndarray:
    """Per-cycle cost of the dynamic model: ``n |det M|^(1/n) (N_{i+1} - N(v)) + tr(Sigma S)``.

    At the fixed point ``N* = N(v) / (1 - 2^(-2 (D - a)/n))`` this equals
    ``n N(v) |det M|^(1/n) / (2^(2 (D - a)/n) - 1) + tr(Sigma S)``, the paper's eq. (9).
    """
    return np.asarray(n_state) * np.asarray(det_m_root) * (
        np.asarray(entropy_next) - np.asarray(noise_entropy_power)
    ) + np.asarray(lqr_floor)


@dataclass(frozen=True, eq=False)
class Plant:
    """A linear plant ``x_{i+1} = A x_i + B u_i + v_i`` with LQR weights (paper eq. (1)-(2)).

    Arguments:
        a: ``n x n`` state matrix ``A``.
        b: ``n x m`` input matrix ``B``.
        q: ``n x n`` state weight ``Q`` (PSD).
        r: ``m x m`` input weight ``R`` (PSD; ``0`` allowed, as in the paper).
        sigma_v: ``n x n`` process-noise covariance (positive definite).

    Derived (cached) quantities: ``s``, ``m`` (the Riccati pair), ``log2_det_a`` (the intrinsic
    entropy rate), ``noise_entropy_power`` (``N(v)``), ``det_m_root`` (``|det M|^(1/n)``),
    ``lqr_scale`` and ``lqr_floor`` (the bound's two constants).
    """

    a: np.ndarray
    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    sigma_v: np.ndarray

    def __post_init__(self) -> None:
        a = _as_matrix("A", self.a)
        n = a.shape[0]
        if a.shape != (n, n):
            raise ValueError(f"A must be square, got shape {a.shape}")
        b = _as_matrix("B", self.b, n)
        q = _as_matrix("Q", self.q, n)
        r = _as_matrix("R", self.r, b.shape[1])
        sigma = _as_matrix("Sigma_v", self.sigma_v, n)
        if q.shape != (n, n):
            raise ValueError(f"Q must be {n}x{n}, got shape {q.shape}")
        if r.shape != (b.shape[1], b.shape[1]):
            raise ValueError(f"R must be {b.shape[1]}x{b.shape[1]} to match B, got {r.shape}")
        if sigma.shape != (n, n):
            raise ValueError(f"Sigma_v must be {n}x{n}, got shape {sigma.shape}")
        _check_psd("Q", q, strict=False)
        _check_psd("R", r, strict=False)
        _check_psd("Sigma_v", sigma, strict=True)
        if abs(np.linalg.slogdet(a)[0]) == 0:
            raise ValueError("A must be nonsingular (log2|det A| is the intrinsic entropy rate)")
        for name, val in (("a", a), ("b", b), ("q", q), ("r", r), ("sigma_v", sigma)):
            val.setflags(write=False)
            object.__setattr__(self, name, val)

    @classmethod
    def paper(cls, n: int = 100) -> Plant:
        """The paper's Section IV plant: ``A = 2^(1/2) I`` (so ``log2|det A| = n/2 = 50``),
        ``B = I`` (assumed: the paper gives ``m = n`` only), ``Q = I``, ``R = 0``,
        ``Sigma_v = 0.01 I``. Gives ``S = M = I``, ``lqr_scale = 1``, ``lqr_floor = 1``."""
        eye = np.eye(n)
        return cls(a=np.sqrt(2.0) * eye, b=eye, q=eye, r=np.zeros((n, n)), sigma_v=0.01 * eye)

    @classmethod
    def scalar(
        cls, a: float, b: float = 1.0, q: float = 1.0, r: float = 0.0, sigma_v: float = 1.0
    ) -> Plant:
        """A scalar plant ``x' = a x + b u + v``."""
        return cls(a=[[a]], b=[[b]], q=[[q]], r=[[r]], sigma_v=[[sigma_v]])

    @property
    def n_state(self) -> int:
        return int(self.a.shape[0])

    @property
    def n_input(self) -> int:
        return int(self.b.shape[1])

    @cached_property
    def _riccati(self) -> tuple[np.ndarray, np.ndarray]:
        return riccati_pair(self.a, self.b, self.q, self.r)

    @property
    def s(self) -> np.ndarray:
        return self._riccati[0]

    @property
    def m(self) -> np.ndarray:
        return self._riccati[1]

    @cached_property
    def log2_det_a(self) -> float:
        return float(np.linalg.slogdet(self.a)[1] / _LN2)

    @cached_property
    def noise_entropy_power(self) -> float:
        return entropy_power(self.sigma_v)

    @cached_property
    def det_m_root(self) -> float:
        sign, logdet = np.linalg.slogdet(self.m)
        # A singular M (control cannot reach every direction) makes the bound's first term 0.
        return 0.0 if sign == 0 else float(np.exp(logdet / self.n_state))

    @property
    def lqr_scale(self) -> float:
        return self.n_state * self.noise_entropy_power * self.det_m_root

    @cached_property
    def lqr_floor(self) -> float:
        return float(np.trace(self.sigma_v @ self.s))
