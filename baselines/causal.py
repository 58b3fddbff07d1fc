"""Causal schedulers under imperfect CSI (``privileged = False``; ``docs/csi.md``).

One concept (hence its size): the causal schedulers and the conditional law they share.

They read only the observation (its gains, CSI age, history and, in dynamic mode, the
entropy feature), their own history of observations and the scenario's static configuration.
What a deployed scheduler would have to learn, each link's large-scale gain ``L`` and the
fading coefficient ``a``, is estimated online from the observed history
(``statistics="estimated"``, the default) or granted as known statistics
(``statistics="known"``: ``env.unwrapped.csi_statistics()``, the large-scale gain of the
shown cycle and the fading coefficient, never a realized small-scale gain).

* :class:`CertaintyEquivalent`: the exact joint optimum on the latest observed gains.
* :class:`Predictive`: the exact joint optimum on the MMSE prediction of this cycle's gains.
  Rayleigh AR(1) with an MMSE estimate of normalized error ``e`` seen ``d`` cycles ago:
  ``E[g | y] = a^(2d) y + L (1 - a^(2d) (1 - e))`` (``e = 0``: the plain AR(1) predictor); Rician
  links and dB noise: the linear MMSE predictor from the exact second moments. With
  ``channel_model="tdl"`` (Sionna's TDL, Jakes fading) ``a^d`` is ``J0(2 pi f_D d T)``.
* :class:`Stochastic`: the Bayes-optimal one-step allocation, minimizing the expected summed
  capped cost under the conditional law of this cycle's gains (Rayleigh:
  ``|h_t|^2 | y ~ (s/2) ncx2(2, 2 m / s)``, ``m = a^(2d) y / L``, ``s = 1 - a^(2d) (1 - e)``;
  otherwise that family moment-matched to the linear predictor). Each loop's expected cost
  is a curve in its bandwidth (the UL/DL split chosen per point by golden section), the
  penalty part integrated exactly at the thresholds and the rest by tanh-sinh quadrature on
  the CDF scale; the curves are coupled exactly on a grid (:func:`baselines.coupling.dp_couple`),
  then polished on a finer local grid.

In dynamic mode every scheme is myopic (the next cycle's excess of the entropy recursion).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from scipy import special

from baselines.coupling import dp_couple
from baselines.p3 import solve_p3
from baselines.schemes import (
    SCHEMES,
    CellState,
    JointOptimal,
    _cores,
    allocation_action,
    cell_resources,
)
from sc3env.channel import ChannelParams
from sc3env.config import loop_array
from sc3env.link import rate_bps, snr_coefficient_hz
from sc3env.observation import GAIN_SPAN_DB, decode_csi_age

__all__ = [
    "CausalScheme",
    "CertaintyEquivalent",
    "ConditionalLaw",
    "Predictive",
    "Stochastic",
    "expected_loop_cost",
]

_LN2 = math.log(2.0)
_LN10_10 = math.log(10.0) / 10.0
STATISTICS = ("estimated", "known")
_PRIOR_WEIGHT = 2.0
"""Pseudo-observations of the priors of the online estimates (nominal path gain, ``a^2 =
1/2``): they matter only over an episode's first cycles."""


