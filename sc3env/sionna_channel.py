"""Small-scale fading from Sionna's 3GPP TR 38.901 TDL model (``channel_model="tdl"``).

``docs/channels.md`` and ``docs/model.md`` ("Channel backends"). The model is Sionna's
:class:`sionna.phy.channel.tr38901.TDL`: its normalized power-delay profile (TDL-A .. E,
tap delays scaled by the delay spread, the LoS tap of D/E) and its sum-of-sinusoids
generator (Xiao, Zheng and Beaulieu's model, as in ``TDL.__call__``): tap ``l`` is

    g_l(t) = S^(-1/2) sum_n exp(j (w_D t cos(alpha_ln) + phi_ln)),
    alpha_ln = 2 pi n / S + theta_ln,  theta_ln ~ U(-pi/S, pi/S),  phi_ln ~ U(-pi, pi),

with ``S = 20`` sinusoids and radian Doppler ``w_D = 2 pi f_D``, ``f_D = v f_c / c``; the
ensemble correlation is exactly Jakes', ``E[g_l(t + tau) g_l(t)*] = J0(w_D tau)``. A LoS tap
adds ``sqrt(P_LoS) exp(j (w_D t cos(theta_LoS) + phi_0))``, ``cos(theta_LoS) = 0.7``.

**Gain mapping.** The per-link gain of the rate formula is the flat-fading tap sum
``h(t) = sum_l sqrt(P_l) g_l(t)`` (+ the LoS term): the channel's frequency response at the
carrier. It stays one number per link and cycle, independent of the action (a capacity-
equivalent SNR would depend on the allocated bandwidth and power, so on the policy); its
diffuse part ``x`` is unit-power with Jakes' correlation ``J0(2 pi f_D d T)`` at every lag
``d``, so the causal schemes' Rayleigh/Rician laws hold with that correlation. It is exact
when the SC3 slice is within the coherence bandwidth: :meth:`TDLProfile.frequency_correlation`
(for TDL-A at 100 ns, ``|R(200 kHz)| = 0.985``).

**Randomness.** Sionna's ``TDL.__call__`` draws all its random numbers from one generator
in batch-major blocks, so one call cannot reproduce per-env seeds. Here the same uniforms
(the same shapes and transformations) are drawn per env from a stream of its own,
``SeedSequence(s0, spawn_key=(2,))`` of the env's channel seed ``s0`` (CSI errors use
``(1,)``), once per episode; the chunks of the trace then evaluate the same realization at
the next cycles, vectorized over envs, links and taps. ``tests/test_sionna_channel.py``
checks the evaluation against ``TDL.__call__`` fed the same uniforms.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

__all__ = [
    "LOS_ANGLE_RAD",
    "NUM_SINUSOIDS",
    "SIONNA_STREAM_KEY",
    "TDLFading",
    "TDLProfile",
    "sos_coefficients",
    "tdl_profile",
]

NUM_SINUSOIDS = 20
"""Sinusoids per tap (Sionna's default)."""
LOS_ANGLE_RAD = math.acos(0.7)
"""Angle of arrival of the LoS path: its Doppler is ``0.7 f_D`` (TR 38.901, Sionna's default)."""
SIONNA_STREAM_KEY = 2
"""``spawn_key`` of the TDL stream, a child of the env's channel seed."""
_TWO_PI = 2.0 * math.pi
_BLOCK_PHASORS = 1 << 15
"""Series are evaluated in blocks of about this many phasors (cache-sized); every series'
arithmetic is the same whatever the block, so a batch reproduces single envs bit for bit."""


def _sionna_tdl() -> Any:
    try:
        from sionna.phy.channel.tr38901 import TDL
    except ImportError as err:  # the optional extra
        raise ImportError(
            "channel_model='tdl' needs NVIDIA Sionna (PyTorch): pip install 'sc3env[sionna]' "
            "(the sionna-no-rt package)"
        ) from err
    return TDL


@dataclass(frozen=True, eq=False)
class TDLProfile:
    """A TR 38.901 TDL power-delay profile as Sionna normalizes it (total power 1)."""

    model: str
    delay_spread_s: float
    tap_delay_s: np.ndarray
    """Tap delays (s), ``(P,)``."""
    diffuse_power: np.ndarray
    """Mean power of each tap's Rayleigh (sum-of-sinusoids) part, ``(P,)``."""
    los_power: float
    """Power of the LoS (specular) part of the first tap; 0 for the NLoS profiles A-C."""
    num_sinusoids: int = NUM_SINUSOIDS
    los_angle_rad: float = LOS_ANGLE_RAD

    @property
    def los(self) -> bool:
        return self.los_power > 0.0

    @property
    def rician_k(self) -> float:
        """K factor of the tap sum: LoS power over all diffuse power (not the first tap's
        K factor, which is Sionna's ``k_factor``)."""
        return self.los_power / (1.0 - self.los_power)

    def frequency_correlation(self, delta_f_hz: float | np.ndarray) -> np.ndarray:
        """``R(df) = sum_l P_l exp(-j 2 pi df tau_l)``: correlation of the frequency response
        at two frequencies ``df`` apart (``|R| = 1``: flat over ``df``)."""
        p = self.diffuse_power.copy()
        p[0] += self.los_power
        df = np.asarray(delta_f_hz, dtype=float)[..., None]
        return np.sum(p * np.exp(-1j * _TWO_PI * df * self.tap_delay_s), axis=-1)


@functools.cache
def tdl_profile(model: str, delay_spread_s: float) -> TDLProfile:
    """The profile of Sionna's ``TDL(model, delay_spread_s)`` (cached per process)."""
    tdl = _sionna_tdl()(
        model,
        float(delay_spread_s),
        carrier_frequency=2e9,  # unused: Doppler and time are the env's (per loop)
        num_sinusoids=NUM_SINUSOIDS,
        los_angle_of_arrival=LOS_ANGLE_RAD,
        precision="double",
        device="cpu",
    )
    power = tdl.mean_powers.detach().cpu().numpy().astype(np.float64)
    los = float(tdl.mean_power_los) if tdl.los else 0.0
    diffuse = power.copy()
    diffuse[0] -= los  # mean_powers holds the LoS power in the first tap
    delays = tdl.delays.detach().cpu().numpy().astype(np.float64)
    for arr in (diffuse, delays):
        arr.setflags(write=False)
    return TDLProfile(model, float(delay_spread_s), delays, diffuse, los)


def sos_coefficients(
    profile: TDLProfile, u_theta: np.ndarray, u_phi: np.ndarray, doppler_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Phase rate ``beta`` and initial phase ``phi`` of every sinusoid, from uniforms
    ``(..., P, S)`` as Sionna transforms them (eqs. (6)-(7) of its SoS reference) and the
    radian Doppler per time unit ``doppler_rad`` (broadcast to ``(...)``)."""
    s = profile.num_sinusoids
    alpha = _TWO_PI / s * np.arange(1.0, s + 1.0) + (u_theta * (_TWO_PI / s) - math.pi / s)
    phi = u_phi * _TWO_PI - math.pi
    beta = np.asarray(doppler_rad)[..., None, None] * np.cos(alpha)
    return beta, phi


class TDLFading:
    """Sionna TDL small-scale fading of a batch of envs (``batch = ()``: one env).

    One sum-of-sinusoids realization per env, fading link and episode (:meth:`reset`), read
    at cycles ``t`` (time ``t T_k`` for loop ``k``, Doppler ``f_D,k = v f_c,k / c``) by
    :meth:`trace`: the diffuse gain ``x`` (unit power) and, for LoS profiles, the LoS phase,
    so that ``h = sqrt(K/(K+1)) e^(j theta) + sqrt(1/(K+1)) x`` is the tap sum.
    """

    def __init__(self, params: Any, batch: tuple[int, ...]) -> None:
        self.profile = prof = tdl_profile(params.tdl_profile, params.delay_spread_s)
        self.batch = batch
        self.n_links, self.k = params.n_fading_links, params.n_loops
        # Doppler phase per cycle, w_k = 2 pi f_D,k T_k (Sionna: w_D t with t = n / f_s).
        self._w = _TWO_PI * params.doppler_hz * params.cycle_s  # (K,)
        self._w_los = self._w * math.cos(prof.los_angle_rad)
        s = prof.num_sinusoids
        # Amplitude of each phasor: sqrt(P_l / S), over sqrt(1 - P_LoS) for a unit-power x.
        amp = np.sqrt(prof.diffuse_power / ((1.0 - prof.los_power) * s))
        self._amp = np.repeat(amp, s)  # (P S,), tap-major like the phasors
        self._beta: np.ndarray | None = None

    @property
    def n_uniforms(self) -> int:
        """Uniforms one env draws per episode: theta and phi per sinusoid, phi_0 per link."""
        lk = self.n_links * self.k
        return 2 * lk * self._amp.size + lk

    def reset(self, seeds: Sequence[int]) -> None:
        """A new realization per env from its channel seed (``len(seeds)`` = the batch)."""
        nl, k, m = self.n_links, self.k, self._amp.size
        p, s = self.profile.diffuse_power.size, self.profile.num_sinusoids
        lk = nl * k
        if len(seeds) != (int(np.prod(self.batch)) if self.batch else 1):
            raise ValueError(f"reset needs one seed per env, got {len(seeds)}")
        u = np.empty((len(seeds), self.n_uniforms))
        for seed, row in zip(seeds, u, strict=True):
            ss = np.random.SeedSequence(int(seed), spawn_key=(SIONNA_STREAM_KEY,))
            np.random.default_rng(ss).random(out=row)
        u = u.reshape((*self.batch, self.n_uniforms))
        u_theta = u[..., : lk * m].reshape((*self.batch, nl, k, p, s))
        u_phi = u[..., lk * m : 2 * lk * m].reshape((*self.batch, nl, k, p, s))
        beta, phi = sos_coefficients(self.profile, u_theta, u_phi, self._w)
        shape = (*self.batch, nl, k, m)
        self._beta = np.ascontiguousarray(beta.reshape(shape))
        self._phi = np.ascontiguousarray(phi.reshape(shape))
        self._phi0 = u[..., 2 * lk * m :].reshape((*self.batch, nl, k)) * _TWO_PI - math.pi

    def trace(self, c0: int, n: int) -> tuple[np.ndarray, np.ndarray | None]:
        """``(x, theta)`` at cycles ``c0 .. c0 + n - 1``: the diffuse gain ``(n,) + B + (L,
        K)`` (complex) and the LoS phase (same shape; ``None`` for NLoS profiles)."""
        if self._beta is None:
            raise RuntimeError("call reset() first")
        beta, phi, amp = self._beta, self._phi, self._amp
        m = amp.size
        flat_b = beta.reshape(-1, m)
        flat_p = phi.reshape(-1, m)
        out = np.empty((n, flat_b.shape[0]), dtype=np.complex128)
        block = max(1, _BLOCK_PHASORS // m)
        for lo in range(0, flat_b.shape[0], block):
            b = flat_b[lo : lo + block]
            # Phasors at cycle c0 exactly, then rotated one cycle at a time (|z| = 1).
            w = amp * np.exp(1j * (b * float(c0) + flat_p[lo : lo + block]))
            z = np.exp(1j * b)
            dst = out[:, lo : lo + block]
            for i in range(n):
                dst[i] = np.add.reduce(w, axis=-1)
                w *= z
        x = out.reshape((n, *beta.shape[:-1]))
        if not self.profile.los:
            return x, None
        t = (c0 + np.arange(n, dtype=float)).reshape((n,) + (1,) * (len(self.batch) + 2))
        theta = self._w_los * t + self._phi0  # Sionna: w_D t cos(theta_LoS) + phi_0
        return x, theta

    def initial_state(self, state: Any) -> Any:
        """``state`` (a :class:`~sc3env.channel.ChannelState` at cycle 0) with its fading
        and LoS phase replaced by this realization's at cycle 0."""
        x, theta = self.trace(0, 1)
        los = state.los_phase if theta is None else theta[0]
        return replace(state, fading=x[0], los_phase=los)

    def chunk(self, state: Any, n: int) -> dict[str, np.ndarray]:
        """Keyword arguments of :func:`sc3env.channel.simulate` for the ``n`` cycles after
        ``state``: ``fading_trace`` and (LoS profiles) ``los_phase_trace``."""
        x, theta = self.trace(state.cycle + 1, n)
        out = {"fading_trace": x}
        if theta is not None:
            out["los_phase_trace"] = theta
        return out
