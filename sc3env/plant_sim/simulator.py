"""The closed-loop simulation: :class:`SimulatedCost` runs quantized control loops cycle by cycle.

Each loop is ``x_{i+1} = A x_i + B u_i + v_i`` with ``v_i ~ N(0, Sigma_v)``; each cycle ``i``
the sensor may send at most ``D_i`` bits (the cycle's task bits) to the actuator, through one
of the codes of :mod:`sc3env.plant_sim.codes`.

The code-controller (the same for every code)
----------------------------------------------
* **Prediction.** Encoder and decoder share the decoder's prediction
  ``xp_i = A xh_{i-1} + B u_{i-1}`` and a *model* covariance ``P_i`` of the prediction error
  ``z_i = x_i - xp_i`` (the encoder can run the decoder). Whatever the control law,
  ``z_{i+1} = A (x_i - xh_i) + v_i``, so ``P_{i+1} = A E_i A^T + Sigma_v`` with ``E_i`` the
  model covariance of the decoder's error after cycle ``i`` (the "innovation" recursion).
* **Transform.** The error is weighted by ``W = A^T M A`` (plus ``1e-9 tr(W)/n I`` to keep it
  invertible), the exact per-cycle weight of the decoder's error in the LQR separation
  identity ``J = tr(Sigma S) + lim avg E[e_i^T A^T M A e_i]``. With ``W = G^T G`` the encoder
  codes ``y = V^T G z``, where ``V`` holds the eigenvectors of ``G P G^T`` (eigenvalues
  ``lam_j``): independent-looking components of known variance, and an unweighted MSE.
  For diagonal plants (``A, B, Q, R, Sigma_v`` all diagonal) this is the identity basis and
  the simulator takes a fast elementwise path.
* **Bit allocation.** Reverse water-filling over the components on the code's operational
  rate-distortion curve (below): minimize ``sum_j lam_j d(t_j)`` subject to
  ``sum_j r(t_j) <= budget``, with ``t_j = Delta_j / sqrt(lam_j)`` the normalized step. On the
  lower convex hull of the curve, a Lagrange multiplier ``mu`` picks for each component the
  hull vertex where the slope ``-dd/dr`` falls below ``mu / lam_j`` (at high rate: equal
  steps ``Delta_j``, the classical water level; components with ``lam_j`` below the level get
  no bits). ``mu`` is found by bisection and the rate left over is spent greedily, one hull
  step at a time, on the components with the best distortion drop per bit. For ``A = a I``
  every component gets the same step.
* **Decoder and controller.** ``xh_i = xp_i + G^{-1} V yh``; certainty-equivalent LQR
  ``u_i = -L xh_i`` with ``L = (R + B^T S B)^+ B^T S A`` from the Riccati pair of
  :func:`sc3env.control.riccati_pair` (for ``R = 0`` and ``B`` invertible, the deadbeat
  ``u = -B^{-1} A xh``).
* **Cost.** The cycle's empirical cost is ``c_i = u_i^T R u_i + x_{i+1}^T Q x_{i+1}``: the
  stage cost that cycle ``i``'s message influences. Summed over cycles it differs from the
  paper's ``sum_i x_i^T Q x_i + u_i^T R u_i`` only by the first and last terms, so the
  long-run averages agree; and ``c_i`` depends on ``D_i`` the way the dynamic model of
  :func:`sc3env.control.dynamic_cost` does (through ``N_{i+1}``).

Vectorization: loops of equal state dimension are stacked; a step is a few dozen numpy
calls over arrays ``(batch..., loops, n)`` (plus one batched ``eigh`` for non-diagonal
plants), with no Python loop over loops or replicas. A loop whose state (or model covariance)
exceeds ``diverge_limit * tr(Sigma_v)`` in squared norm (trace) is declared diverged: frozen,
its cost reported as ``inf`` (no floating-point warnings on the way).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sc3env.config import LoopConfig
from sc3env.control import Plant, lqr_cost_bound
from sc3env.plant_sim.codes import (
    AUTO_ENTROPY_MIN_DIM,
    AUTO_MIN_RATES,
    auto_min_rate,
    encode_entropy,
    encode_fixed,
    resolve_code,
)
from sc3env.plant_sim.plants import plant_from_loop
from sc3env.plant_sim.quantizers import MAX_BITS_PER_DIM, entropy_curve, fixed_table, midrise_table

__all__ = ["SimulatedCost"]


def _is_diag(m: np.ndarray) -> bool:
    return m.shape[0] == m.shape[1] and not np.any(m - np.diag(np.diag(m)))


@dataclass(frozen=True, eq=False)
class _Group:
    """Loops of one state dimension (and one structure), stacked along axis 0."""

    index: np.ndarray  # positions of these loops among all loops
    n: int
    diag: bool
    a: np.ndarray  # diag: (k, n); general: (k, n, n)
    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    gain: np.ndarray  # L in u = -L xh
    sigma_v: np.ndarray  # diag: (k, n) variances; general: (k, n, n)
    noise_factor: np.ndarray  # diag: std devs; general: Cholesky factors
    g: np.ndarray  # weighting: diag (k, n) sqrt(w); general (k, n, n) G with W = G^T G
    g_inv: np.ndarray
    w: np.ndarray  # exact error weight A^T M A: diag (k, n); general (k, n, n)
    lam_floor: np.ndarray  # (k,) smallest eigenvalue of G Sigma_v G^T (general path)
    log2_det_a: np.ndarray  # (k,)


def _control_gain(p: Plant) -> np.ndarray:
    if np.allclose(p.r, 0.0) and p.n_input == p.n_state and np.linalg.matrix_rank(p.b) == p.n_state:
        return np.linalg.solve(p.b, p.a)  # deadbeat
    return np.linalg.pinv(p.r + p.b.T @ p.s @ p.b) @ p.b.T @ p.s @ p.a


def _error_weight(p: Plant) -> np.ndarray:
    w = p.a.T @ p.m @ p.a
    return 0.5 * (w + w.T)


def _weight(p: Plant) -> np.ndarray:
    w = _error_weight(p)
    scale = max(float(np.trace(w)) / p.n_state, 1e-300)
    return w + 1e-9 * scale * np.eye(p.n_state)


def _make_group(index: list[int], plants: list[Plant], diag: bool) -> _Group:
    n = plants[0].n_state
    gains = [_control_gain(p) for p in plants]
    weights = [_weight(p) for p in plants]
    if diag:
        a = np.stack([np.diag(p.a) for p in plants])
        w = np.stack([np.diag(x) for x in weights])
        sv = np.stack([np.diag(p.sigma_v) for p in plants])
        return _Group(
            index=np.asarray(index),
            n=n,
            diag=True,
            a=a,
            b=np.stack([np.diag(p.b) for p in plants]),
            q=np.stack([np.diag(p.q) for p in plants]),
            r=np.stack([np.diag(p.r) for p in plants]),
            gain=np.stack([np.diag(x) for x in gains]),
            sigma_v=sv,
            noise_factor=np.sqrt(sv),
            g=np.sqrt(w),
            g_inv=1.0 / np.sqrt(w),
            w=np.stack([np.diag(_error_weight(p)) for p in plants]),
            lam_floor=np.zeros(len(plants)),
            log2_det_a=np.array([p.log2_det_a for p in plants]),
        )
    gs, gis = [], []
    for w in weights:
        om, uw = np.linalg.eigh(w)
        om = np.maximum(om, 1e-300)
        gs.append(np.sqrt(om)[:, None] * uw.T)
        gis.append(uw / np.sqrt(om)[None, :])
    return _Group(
        index=np.asarray(index),
        n=n,
        diag=False,
        a=np.stack([p.a for p in plants]),
        b=np.stack([p.b for p in plants]),
        q=np.stack([p.q for p in plants]),
        r=np.stack([p.r for p in plants]),
        gain=np.stack(gains),
        sigma_v=np.stack([p.sigma_v for p in plants]),
        noise_factor=np.stack([np.linalg.cholesky(p.sigma_v) for p in plants]),
        g=np.stack(gs),
        g_inv=np.stack(gis),
        w=np.stack([_error_weight(p) for p in plants]),
        lam_floor=np.array(
            [np.linalg.eigvalsh(g @ p.sigma_v @ g.T).min() for g, p in zip(gs, plants, strict=True)]
        ),
        log2_det_a=np.array([p.log2_det_a for p in plants]),
    )


class SimulatedCost:
    """Real quantized control loops: the ``simulated`` cost mode (see the module docstring).

    Arguments:
        plants: one :class:`~sc3env.control.Plant` / :class:`~sc3env.config.LoopConfig`, or a
            sequence of them (``K`` loops; different state dimensions allowed).
        rng: seed or ``numpy.random.Generator``; fixes process noise, dither and initial
            states.
        batch_shape: leading shape of independent replicas (e.g. ``(n_envs,)`` or
            ``(n_rates, n_mc)``); every replica of every loop is an independent loop.
        code: ``"auto"`` (default: ``"ecsq"`` for ``n >= 32``, ``"fixed"`` below), ``"ecsq"``,
            ``"ecdq"`` or ``"fixed"`` (see :mod:`sc3env.plant_sim.codes`); resolved per state
            dimension in :attr:`codes`.
        margin_sd: entropy codes aim ``margin_sd`` standard deviations of the code length
            below the budget (fewer overflows; the bits left refine cells); ``None``: 1 for
            ``n >= 32``, 2 below (where an overflow costs relatively more); ignored for
            ``"fixed"``.
        escape_prob: probability of the two overflow modes in the mode code (``None``:
            ``2^-6`` for ``n >= 16``, ``2^-3`` below, where overflows are more frequent).
        min_rate: lowest rate (bits) at which an entropy code codes a component, or
            ``"auto"`` (:func:`auto_min_rate`, by the budget's margin over the intrinsic rate).
        diverge_limit: a loop with ``|x|^2`` (or the trace of its model covariance) above
            ``diverge_limit * tr(Sigma_v)`` is frozen and reports ``inf`` cost from then on
            (until :meth:`reset`).

    Example (the env's third cost mode)::

        sim = SimulatedCost(env.unwrapped.loops, rng)   # LoopConfig or Plant objects
        sim.reset(seed)
        cost = sim.step(info["task_bits"])             # per-loop cost of this cycle
        excess = sim.excess                             # cost - tr(Sigma_v S)

    Shapes: :meth:`step` takes task bits broadcastable to :attr:`shape` (``batch_shape + (K,)``,
    or ``batch_shape`` when a single plant was given) and returns the per-loop cost of the
    cycle, ``u_i^T R u_i + x_{i+1}^T Q x_{i+1}``. After a step, :attr:`cost`, :attr:`excess`
    (``cost - tr(Sigma_v S)``), :attr:`bits_used` (never above the task bits) and
    :attr:`diverged` hold that cycle's values.
    """

    def __init__(
        self,
        plants: Plant | LoopConfig | Sequence[Plant | LoopConfig],
        rng: np.random.Generator | int | None = None,
        *,
        batch_shape: tuple[int, ...] | int = (),
        code: str = "auto",
        margin_sd: float | None = None,
        escape_prob: float | None = None,
        min_rate: float | str = "auto",
        diverge_limit: float = 1e60,
    ) -> None:
        self._single = isinstance(plants, Plant | LoopConfig)
        seq = [plants] if self._single else list(plants)  # type: ignore[list-item]
        if not seq:
            raise ValueError("plants must contain at least one plant")
        self.plants: tuple[Plant, ...] = tuple(plant_from_loop(p) for p in seq)
        resolve_code(code, 1)  # validates
        if margin_sd is not None and not (math.isfinite(margin_sd) and margin_sd >= 0):
            raise ValueError(f"margin_sd must be None or a finite number >= 0, got {margin_sd!r}")
        if escape_prob is not None and not (0.0 < escape_prob < 1.0):
            raise ValueError(f"escape_prob must be None or in (0, 1), got {escape_prob!r}")
        if not (diverge_limit > 1.0):
            raise ValueError(f"diverge_limit must be > 1, got {diverge_limit!r}")
        bs = (batch_shape,) if isinstance(batch_shape, int | np.integer) else tuple(batch_shape)
        if any(isinstance(s, bool) or int(s) != s or s < 1 for s in bs):
            raise ValueError(f"batch_shape must hold positive integers, got {batch_shape!r}")
        self.batch_shape: tuple[int, ...] = tuple(int(s) for s in bs)
        self.code = code
        self.margin_sd = None if margin_sd is None else float(margin_sd)
        self.escape_prob = None if escape_prob is None else float(escape_prob)
        if min_rate != "auto" and not (
            isinstance(min_rate, int | float) and 0.0 <= min_rate <= MAX_BITS_PER_DIM / 2
        ):
            raise ValueError(f"min_rate must be 'auto' or in [0, 20] bits, got {min_rate!r}")
        self.min_rate: float | str = min_rate if min_rate == "auto" else float(min_rate)
        self.diverge_limit = float(diverge_limit)
        self.n_loops = len(self.plants)
        self.floor = np.array([p.lqr_floor for p in self.plants])
        """``tr(Sigma_v S)`` per loop: the full-information cost."""
        self.n_state = np.array([p.n_state for p in self.plants])
        self.log2_det_a = np.array([p.log2_det_a for p in self.plants])
        self.lqr_scale = np.array([p.lqr_scale for p in self.plants])
        keys: dict[tuple[int, bool], list[int]] = {}
        for i, p in enumerate(self.plants):
            diag = all(_is_diag(m) for m in (p.a, p.b, p.q, p.r, p.sigma_v))
            keys.setdefault((p.n_state, diag), []).append(i)
        self._groups = [
            _make_group(idx, [self.plants[i] for i in idx], diag) for (_, diag), idx in keys.items()
        ]
        self._m = int(np.prod(self.batch_shape, dtype=int))
        self.codes = tuple(resolve_code(code, g.n) for g in self._groups)
        """The code each group of loops runs (``"auto"`` resolved by state dimension)."""
        fixed_table()  # build the tables up front (cached per process)
        for c in set(self.codes) - {"fixed"}:
            for level in AUTO_MIN_RATES if min_rate == "auto" else (self.min_rate,):
                entropy_curve(c, float(level))
            midrise_table()
        self.reset(rng)

    # -- public API -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of task bits and costs: ``batch_shape + (K,)`` (``batch_shape`` if single)."""
        return self.batch_shape if self._single else (*self.batch_shape, self.n_loops)

    def reset(
        self,
        rng: np.random.Generator | int | Sequence[np.random.Generator] | None = None,
        *,
        initial_scale: float = 1.0,
    ) -> None:
        """Start every loop afresh: ``x_0 ~ N(0, s^2 Sigma_v)``, ``xp_0 = 0``,
        ``P_0 = s^2 Sigma_v`` with ``s = initial_scale`` (a large ``s`` starts far from the
        stationary regime, where the growth or decay of the state measures stability).

        ``rng`` (a seed or a Generator) reseeds; ``None`` keeps drawing from the current one;
        a sequence of one Generator per replica (``prod(batch_shape)`` of them, row-major)
        makes replica ``r`` draw only from ``rng[r]`` (so a batch of envs reproduces the
        single envs; the draws then loop over the replicas' generators).
        """
        if not (math.isfinite(initial_scale) and initial_scale > 0):
            raise ValueError(f"initial_scale must be a finite number > 0, got {initial_scale!r}")
        if isinstance(rng, Sequence) and not isinstance(rng, str):
            gens = list(rng)
            if len(gens) != self._m or not all(isinstance(r, np.random.Generator) for r in gens):
                raise ValueError(
                    f"rng: a sequence must hold one numpy Generator per replica ({self._m})"
                )
            self._gens: list[np.random.Generator] | None = gens
            self.rng = gens[0]
        elif rng is not None or not hasattr(self, "rng"):
            self._gens = None
            self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._x, self._xp, self._p = [], [], []
        m, s2 = self._m, float(initial_scale) ** 2
        for g in self._groups:
            k = g.index.size
            e = self._normal((k, g.n))
            if g.diag:
                self._x.append(initial_scale * g.noise_factor * e)
                self._p.append(np.broadcast_to(s2 * g.sigma_v, (m, k, g.n)).copy())
            else:
                self._x.append(initial_scale * np.einsum("kij,mkj->mki", g.noise_factor, e))
                self._p.append(np.broadcast_to(s2 * g.sigma_v, (m, k, g.n, g.n)).copy())
            self._xp.append(np.zeros((m, k, g.n)))
        flat = (m, self.n_loops)
        self._cost = np.full(flat, np.nan)
        self._err = np.full(flat, np.nan)
        self._bits = np.zeros(flat)
        self._diverged = np.zeros(flat, dtype=bool)
        self.cycle = 0

    def step(self, task_bits: np.ndarray | float) -> np.ndarray:
        """Run one cycle with ``task_bits`` bits allowed per loop; return the per-loop cost."""
        d = np.asarray(task_bits, dtype=float)
        try:
            d = np.broadcast_to(d, self.shape)
        except ValueError:
            raise ValueError(
                f"task_bits must broadcast to shape {self.shape}, got {np.shape(task_bits)}"
            ) from None
        if not np.all(np.isfinite(d)) or np.any(d < 0):
            raise ValueError("task_bits must be finite and >= 0")
        d = d.reshape(self._m, self.n_loops)
        for gi, g in enumerate(self._groups):
            self._step_group(gi, g, d[:, g.index])
        if np.any(self._bits > d + 1e-9):  # the codes guarantee this; never silently break it
            raise RuntimeError("internal error: a code used more bits than the budget")
        self.cycle += 1
        return self.cost

    def bound(self, task_bits: np.ndarray | float) -> np.ndarray:
        """The paper's lower bound ``l(D)`` (eq. (9)) for these loops, shaped like a cost."""
        d = np.broadcast_to(np.asarray(task_bits, dtype=float), self.shape)
        if self._single:
            p = self.plants[0]
            return lqr_cost_bound(d, p.n_state, p.log2_det_a, p.lqr_scale, p.lqr_floor)
        return lqr_cost_bound(d, self.n_state, self.log2_det_a, self.lqr_scale, self.floor)

    @property
    def cost(self) -> np.ndarray:
        """Last cycle's empirical cost ``u^T R u + x'^T Q x'`` (``inf`` once diverged)."""
        return self._shaped(self._cost)

    @property
    def excess(self) -> np.ndarray:
        """Last cycle's cost above the full-information floor ``tr(Sigma_v S)``."""
        return self._shaped(self._cost - self.floor)

    @property
    def error_cost(self) -> np.ndarray:
        """Last cycle's ``e_i^T A^T M A e_i``, ``e_i = x_i - xh_i`` the decoder's error.

        By the LQR separation identity (completing the square with the Riccati ``S``) the
        long-run mean of :attr:`cost` is ``tr(Sigma_v S) +`` the long-run mean of this, and this
        is free of the process-noise term, so it estimates the long-run excess with a far
        smaller variance (a control variate); it is the quantity the bound's first term bounds.
        """
        return self._shaped(self._err)

    @property
    def bits_used(self) -> np.ndarray:
        """Bits the encoder actually sent in the last cycle (``<= task_bits``)."""
        return self._shaped(self._bits)

    @property
    def diverged(self) -> np.ndarray:
        """Loops whose state passed ``diverge_limit`` (frozen, cost ``inf``)."""
        return self._shaped(self._diverged)

    def state_norm2(self) -> np.ndarray:
        """``|x_i|^2`` per loop (the current state)."""
        out = np.empty((self._m, self.n_loops))
        for g, x in zip(self._groups, self._x, strict=True):
            out[:, g.index] = np.sum(x * x, axis=-1)
        return self._shaped(out)

    def prior_trace(self) -> np.ndarray:
        """``tr(P_i)`` per loop: the trace of the decoder's model covariance of the prediction
        error for the coming cycle (``tr(Sigma_v)`` when the last message was exact)."""
        out = np.empty((self._m, self.n_loops))
        for g, p in zip(self._groups, self._p, strict=True):
            out[:, g.index] = np.sum(p, axis=-1) if g.diag else np.trace(p, axis1=-2, axis2=-1)
        return self._shaped(out)

    # -- internals ------------------------------------------------------------------------
    def _normal(self, tail: tuple[int, ...]) -> np.ndarray:
        """Standard normals ``(m, *tail)``, replica by replica if each has its generator."""
        if self._gens is None:
            return self.rng.standard_normal((self._m, *tail))
        return np.stack([g.standard_normal(tail) for g in self._gens])

    def _uniform(self, k: int, n: int) -> np.ndarray:
        """Uniforms on [0, 1) for ``(m * k, n)`` encoder rows (replica-major)."""
        if self._gens is None:
            return self.rng.random((self._m * k, n))
        return np.concatenate([g.random((k, n)) for g in self._gens])

    def _shaped(self, a: np.ndarray) -> np.ndarray:
        return a.reshape(self.shape).copy()

    def _encode(
        self, gi: int, g: _Group, y: np.ndarray, lam: np.ndarray, budget: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        code = self.codes[gi]
        shp = y.shape
        y2, lam2, b2 = y.reshape(-1, shp[-1]), lam.reshape(-1, shp[-1]), budget.reshape(-1)
        if self.min_rate == "auto":
            min_rate = auto_min_rate(budget, g.n, g.log2_det_a).reshape(-1)
        else:
            min_rate = np.full(b2.shape, self.min_rate)
        if code == "fixed":
            yq, post, bits = encode_fixed(y2, lam2, b2)
        else:
            yq, post, bits = encode_entropy(
                y2,
                lam2,
                b2,
                self._uniform(shp[-2], shp[-1]) if code == "ecdq" else None,
                dither=code == "ecdq",
                margin_sd=self.margin_sd
                if self.margin_sd is not None
                else (1.0 if g.n >= AUTO_ENTROPY_MIN_DIM else 2.0),
                escape_prob=self.escape_prob
                if self.escape_prob is not None
                else (2.0**-6 if g.n >= 16 else 2.0**-3),
                min_rate=min_rate,
            )
        return yq.reshape(shp), post.reshape(shp), bits.reshape(shp[:-1])

    def _step_group(self, gi: int, g: _Group, budget: np.ndarray) -> None:
        x, xp, p = self._x[gi], self._xp[gi], self._p[gi]
        noise = self._normal(x.shape[1:])
        z = x - xp
        if g.diag:
            lam = g.g**2 * p
            yq, post, bits = self._encode(gi, g, g.g * z, lam, budget)
            xh = xp + yq * g.g_inv
            u = -g.gain * xh
            xn = g.a * x + g.b * u + g.noise_factor * noise
            cost = np.sum(g.q * xn**2 + g.r * u**2, axis=-1)
            err_cost = np.sum(g.w * (x - xh) ** 2, axis=-1)
            xp_n = g.a * xh + g.b * u
            p_n = g.a**2 * post * g.g_inv**2 + g.sigma_v
        else:
            c = g.g @ p @ g.g.swapaxes(-1, -2)
            lam, vecs = np.linalg.eigh(0.5 * (c + c.swapaxes(-1, -2)))
            lam = np.maximum(lam, g.lam_floor[:, None])  # G P G^T >= G Sigma G^T
            y = np.einsum("mkji,mkj->mki", vecs, np.einsum("kij,mkj->mki", g.g, z))
            yq, post, bits = self._encode(gi, g, y, lam, budget)
            h = g.g_inv @ vecs  # (m, k, n, n): decoded components back to state coordinates
            xh = xp + np.einsum("mkij,mkj->mki", h, yq)
            u = -np.einsum("kij,mkj->mki", g.gain, xh)
            xn = (
                np.einsum("kij,mkj->mki", g.a, x)
                + np.einsum("kij,mkj->mki", g.b, u)
                + np.einsum("kij,mkj->mki", g.noise_factor, noise)
            )
            cost = np.einsum("mki,kij,mkj->mk", xn, g.q, xn) + np.einsum(
                "mki,kij,mkj->mk", u, g.r, u
            )
            err_cost = np.einsum("mki,kij,mkj->mk", x - xh, g.w, x - xh)
            xp_n = np.einsum("kij,mkj->mki", g.a, xh) + np.einsum("kij,mkj->mki", g.b, u)
            e = (h * post[..., None, :]) @ h.swapaxes(-1, -2)
            p_n = g.a @ e @ g.a.swapaxes(-1, -2) + g.sigma_v
            p_n = 0.5 * (p_n + p_n.swapaxes(-1, -2))
        tr_sigma = np.sum(g.sigma_v, axis=-1) if g.diag else np.trace(g.sigma_v, axis1=-2, axis2=-1)
        tr_p = np.sum(p_n, axis=-1) if g.diag else np.trace(p_n, axis1=-2, axis2=-1)
        limit = self.diverge_limit * tr_sigma
        big = ~((np.sum(xn * xn, axis=-1) <= limit) & (tr_p <= limit))
        dead = self._diverged[:, g.index] | big
        keep = dead[..., None]
        self._x[gi] = np.where(keep, x, xn)
        self._xp[gi] = np.where(keep, xp, xp_n)
        self._p[gi] = np.where(keep if g.diag else keep[..., None], p, p_n)
        self._diverged[:, g.index] = dead
        self._cost[:, g.index] = np.where(dead, np.inf, cost)
        self._err[:, g.index] = np.where(dead, np.inf, err_cost)
        self._bits[:, g.index] = bits