class ConditionalLaw:
    """Law of a link's power gain ``g = L p`` given its observation, ``p ~ (s/2) ncx2(2,
    2 m / s)`` (mean ``m + s``), arrays of one shape; ``s`` is floored at ``1e-6 (m + s)``
    (a nearly known gain)."""

    def __init__(self, large: np.ndarray, m: np.ndarray, s: np.ndarray) -> None:
        self.large = np.asarray(large, dtype=float)
        self.s = np.maximum(np.asarray(s, dtype=float), 1e-6 * (np.asarray(m) + s))
        self.m = np.maximum(np.asarray(m, dtype=float), 0.0)

    @property
    def mean(self) -> np.ndarray:
        return self.large * (self.m + self.s)

    def cdf(self, g: np.ndarray) -> np.ndarray:
        """``P(gain <= g)``, broadcasting the law's arrays over ``g``'s leading dims."""
        x = 2.0 * np.asarray(g) / (self.large * self.s)
        return special.chndtr(np.maximum(x, 0.0), 2.0, 2.0 * self.m / self.s)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws, ``(n,) + shape``."""
        w = rng.standard_normal((n, *self.m.shape, 2)) * np.sqrt(0.5 * self.s)[..., None]
        p = (np.sqrt(self.m) + w[..., 0]) ** 2 + w[..., 1] ** 2
        return self.large * p


class _Table:
    """Monotone CDF tables of a batch of laws (flattened), for fast CDF and quantiles."""

    def __init__(self, law: ConditionalLaw, points: int) -> None:
        m, s = law.m.ravel(), law.s.ravel()
        # Normalized power p from where F ~ 1e-9 (density e^(-m/s)/s near 0) to F ~ 1 - 1e-12.
        lo = 1e-9 * s * np.exp(np.minimum(m / s, 50.0))
        lo = np.minimum(lo, 1e-3 * (m + s))
        hi = (np.sqrt(m) + np.sqrt(28.0 * s)) ** 2
        t = np.linspace(0.0, 1.0, points)
        self.logp = np.log(lo)[:, None] + t[None, :] * np.log(hi / lo)[:, None]
        f = special.chndtr(2.0 * np.exp(self.logp) / s[:, None], 2.0, (2.0 * m / s)[:, None])
        f[:, 0] = 0.0
        f[:, -1] = 1.0
        # Strictly increasing for the inverse (the CDF is flat only at rounding level).
        self.f = np.maximum.accumulate(f + np.arange(points) * 1e-15, axis=1)
        self.log_large = np.log(law.large.ravel())

        rows = self.f.shape[0]
        # Rows made disjoint by offsets: one np.interp serves every row at once.
        self._span = float(np.max(self.logp[:, -1] - self.logp[:, 0])) + 10.0
        self._loff = np.arange(rows)[:, None] * self._span - self.logp[:, :1]
        self._xl = (self.logp + self._loff).ravel()
        self._xf = (self.f + 2.0 * np.arange(rows)[:, None]).ravel()
        self._yf = self.f.ravel()
        self._yl = self.logp.ravel()

    def cdf(self, g: np.ndarray) -> np.ndarray:
        """CDF at gains ``g`` of shape ``(M,) + q`` (row ``i``: law ``i``)."""
        shape = (-1,) + (1,) * (g.ndim - 1)
        lp = np.log(np.maximum(g, 1e-300)) - self.log_large.reshape(shape)
        lo = self.logp[:, 0].reshape(shape)
        hi = self.logp[:, -1].reshape(shape)
        lp = np.clip(lp, lo, hi) + self._loff.reshape(shape)
        return np.interp(lp.ravel(), self._xl, self._yf).reshape(g.shape)

    def quantile(self, u: np.ndarray) -> np.ndarray:
        """Quantiles at CDF levels ``u`` in [0, 1], shape ``(M,) + q``."""
        shape = (-1,) + (1,) * (u.ndim - 1)
        x = np.clip(u, 0.0, 1.0) + 2.0 * np.arange(u.shape[0]).reshape(shape)
        lp = np.interp(x.ravel(), self._xf, self._yl).reshape(u.shape)
        return np.exp(lp + self.log_large.reshape(shape))


class _LoopCosts:
    """Per-loop constants of the capped cost ``min(phi(D), P)`` of a batch of loops (M,)."""

    def __init__(self, state: CellState, entropy: np.ndarray | None) -> None:
        arr = state.loop_array
        n_cells = state.n_cells
        k = len(state.loops)

        def tile(x: np.ndarray) -> np.ndarray:
            return np.broadcast_to(np.asarray(x, dtype=float), (n_cells, k)).reshape(-1)

        self.cycle = tile(arr("cycle_s"))
        self.rho = tile(arr("rho"))
        self.alpha = tile(arr("alpha_cycles_per_bit"))
        cpu = state.cpu_hz if not state.cpu_shared else state.cpu_hz[:, None] / k
        self.comp = self.alpha / (self.rho * tile(cpu))
        self.n = tile(arr("n_state"))
        self.a = tile(arr("log2_det_a"))
        # P / N0: c = g P / N0 (sc3env.link.snr_coefficient_hz at unit gain).
        self.snr_u = tile(snr_coefficient_hz(arr("power_ul_w"), 1.0, arr("noise_w_per_hz")))
        self.snr_d = tile(snr_coefficient_hz(arr("power_dl_w"), 1.0, arr("noise_w_per_hz")))
        self.penalty = np.asarray(state.penalty, dtype=float).reshape(-1)
        self.dynamic = state.cost_mode == "dynamic"
        if self.dynamic:
            nv = tile(arr("noise_entropy_power"))
            ndm = tile(arr("n_state") * arr("det_m_root"))
            ent = nv if entropy is None else np.asarray(entropy, dtype=float).reshape(-1)
            self.log_coef = np.log(ndm * ent) + 2.0 * _LN2 * self.a / self.n
            # The env caps N' at (1 + u) N(v): the excess cap is n |M|^(1/n) u N(v).
            u = self.penalty / tile(arr("lqr_scale"))
            self.penalty = ndm * u * nv
            self.d_req = (self.log_coef - np.log(self.penalty)) * self.n / (2.0 * _LN2)
        else:
            self.scale = tile(arr("lqr_scale"))
            u = self.penalty / self.scale
            self.d_req = self.a + 0.5 * self.n * np.log2(1.0 + 1.0 / u)
        # Served (cost below the cap) iff H = 1/(rho R_u) + 1/R_d < h_req.
        self.h_req = self.cycle / np.maximum(self.d_req, 1e-300) - self.comp
        self.h_req = np.where(self.d_req > 0, self.h_req, np.inf)

    def phi(self, i: np.ndarray | slice, d: np.ndarray) -> np.ndarray:
        """Uncapped excess at task bits ``d`` for loops ``i`` (broadcast on the last axes)."""
        if self.dynamic:
            return np.exp(np.minimum(self.log_coef[i] - 2.0 * _LN2 * d / self.n[i], 700.0))
        z = np.minimum(2.0 * _LN2 * (d - self.a[i]) / self.n[i], 700.0)
        return self.scale[i] / np.maximum(np.expm1(z), 1e-300)


def _threshold_gain(b: np.ndarray, h: np.ndarray, snr: np.ndarray) -> np.ndarray:
    """Least gain with ``1 / R(b, snr g) < h`` (``R = b log2(1 + snr g / b)``): ``inf`` if
    ``h <= 0``."""
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        x = np.exp2(np.minimum(1.0 / (np.maximum(h, 1e-300) * np.maximum(b, 1e-300)), 1e4))
        g = b * (x - 1.0) / snr
    return np.where((h > 0) & (b > 0) & np.isfinite(g), g, np.inf)


_GAUSS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _gauss(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Tanh-sinh (double exponential) nodes and weights on [0, 1] (cached): they crowd
    both ends doubly exponentially, which resolves the steep fall of the capped cost just
    above its threshold and the slow upper tail (Gauss-Legendre converges far slower)."""
    if nodes not in _GAUSS:
        t = np.linspace(-2.5, 2.5, nodes)
        h = t[1] - t[0]
        q = 0.5 * math.pi * np.sinh(t)
        x = 0.5 * (1.0 + np.tanh(q))
        w = 0.25 * h * math.pi * np.cosh(t) / np.cosh(q) ** 2
        _GAUSS[nodes] = (x, w / w.sum())  # weights exact for constants
    return _GAUSS[nodes]


def expected_loop_cost(
    costs: _LoopCosts,
    tables: tuple[_Table, _Table],
    b_u: np.ndarray,
    b_d: np.ndarray,
    nodes: int,
) -> np.ndarray:
    """``E[min(phi(D(b_u, b_d, g_u, g_d)), P)]`` of every loop instance (rows ``M``) at
    bandwidths ``(M, S)``, FDD (independent links): ``P F_u(g_u*) + int_{g_u*} [P
    F_d(g_d*(g_u)) + int_{g_d*} phi dF_d] dF_u``, each remaining integral by a ``nodes``-point
    tanh-sinh quadrature on the CDF scale above its exact threshold (the kink of the capped
    cost), so the deep-fade mass is exact."""
    x, w = _gauss(nodes)
    tab_u, tab_d = tables
    col = (slice(None), None)
    p = costs.penalty[col]
    h_req = costs.h_req[col]
    rho = costs.rho[col]
    snr_u, snr_d = costs.snr_u[col], costs.snr_d[col]
    g_u_star = _threshold_gain(b_u, np.broadcast_to(h_req * rho, b_u.shape), snr_u)
    f_u = tab_u.cdf(g_u_star)  # (M, S)
    u = f_u[..., None] + (1.0 - f_u[..., None]) * x  # (M, S, Q)
    g_u = tab_u.quantile(u)
    r_u = rate_bps(np.maximum(b_u, 1e-30)[..., None], snr_u[..., None] * g_u)
    with np.errstate(divide="ignore"):
        inv_u = 1.0 / (rho[..., None] * r_u)
    slack = h_req[..., None] - inv_u  # 1/R_d must stay below it
    b_d3 = np.broadcast_to(b_d[..., None], slack.shape)
    g_d_star = _threshold_gain(b_d3, slack, snr_d[..., None])
    f_d = tab_d.cdf(g_d_star)  # (M, S, Q)
    v = f_d[..., None] + (1.0 - f_d[..., None]) * x  # (M, S, Q, Q)
    g_d = tab_d.quantile(v)
    r_d = rate_bps(np.maximum(b_d, 1e-30)[..., None, None], snr_d[..., None, None] * g_d)
    with np.errstate(divide="ignore"):
        h = inv_u[..., None] + 1.0 / r_d + costs.comp[:, None, None, None]
    d = costs.cycle[:, None, None, None] / h
    cost = np.minimum(costs.phi((slice(None), None, None, None), d), p[..., None, None])
    inner = np.where(f_d < 1.0, p[..., None] * f_d + (1.0 - f_d) * (cost @ w), p[..., None])
    return np.where(f_u < 1.0, p * f_u + (1.0 - f_u) * (inner @ w), p)


# -- observation decoding and statistics ---------------------------------------------------
class CausalScheme(JointOptimal):
    """Base of the causal schemes: decodes the observation, keeps per-env statistics.

    ``statistics``: ``"estimated"`` (online, from the observed history) or ``"known"``.
    """

    name = "Causal"
    privileged = False
    env_options: ClassVar[dict[str, Any]] = {}

    def __init__(self, env: Any, *, seed: int | None = None, statistics: str = "estimated") -> None:
        super().__init__(env, seed=seed)
        if statistics not in STATISTICS:
            raise ValueError(f"statistics must be one of {list(STATISTICS)}, got {statistics!r}")
        self.statistics = statistics
        core = _cores(env)[0]
        sc = core.scenario
        if sc.time_control != "closed_form":
            raise ValueError(f"{type(self).__name__} needs time_control='closed_form'")
        self.k = k = sc.n_loops
        self.center_db = float(core.gain_center_db)
        self.delay = int(sc.csi_delay)
        self.nmse = float(sc.csi_estimation_nmse)
        self.noise_db = float(sc.csi_noise_std_db)
        params = ChannelParams.from_scenario(sc)
        self.fading = params.fading
        self.duplex = params.duplex
        kf = params.rician_k if params.fading == "rician" else 0.0
        self.mu2 = kf / (kf + 1.0)  # LOS power |mu|^2
        self.b2 = 1.0 / (kf + 1.0)  # diffuse power
        self.nominal = np.exp(-params.static_path_loss_db.reshape(-1) * _LN10_10)  # (2K,)
        self._known_a = params.cycle_fading_coefficient
        # TDL backend (sc3env/sionna_channel.py): Jakes' correlation J0(d x) at lag d,
        # x = 2 pi f_D T, instead of the AR(1) a^d; the LoS phase turns by 0.7 x per cycle.
        self._jakes = params.channel_model == "tdl"
        self._known_x = np.tile(2.0 * math.pi * params.doppler_hz * params.cycle_s, 2)  # (2K,)
        dynamic = sc.cost_mode == "dynamic"
        flag = sc.csi_age_feature
        if flag is None:
            flag = bool(sc.csi_delay or sc.csi_history or sc.csi_noise_std_db or self.nmse)
        base = 2 * k + 7 * k
        self._entropy_slice = slice(base, base + k) if dynamic else None
        self._age_col = base + (k if dynamic else 0) if flag else None
        self._obs_dim = core.observation_space.shape[-1]
        self._stats: dict[str, np.ndarray] | None = None
        self._loops = tuple(core.loops)
        self._nv = loop_array(self._loops, "noise_entropy_power")
        self._log_span = math.log1p(float(sc.unstable_penalty))

    # -- observation ---------------------------------------------------------------------
    def _observed_gains(self, obs: np.ndarray) -> np.ndarray:
        x = obs[:, : 2 * self.k].astype(np.float64)
        return np.exp((x * GAIN_SPAN_DB + self.center_db) * _LN10_10)

    def _entropy(self, obs: np.ndarray) -> np.ndarray | None:
        if self._entropy_slice is None:
            return None
        x = obs[:, self._entropy_slice].astype(np.float64)
        return self._nv * np.exp((x + 1.0) * 0.5 * self._log_span)

    def _update(self, obs: np.ndarray, episode_start: np.ndarray | None) -> np.ndarray:
        """Update the per-env statistics; returns the CSI age ``(N,)`` in cycles."""
        n = obs.shape[0]
        st = self._stats
        fresh = st is None or st["t"].shape[0] != n
        if fresh:
            z = np.zeros((n, 2 * self.k))
            st = self._stats = {
                "t": np.full(n, -1, dtype=np.int64),
                "shown": np.full(n, -1, dtype=np.int64),
                "n": z.copy(),
                "s1": z.copy(),
                "s2": z.copy(),
                "s11": z.copy(),
                "pairs": z.copy(),
                "prev": z.copy(),
            }
        if episode_start is not None:
            restart = np.broadcast_to(np.asarray(episode_start, dtype=bool).reshape(-1), (n,))
            for key, val in st.items():
                val[restart] = -1 if key in ("t", "shown") else 0.0
        st["t"] += 1
        if self._age_col is not None:
            age = decode_csi_age(obs[:, self._age_col]).astype(np.int64)
        else:
            age = np.minimum(st["t"] + 1, self.delay)
        shown = st["t"] + 1 - age
        new = shown > st["shown"]
        y = self._observed_gains(obs) / self.nominal  # O(1) numbers
        pair = new & (st["shown"] >= 0)
        st["s11"][pair] += y[pair] * st["prev"][pair]
        st["pairs"][pair] += 1.0
        st["n"][new] += 1.0
        st["s1"][new] += y[new]
        st["s2"][new] += y[new] ** 2
        st["prev"][new] = y[new]
        st["shown"] = np.where(new, shown, st["shown"])
        return age

    # -- second moments of the normalized observed power y / L ---------------------------
    def _moments(self, a: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(E[y/L], Var(y/L), Cov(p_t, y_{t-d}/L), Var p)`` for coefficient ``a``, lag
        ``d`` (broadcast), this scenario's K factor and CSI errors."""
        e, mu2, b2 = self.nmse, self.mu2, self.b2
        sn2 = (self.noise_db * _LN10_10) ** 2
        m1 = mu2 + b2 * (1.0 - e)  # E|mu + b xhat|^2
        v_hat = (b2 * (1.0 - e)) ** 2 + 2.0 * mu2 * b2 * (1.0 - e)
        c = b2 * (1.0 - e) * np.power(a, d)  # E[b x_t conj(b xhat_{t-d})]
        cov = c * c + 2.0 * mu2 * c
        var_y = (v_hat + m1 * m1) * math.exp(2.0 * sn2) - m1 * m1 * math.exp(sn2)
        var_p = b2 * b2 + 2.0 * mu2 * b2
        return m1 * math.exp(0.5 * sn2), var_y, cov * math.exp(0.5 * sn2), var_p

    def _coefficient_from_correlation(self, r: np.ndarray) -> np.ndarray:
        """Invert the lag-1 correlation of observed powers for ``a`` (>= 0)."""
        e, mu2, b2 = self.nmse, self.mu2, self.b2
        sn2 = (self.noise_db * _LN10_10) ** 2
        _, var_y, _, _ = self._moments(np.zeros(1), np.ones(1))
        # Cov(y_t, y_{t-1})/L^2 = (c^2 + 2 mu2 c) e^(sn2) with c = b2 (1 - e)^2 a.
        target = np.clip(r, 0.0, 1.0) * var_y * math.exp(-sn2)
        c = -mu2 + np.sqrt(mu2 * mu2 + target)
        return np.clip(c / (b2 * (1.0 - e) ** 2), 0.0, 0.9999)

    def _statistics(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Large-scale gain ``(N, 2K)`` and per-link coefficient ``a`` ``(N, 2K)``."""
        n = obs.shape[0]
        if self.statistics == "known":
            large = np.concatenate(
                [
                    np.asarray(c.csi_statistics()["large_scale_gain"], dtype=float).reshape(
                        -1, 2 * self.k
                    )
                    for c in _cores(self.env)
                ]
            )
            a = np.tile(np.concatenate([self._known_a, self._known_a]), (n, 1))
            return large, a
        st = self._stats
        m1, _, _, _ = self._moments(np.zeros(1), np.ones(1))
        w0 = _PRIOR_WEIGHT
        mean_y = (st["s1"] + w0 * m1) / (st["n"] + w0)  # prior: the nominal path gain
        large = self.nominal * mean_y / m1
        cnt = np.maximum(st["n"], 1.0)
        mu = st["s1"] / cnt
        var = np.maximum(st["s2"] / cnt - mu * mu, 1e-12)
        pairs = np.maximum(st["pairs"], 1.0)
        cov = st["s11"] / pairs - mu * mu
        r_hat = np.clip(cov / var, 0.0, 1.0)
        # The fading coefficient is the loop's (UL and DL pooled), shrunk to a^2 = 1/2.
        k = self.k
        pooled = 0.5 * (r_hat[:, :k] + r_hat[:, k:])
        npairs = st["pairs"][:, :k] + st["pairs"][:, k:]
        a_prior = math.sqrt(0.5)
        a_hat = self._coefficient_from_correlation(pooled)
        a_loop = (npairs * a_hat + 2.0 * w0 * a_prior) / (npairs + 2.0 * w0)
        return large, np.concatenate([a_loop, a_loop], axis=1)

    def _jakes_correlation(self, a: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
        """TDL: ``(J0(d x), cos(0.7 d x))`` per link, the diffuse gain's correlation at lag
        ``d`` and the LoS phase's drift; ``x = 2 pi f_D T`` (known statistics) or, estimated,
        the main-lobe inverse of ``a = J0(x)`` (``x`` in ``[0, 2.405]``)."""
        from sc3env.sionna_channel import LOS_ANGLE_RAD

        if self.statistics == "known":
            x = np.broadcast_to(self._known_x, a.shape)
        else:
            grid = np.linspace(0.0, 2.404825557695773, 513)  # J0 decreases to its first zero
            x = np.interp(np.clip(a, 0.0, 1.0), special.j0(grid)[::-1], grid[::-1])
        return special.j0(d * x), np.cos(math.cos(LOS_ANGLE_RAD) * d * x)

    def _power_posterior(self, yl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of the shown estimate's normalized power ``p = L^-1
        |mu + b xhat|^2`` given the dB-noisy observation ``yl = p e^(sigma n)`` (exact up to
        a 32-node Gauss-Hermite rule in the noise); without dB noise ``(yl, 0)``."""
        sn = self.noise_db * _LN10_10
        if sn == 0.0:
            return yl, np.zeros_like(yl)
        u, w = np.polynomial.hermite_e.hermegauss(32)
        p = yl[..., None] * np.exp(-sn * u)
        e = self.nmse
        var_d = self.b2 * (1.0 - e)  # diffuse power of the estimate
        if self.mu2 == 0.0:
            logf = -p / var_d
        else:
            z = 2.0 * np.sqrt(self.mu2 * p) / var_d
            logf = -(p + self.mu2) / var_d + np.log(special.i0e(z)) + z
        lw = np.log(w) + logf + np.log(p)  # p: the Jacobian of the log-domain noise
        lw -= lw.max(axis=-1, keepdims=True)
        ww = np.exp(lw)
        ww /= ww.sum(axis=-1, keepdims=True)
        mean = (ww * p).sum(axis=-1)
        return mean, np.maximum((ww * p * p).sum(axis=-1) - mean * mean, 0.0)

    def _prediction(
        self, obs: np.ndarray, age: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(L, m, s)`` of each link's conditional law of ``p = g / L`` ``(N, 2K)``."""
        y = self._observed_gains(obs)
        large, a = self._statistics(obs)
        d = np.broadcast_to(age[:, None], y.shape).astype(float)
        yl = y / large
        e = self.nmse
        if self._jakes:  # correlation at lag d: J0(d x) (docs/channels.md), LoS drift
            rho_d, los_d = self._jakes_correlation(a, d)
        if self.fading == "rayleigh":
            # Exact given the estimate: h_t | xhat_{t-d} ~ CN(a^d xhat, 1 - a^(2d) (1 - e)).
            a2d = rho_d * rho_d if self._jakes else np.power(a, 2.0 * d)
            s = 1.0 - a2d * (1.0 - e)
            if self.noise_db == 0.0:
                return large, a2d * yl, s
            pm, pv = self._power_posterior(yl)
            mean = a2d * pm + s
            var = s * s + 2.0 * a2d * pm * s + a2d * a2d * pv
        else:  # Rician: the linear MMSE predictor from the estimate's power
            c = self.b2 * (1.0 - e) * (rho_d if self._jakes else np.power(a, d))
            cov = c * c + 2.0 * self.mu2 * c
            if self._jakes:  # LoS phase turned by 0.7 d x: Cov = c^2 + 2 mu2 c cos(0.7 d x)
                cov = c * c + 2.0 * self.mu2 * c * los_d
            var_hat = (self.b2 * (1.0 - e)) ** 2 + 2.0 * self.mu2 * self.b2 * (1.0 - e)
            kappa = cov / var_hat
            pm, pv = self._power_posterior(yl)
            mean = np.maximum(1.0 + kappa * (pm - (self.mu2 + self.b2 * (1.0 - e))), 1e-6)
            var_p = self.b2 * self.b2 + 2.0 * self.mu2 * self.b2
            var = np.maximum(var_p - kappa * cov, 1e-12) + kappa * kappa * pv
        # The ncx2 family with this mean and variance: s^2 + 2 m s = var, m + s = mean.
        disc = np.maximum(mean * mean - var, 0.0)
        s = mean - np.sqrt(disc)
        return large, mean - s, s

    # -- the SB3 interface ---------------------------------------------------------------
    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        obs = np.asarray(observation)
        batched = obs.ndim == 2
        obs2 = np.atleast_2d(obs)
        if obs2.shape[-1] != self._obs_dim:
            raise ValueError(f"observation must have {self._obs_dim} entries, got {obs.shape}")
        age = self._update(obs2, episode_start)
        alloc = self.allocate_causal(obs2, age)
        self.last_allocation = alloc
        return allocation_action(self.env, alloc, batched), state

    def cell_state(self, obs: np.ndarray, gains: np.ndarray) -> CellState:
        """The cells as this scheme sees them: static configuration, ``gains`` ``(N, 2K)``
        and (dynamic mode) the entropy decoded from the observation."""
        core = _cores(self.env)[0]
        sc = core.scenario
        return CellState(
            loops=self._loops,
            gain_ul=gains[:, : self.k],
            gain_dl=gains[:, self.k :],
            **cell_resources(sc, self._loops, obs.shape[0]),
            entropy_state=self._entropy(obs),
        )

    def allocate_causal(self, obs: np.ndarray, age: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError


class CertaintyEquivalent(CausalScheme):
    """The exact joint optimum on the latest observed gains (as if they were this cycle's)."""

    name = "CertaintyEquivalent"

    def allocate_causal(self, obs: np.ndarray, age: np.ndarray) -> dict[str, np.ndarray]:
        return self.allocate(self.cell_state(obs, self._observed_gains(obs)))


class Predictive(CausalScheme):
    """The exact joint optimum on the MMSE prediction ``E[g_t | observation]``."""

    name = "Predictive"

    def predicted_gains(self, obs: np.ndarray, age: np.ndarray) -> np.ndarray:
        if self.fading == "none":
            return self._observed_gains(obs)
        large, m, s = self._prediction(obs, age)
        return large * (m + s)

    def allocate_causal(self, obs: np.ndarray, age: np.ndarray) -> dict[str, np.ndarray]:
        return self.allocate(self.cell_state(obs, self.predicted_gains(obs, age)))


class Stochastic(Predictive):
    """Bayes-optimal one-step allocation: minimizes the expected summed capped cost under the
    conditional law of this cycle's gains (module docstring). ``grid``: bandwidth cells of
    the coupling; ``nodes``: quadrature nodes per link; ``table``: CDF table points;
    ``coarse_split_iterations``: golden-section steps of the UL/DL split on the coarse grid
    (0: the (P3) split at the mean gains); ``split_iterations``: those of the polish, which
    couples again on a grid ``polish`` times finer around the coarse choice. The last
    decision's ``last_bounds``: (the coarse grid's certified lower bound, the expected cost
    of the allocation), each ``(N,)``; the bound is certified for the curves as computed
    (each point's split by golden section)."""

    name = "Stochastic"

    def __init__(
        self,
        env: Any,
        *,
        seed: int | None = None,
        statistics: str = "estimated",
        grid: int = 32,
        nodes: int = 12,
        table: int = 400,
        coarse_split_iterations: int = 0,
        split_iterations: int = 6,
        polish: int = 8,
    ) -> None:
        super().__init__(env, seed=seed, statistics=statistics)
        for label, val, lo in (
            ("grid", grid, 2),
            ("nodes", nodes, 2),
            ("table", table, 16),
            ("coarse_split_iterations", coarse_split_iterations, 0),
            ("split_iterations", split_iterations, 0),
            ("polish", polish, 0),
        ):
            if isinstance(val, bool) or not isinstance(val, int) or val < lo:
                raise ValueError(f"{label} must be an integer >= {lo}, got {val!r}")
        core = _cores(env)[0]
        if core.scenario.cpu_shared:
            raise ValueError("Stochastic supports per-loop CPUs only (cpu_mode='per_loop')")
        if self.duplex != "fdd" and self.fading != "none":
            raise ValueError("Stochastic needs duplex='fdd' (independent UL and DL fading)")
        self.grid, self.nodes, self.table = grid, nodes, table
        self.split_iterations, self.polish = split_iterations, polish
        self.coarse_split_iterations = coarse_split_iterations
        self.last_bounds: tuple[np.ndarray, np.ndarray] | None = None

    def laws(self, obs: np.ndarray, age: np.ndarray) -> ConditionalLaw:
        large, m, s = self._prediction(obs, age)
        return ConditionalLaw(large, m, s)

    def allocate_causal(self, obs: np.ndarray, age: np.ndarray) -> dict[str, np.ndarray]:
        if self.fading == "none":
            return super().allocate_causal(obs, age)
        law = self.laws(obs, age)
        return self.allocate_law(self.cell_state(obs, law.mean), law)

    # -- the Bayes allocation for given laws --------------------------------------------
    def _best_split(
        self,
        costs: _LoopCosts,
        tables: tuple[_Table, _Table],
        b: np.ndarray,
        phi0: np.ndarray,
        iterations: int,
        width: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Golden section over the UL fraction at total bandwidths ``b``, in ``phi0 +-
        width``; returns the best fraction and its expected cost (the centre's if it is
        better: the search never loses to its start)."""

        def f(ph: np.ndarray) -> np.ndarray:
            return expected_loop_cost(costs, tables, b * ph, b * (1.0 - ph), self.nodes)

        f0 = f(phi0)
        if iterations == 0:
            return phi0, f0
        lo = np.clip(phi0 - width, 0.0025, 0.9975)
        hi = np.clip(phi0 + width, 0.0025, 0.9975)
        gr = 0.5 * (math.sqrt(5.0) - 1.0)

        x1, x2 = hi - gr * (hi - lo), lo + gr * (hi - lo)
        f1, f2 = f(x1), f(x2)
        for _ in range(iterations - 1):
            left = f1 <= f2  # the minimum lies in [lo, x2]
            hi = np.where(left, x2, hi)
            lo = np.where(left, lo, x1)
            new = np.where(left, hi - gr * (hi - lo), lo + gr * (hi - lo))
            fn = f(new)
            x1, x2 = np.where(left, new, x2), np.where(left, x1, new)
            f1, f2 = np.where(left, fn, f2), np.where(left, f1, fn)
        best = np.where(f1 <= f2, x1, x2)
        fb = np.minimum(f1, f2)
        keep = f0 <= fb
        return np.where(keep, phi0, best), np.where(keep, f0, fb)

    def _ce_split(self, law_u: np.ndarray, law_d: np.ndarray, costs: _LoopCosts, b: np.ndarray):
        """The (P3) UL fraction at the mean gains (the golden section's centre)."""
        c_u = costs.snr_u[:, None] * law_u[:, None]
        c_d = costs.snr_d[:, None] * law_d[:, None]
        bb = np.maximum(b, 1e-9)
        sol = solve_p3(c_u, c_d, costs.rho[:, None], bb)
        return np.clip(sol.bandwidth_ul_hz / bb, 0.0025, 0.9975)

    def allocate_law(self, state: CellState, law: ConditionalLaw) -> dict[str, np.ndarray]:
        """The allocation minimizing the expected summed capped cost under ``law``."""
        n, k = state.n_cells, self.k
        costs = _LoopCosts(state, state.entropy_state)
        flat = ConditionalLaw(
            law.large.reshape(n, 2, k).transpose(1, 0, 2).reshape(2, -1),
            law.m.reshape(n, 2, k).transpose(1, 0, 2).reshape(2, -1),
            law.s.reshape(n, 2, k).transpose(1, 0, 2).reshape(2, -1),
        )
        tab_u = _Table(ConditionalLaw(flat.large[0], flat.m[0], flat.s[0]), self.table)
        tab_d = _Table(ConditionalLaw(flat.large[1], flat.m[1], flat.s[1]), self.table)
        tables = (tab_u, tab_d)
        mean = flat.large * (flat.m + flat.s)
        bw = state.bandwidth_hz  # (N,)
        g = self.grid
        steps = np.arange(g + 1) / g
        b_grid = bw.repeat(k)[:, None] * steps[None, :]  # (M, G+1)
        phi0 = self._ce_split(mean[0], mean[1], costs, b_grid)
        split, curve = self._best_split(
            costs, tables, b_grid, phi0, self.coarse_split_iterations, 0.25
        )
        curve[:, 0] = costs.penalty  # no bandwidth: the cap
        curve = np.minimum.accumulate(curve, axis=1)  # more bandwidth never hurts
        coupled = dp_couple(curve.reshape(n, k, g + 1), tol=1e-6)
        idx = coupled.index.reshape(-1)
        b_tot = b_grid[np.arange(n * k), idx]
        phis = split[np.arange(n * k), idx]
        value = coupled.value.copy()
        if self.polish:
            b_tot, phis, value = self._polish(costs, tables, bw, coupled.index, b_tot, phis)
        self.last_bounds = (coupled.lower_bound, value)
        serve = b_tot > 0
        tiny = 1e-9 * bw.repeat(k)
        b_u = np.where(serve, b_tot * phis, 0.5 * tiny)
        b_d = np.where(serve, b_tot * (1.0 - phis), 0.5 * tiny)
        return {"bandwidth_ul_hz": b_u.reshape(n, k), "bandwidth_dl_hz": b_d.reshape(n, k)}

    def _polish(
        self,
        costs: _LoopCosts,
        tables: tuple[_Table, _Table],
        bw: np.ndarray,
        index: np.ndarray,
        b_tot: np.ndarray,
        phis: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact coupling again on a grid ``polish`` times finer, one coarse cell either side
        of each served loop's choice (unserved loops stay at zero)."""
        n, k = index.shape
        g, r = self.grid, self.polish
        delta = bw / g  # (N,)
        fine = delta / r
        span = 2 * r + 1
        off = np.arange(span)
        lo = np.maximum(index - 1, 0) * 1.0  # in coarse cells
        cand = (lo[..., None] * r + off) * fine[:, None, None]  # (N, K, span)
        cand = np.minimum(cand, bw[:, None, None])
        served = (index > 0).reshape(-1)
        flat_c = cand.reshape(n * k, span)
        phi0 = np.broadcast_to(phis[:, None], flat_c.shape)
        split, curve = self._best_split(costs, tables, flat_c, phi0, self.split_iterations, 0.1)
        curve[~served] = costs.penalty[~served, None]
        curve[flat_c == 0] = np.broadcast_to(costs.penalty[:, None], curve.shape)[flat_c == 0]
        curve = np.minimum.accumulate(curve, axis=1)
        # Budget in fine cells beyond every loop's lowest candidate.
        base = lo.sum(axis=1) * r
        budget = np.floor(g * r - base + 1e-9).astype(np.int64)  # (N,)
        width = int(min(budget.max(), span * k - 1))
        width = max(width, 1)
        # Pad each curve to the common budget width (flat beyond its candidates).
        pad = np.repeat(curve[:, -1:], max(width + 1 - span, 0), axis=1)
        full = np.concatenate([curve, pad], axis=1)[:, : width + 1].reshape(n, k, width + 1)
        best_idx = np.empty((n, k), dtype=np.int64)
        value = np.empty(n)
        for c in range(n):  # cells can differ in budget
            wc = int(min(budget[c], width))
            res = dp_couple(full[c, :, : wc + 1], tol=1e-6)
            best_idx[c] = res.index
            value[c] = res.value
        j = np.minimum(best_idx.reshape(-1), span - 1)
        rows = np.arange(n * k)
        return flat_c[rows, j], split[rows, j], value


SCHEMES.update({cls.name: cls for cls in (CertaintyEquivalent, Predictive, Stochastic)})
