"""Time-varying channels of K loops (and of N envs), as pure vectorized processes.

One concept (hence its size): the channel processes, pure functions over arrays of links.

See ``docs/model.md`` ("Time-varying channels") and ``docs/channels.md``. Each loop has
two links, the UL (sensor -> computing center) and the DL (computing center -> actuator);
the computing center sits at the origin. A link's linear power gain in a cycle is

    g = 10^(-(PL(d) + S) / 10) |h|^2

* ``PL(d)``: distance path loss in dB, the paper's formula or 3GPP TR 38.901 UMa (NLOS),
  from :mod:`sc3env.link`; ``d`` changes only with mobility.
* ``S``: log-normal shadowing, ``N(0, sigma_S^2)`` in dB, Gudmundson-correlated over the
  distance moved, ``S' = r S + sqrt(1 - r^2) sigma_S w`` with ``r = exp(-v T / d_corr)``
  (so it is static without mobility).
* ``h``: small-scale fading, unit mean power. Rayleigh: the diffuse gain ``x ~ CN(0, 1)``
  follows the first-order Gauss-Markov (AR(1)) process ``x' = a x + sqrt(1 - a^2) w``,
  ``w ~ CN(0, 1)``, with ``a = J0(2 pi f_D T)`` and Doppler ``f_D = v f_c / c`` (one update
  per block of ``block_cycles`` cycles, ``T`` then the block's duration). Only the one-lag
  correlation is Jakes': at lag ``d`` updates the correlation is ``a^d`` (not ``J0`` at lag
  ``d``), and the power correlation ``a^(2d)``. Rician:
  ``h = sqrt(K/(K+1)) e^{j theta} + sqrt(1/(K+1)) x`` with a LOS phase ``theta`` drawn per
  episode. FDD: UL and DL processes independent; TDD: reciprocal (the DL uses the UL's ``x``,
  ``theta`` and ``S``; path loss still from its own distance).

Mobility (optional) moves each sensor and actuator in the annulus
``min_distance_m <= |p| <= cell_radius_m`` at speed ``v``: random direction (a new uniform
heading at exponential intervals of mean ``turn_interval_s``, reflected at the borders) or
random waypoint (straight to a uniform point of the annulus, then a new one).

Backends (``channel_model``): ``"gauss_markov"`` is all of the above; ``"tdl"`` keeps the
path loss, shadowing and mobility here and takes ``h`` from Sionna's TR 38.901 TDL model
(:mod:`sc3env.sionna_channel`, ``docs/channels.md``): the flat-fading tap sum, with Jakes'
correlation ``J0(2 pi f_D d T)`` at every lag ``d``.

Randomness is drawn in batches: :func:`draw_innovations` gives every cycle's normals and
uniforms for one env at once, and :func:`simulate` turns them into gains for all the cycles,
vectorized over envs, links and loops (the linear recursions loop over the cycles, exactly
and independently of the batch, so N envs reproduce N single envs bit for bit). Nothing
here depends on actions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.special

from sc3env.link import SPEED_OF_LIGHT_M_PER_S, path_loss_db_paper, path_loss_db_uma

__all__ = [
    "CHANNEL_MODELS",
    "TDL_PROFILES",
    "ChannelParams",
    "ChannelState",
    "TraceParts",
    "advance",
    "draw_innovations",
    "estimated_power",
    "initial_sizes",
    "initial_state",
    "initial_state_from",
    "large_scale_gain",
    "path_loss_db",
    "power_gain",
    "simulate",
    "small_scale_power",
    "stack_states",
    "step",
]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class ChannelParams:
    """Channel model of K loops; per-loop arrays have shape ``(K,)``, distances ``(2, K)``.

    Derived quantities are cached properties (the dataclass is frozen, so they cannot go
    stale)."""

    carrier_hz: np.ndarray
    distance_m: np.ndarray
    """Initial (without mobility: fixed) distances of the UL sensor and DL actuator, (2, K)."""
    cycle_s: np.ndarray
    path_loss_model: str = "paper"
    shadowing_std_db: float = 0.0
    shadowing_decorrelation_m: float = 50.0
    fading: str = "none"
    rician_k_db: float = 6.0
    speed_m_per_s: float = 0.0
    duplex: str = "fdd"
    block_cycles: int = 1
    mobility: str = "none"
    """``"none"``, ``"random_direction"`` or ``"random_waypoint"``."""
    cell_radius_m: float = 1500.0
    min_distance_m: float = 20.0
    turn_interval_s: float = 5.0
    channel_model: str = "gauss_markov"
    """Small-scale fading backend: ``"gauss_markov"`` (the AR(1) process above) or ``"tdl"``
    (Sionna's TR 38.901 TDL model, :mod:`sc3env.sionna_channel`; ``docs/channels.md``)."""
    tdl_profile: str = "A"
    """TR 38.901 TDL profile ``"A"`` .. ``"E"`` (``channel_model="tdl"``)."""
    delay_spread_s: float = 100e-9
    """RMS delay spread (s) the TDL profile's normalized tap delays are scaled by."""

    def __post_init__(self) -> None:
        for name in ("carrier_hz", "cycle_s"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.ndim != 1 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"{name} must be a 1-D array of finite numbers > 0")
            object.__setattr__(self, name, arr)
        d = np.asarray(self.distance_m, dtype=float)
        if d.shape != (2, self.carrier_hz.size) or np.any(d <= 0) or not np.all(np.isfinite(d)):
            raise ValueError(f"distance_m must be a (2, K) array of distances > 0, got {d.shape}")
        object.__setattr__(self, "distance_m", d)
        if self.cycle_s.shape != self.carrier_hz.shape:
            raise ValueError("cycle_s must have one entry per loop")
        if self.fading not in ("none", "rayleigh", "rician"):
            raise ValueError(f"fading must be 'none', 'rayleigh' or 'rician', got {self.fading!r}")
        if self.duplex not in ("fdd", "tdd"):
            raise ValueError(f"duplex must be 'fdd' or 'tdd', got {self.duplex!r}")
        if self.mobility not in ("none", "random_direction", "random_waypoint"):
            raise ValueError(
                "mobility must be 'none', 'random_direction' or 'random_waypoint', "
                f"got {self.mobility!r}"
            )
        if self.path_loss_model not in ("paper", "uma"):
            raise ValueError(
                f"path_loss_model must be 'paper' or 'uma', got {self.path_loss_model!r}"
            )
        if not (isinstance(self.block_cycles, int | np.integer) and self.block_cycles >= 1):
            raise ValueError(f"block_cycles must be an integer >= 1, got {self.block_cycles!r}")
        _check_backend(self)

    @classmethod
    def from_scenario(cls, scenario: object) -> ChannelParams:
        """The channel of a :class:`~sc3env.scenario.Scenario`."""
        s = scenario
        fields: dict[str, Any] = dict(
            carrier_hz=s.loop_array("carrier_hz"),
            distance_m=np.stack([s.loop_array("distance_ul_m"), s.loop_array("distance_dl_m")]),
            cycle_s=s.loop_array("cycle_s"),
            path_loss_model=s.path_loss_model,
            shadowing_std_db=float(s.shadowing_std_db),
            shadowing_decorrelation_m=float(s.shadowing_decorrelation_m),
            fading=s.fading,
            rician_k_db=float(s.rician_k_db),
            speed_m_per_s=float(s.speed_m_per_s),
            duplex=s.duplex,
            block_cycles=int(s.fading_block_cycles),
            mobility=s.mobility_model if s.mobility else "none",
            cell_radius_m=float(s.cell_radius_m),
            min_distance_m=float(s.min_distance_m),
            turn_interval_s=float(s.turn_interval_s),
        )
        fields.update(_backend_fields(s))  # the TDL profile sets the fading law and K
        return cls(**fields)

    # -- derived (properties, so that nothing goes stale) ---------------------------------
    @cached_property
    def n_loops(self) -> int:
        return int(self.carrier_hz.size)

    @cached_property
    def n_fading_links(self) -> int:
        """Independent small-scale/shadowing processes per loop: 2 (FDD) or 1 (TDD)."""
        return 2 if self.duplex == "fdd" else 1

    @cached_property
    def doppler_hz(self) -> np.ndarray:
        """Maximum Doppler shift ``f_D = v f_c / c`` (Hz), (K,)."""
        return self.speed_m_per_s * self.carrier_hz / SPEED_OF_LIGHT_M_PER_S

    @cached_property
    def fading_coefficient(self) -> np.ndarray:
        """Gauss-Markov coefficient ``J0(2 pi f_D T_block)`` per fading update, (K,)."""
        return scipy.special.j0(_TWO_PI * self.doppler_hz * self.cycle_s * self.block_cycles)

    @cached_property
    def cycle_fading_coefficient(self) -> np.ndarray:
        """Fading correlation per cycle, (K,): :attr:`fading_coefficient` when
        ``block_cycles = 1`` (then exact: lag ``d`` has ``a^d``); with block fading the
        process is not AR(1) per cycle and this is the geometric mean ``|a|^(1/block)``."""
        a = self.fading_coefficient
        if self.block_cycles == 1:
            return a
        return np.abs(a) ** (1.0 / self.block_cycles)

    @cached_property
    def shadowing_coefficient(self) -> np.ndarray:
        """Gudmundson coefficient ``exp(-v T / d_corr)`` per cycle (1 without mobility)."""
        if self.mobility == "none" or self.shadowing_std_db == 0.0:
            return np.ones(self.n_loops)
        return np.exp(-self.speed_m_per_s * self.cycle_s / self.shadowing_decorrelation_m)

    @cached_property
    def rician_k(self) -> float:
        return 10.0 ** (self.rician_k_db / 10.0)

    @cached_property
    def shadowing_varies(self) -> bool:
        return self.shadowing_std_db > 0.0 and bool(np.any(self.shadowing_coefficient < 1.0))

    @cached_property
    def innovation_sizes(self) -> tuple[int, int]:
        """Normals and uniforms drawn per cycle per env."""
        lk = self.n_fading_links * self.n_loops
        gm = self.fading != "none" and self.channel_model == "gauss_markov"  # TDL: own stream
        normals = (2 * lk if gm else 0) + (lk if self.shadowing_varies else 0)
        uniforms = 4 * self.n_loops if self.mobility != "none" else 0
        return normals, uniforms

    @cached_property
    def static_path_loss_db(self) -> np.ndarray:
        """Path loss at the initial distances (dB), (2, K)."""
        return path_loss_db(self.path_loss_model, self.carrier_hz, self.distance_m)


CHANNEL_MODELS = ("gauss_markov", "tdl")
TDL_PROFILES = ("A", "B", "C", "D", "E")
DELAY_SPREAD_RANGE_S = (1e-9, 10e-6)
"""TDL delay spreads accepted: TR 38.901 Table 7.7.3-1 spans 10 ns (very short) to 1000 ns
(very long); 1 ns .. 10 us leaves room either side."""


def _check_backend(p: ChannelParams) -> None:
    """Validate the small-scale backend's fields (ValueError naming the field)."""
    if p.channel_model not in CHANNEL_MODELS:
        raise ValueError(
            f"channel_model must be one of {list(CHANNEL_MODELS)}, got {p.channel_model!r}"
        )
    if p.tdl_profile not in TDL_PROFILES:
        raise ValueError(f"tdl_profile must be one of {list(TDL_PROFILES)}, got {p.tdl_profile!r}")
    lo, hi = DELAY_SPREAD_RANGE_S
    ds = p.delay_spread_s
    ok = isinstance(ds, int | float | np.integer | np.floating) and not isinstance(ds, bool)
    if not (ok and math.isfinite(ds) and lo <= ds <= hi):
        raise ValueError(f"delay_spread_s must be a number in [{lo:g}, {hi:g}] s, got {ds!r}")
    if p.channel_model == "tdl":
        if p.fading == "none":
            raise ValueError(
                "fading must be 'rayleigh' or 'rician' with channel_model='tdl' (the TDL "
                "backend is small-scale fading; its profile sets the law), got 'none'"
            )
        if p.block_cycles != 1:
            raise ValueError(
                f"fading_block_cycles must be 1 with channel_model='tdl', got {p.block_cycles!r}"
            )


def _backend_fields(s: Any) -> dict[str, Any]:
    """The backend's ChannelParams fields of a scenario. With ``"tdl"`` the profile sets the
    small-scale law: Rayleigh (A-C) or Rician with the tap sum's K factor (D, E)."""
    model = getattr(s, "channel_model", "gauss_markov")
    out: dict[str, Any] = {"channel_model": model}
    if model != "tdl":
        return out
    from sc3env.sionna_channel import tdl_profile  # lazily: needs the sionna extra

    out.update(tdl_profile=s.tdl_profile, delay_spread_s=float(s.delay_spread_s))
    if s.fading == "none" or int(s.fading_block_cycles) != 1:
        return out  # ChannelParams' validation says what is wrong
    prof = tdl_profile(s.tdl_profile, float(s.delay_spread_s))
    out["fading"] = "rician" if prof.los else "rayleigh"
    if prof.los:
        out["rician_k_db"] = 10.0 * math.log10(prof.rician_k)
    return out


def path_loss_db(model: str, carrier_hz: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """Path loss (dB) of ``model`` ("paper" or "uma"), broadcasting carrier over distances."""
    if model == "paper":
        return path_loss_db_paper(carrier_hz, distance_m)
    return path_loss_db_uma(carrier_hz, distance_m)


@dataclass(frozen=True, eq=False)
class ChannelState:
    """Channel state of a batch of envs; arrays lead with the batch shape ``B``.

    ``fading`` (complex, ``B + (L, K)``, ``L`` = 2 FDD / 1 TDD): the diffuse gain ``x``;
    ``los_phase`` (``B + (L, K)``); ``shadowing_db`` (``B + (L, K)``); ``position_m``
    (``B + (2, K, 2)``: UL sensor and DL actuator, xy); ``heading_rad`` (``B + (2, K)``);
    ``waypoint_m`` (``B + (2, K, 2)``); ``cycle`` (cycles since the initial state).
    """

    fading: np.ndarray
    los_phase: np.ndarray
    shadowing_db: np.ndarray
    position_m: np.ndarray
    heading_rad: np.ndarray
    waypoint_m: np.ndarray
    cycle: int = 0


def _annulus_points(params: ChannelParams, u_radius: np.ndarray, u_angle: np.ndarray):
    """Uniform points of the annulus ``[min_distance_m, cell_radius_m]`` from uniforms."""
    r0, r1 = params.min_distance_m, params.cell_radius_m
    r = np.sqrt(r0 * r0 + u_radius * (r1 * r1 - r0 * r0))
    ang = _TWO_PI * u_angle
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=-1)


def initial_sizes(params: ChannelParams) -> tuple[int, int]:
    """Normals and uniforms one env's initial state needs (:func:`initial_state_from`)."""
    lk = params.n_fading_links * params.n_loops
    return 3 * lk, lk + 8 * params.n_loops


def initial_state_from(
    params: ChannelParams, normals: np.ndarray, uniforms: np.ndarray
) -> ChannelState:
    """The stationary initial state from standard normals ``B + (n,)`` and uniforms
    ``B + (m,)`` (sizes from :func:`initial_sizes`), vectorized over the batch ``B``.

    Fading ``x ~ CN(0, 1)``, shadowing ``N(0, sigma_S^2)``, uniform LOS phases, positions
    at the configured distances in uniform directions, uniform headings and waypoints.
    """
    batch = normals.shape[:-1]
    nl, k = params.n_fading_links, params.n_loops
    lk = nl * k
    z = normals[..., : 2 * lk].reshape((*batch, nl, k, 2))
    fading = (z[..., 0] + 1j * z[..., 1]) * math.sqrt(0.5)
    shadowing = params.shadowing_std_db * normals[..., 2 * lk : 3 * lk].reshape((*batch, nl, k))
    los_phase = _TWO_PI * uniforms[..., :lk].reshape((*batch, nl, k))
    u = uniforms[..., lk:].reshape((*batch, 4, 2, k))
    ang = _TWO_PI * u[..., 0, :, :]
    position = params.distance_m[..., None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    heading = _TWO_PI * u[..., 1, :, :]
    waypoint = _annulus_points(params, u[..., 2, :, :], u[..., 3, :, :])
    return ChannelState(fading, los_phase, shadowing, position, heading, waypoint, 0)


def initial_state(params: ChannelParams, rng: np.random.Generator) -> ChannelState:
    """The stationary initial state of one env (no batch dims), drawn from ``rng``
    (one batch of normals, then one of uniforms)."""
    n_normal, n_uniform = initial_sizes(params)
    return initial_state_from(params, rng.standard_normal(n_normal), rng.random(n_uniform))


def stack_states(states: list[ChannelState]) -> ChannelState:
    """Stack single-env states into one batched state (batch shape ``(len(states),)``)."""
    cycles = {s.cycle for s in states}
    if len(cycles) != 1:
        raise ValueError("stacked channel states must be at the same cycle")
    return ChannelState(
        *(np.stack([getattr(s, f) for s in states]) for f in _ARRAY_FIELDS), cycle=cycles.pop()
    )


_ARRAY_FIELDS = ("fading", "los_phase", "shadowing_db", "position_m", "heading_rad", "waypoint_m")


def draw_innovations(
    params: ChannelParams, rng: np.random.Generator, n_cycles: int
) -> tuple[np.ndarray, np.ndarray]:
    """All the randomness of ``n_cycles`` cycles of one env, in two batched draws.

    Returns ``(normals (n_cycles, n_normal), uniforms (n_cycles, n_uniform))``, sizes from
    :attr:`ChannelParams.innovation_sizes`. Stack along axis 1 for a batch of envs.
    """
    nn, nu = params.innovation_sizes
    normals = rng.standard_normal((n_cycles, nn)) if nn else np.empty((n_cycles, 0))
    uniforms = rng.random((n_cycles, nu)) if nu else np.empty((n_cycles, 0))
    return normals, uniforms


_LFILTER_MAX_SERIES = 1024
"""Up to this many series (a single env has 16 for K = 4), :func:`_ar1` runs in
``scipy.signal.lfilter`` (one C loop per distinct coefficient); beyond, a numpy loop over
time vectorized over the series is faster. Both compute ``coef * y + drive`` in the same
two roundings, so they agree bit for bit (``tests/test_channel.py``)."""


def _ar1(x0: np.ndarray, coef: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """``y_t = coef y_{t-1} + drive_t`` for ``t = 1..C`` (time on axis 0) from ``y_0 = x0``;
    overwrites and returns ``drive`` (real, or complex with a real ``coef``).

    Every series is the exact sequential recursion (a multiplication, then an addition),
    whatever the batch around it, so a batch of envs reproduces single envs bit for bit.
    """
    if np.iscomplexobj(drive):  # the same recursion on the real and imaginary parts
        _ar1(x0.view(np.float64), np.repeat(coef, 2), drive.view(np.float64))
        return drive
    coef = np.ascontiguousarray(np.broadcast_to(coef, x0.shape))
    if x0.size <= _LFILTER_MAX_SERIES and drive.shape[0] > 4 and drive.flags.c_contiguous:
        return _ar1_lfilter(x0, coef, drive)
    return _ar1_loop(x0, coef, drive)


def _ar1_loop(x0: np.ndarray, coef: np.ndarray, drive: np.ndarray) -> np.ndarray:
    tmp = np.empty_like(x0)
    prev = x0
    for row in drive:
        np.multiply(prev, coef, out=tmp)
        np.add(row, tmp, out=row)
        prev = row
    return drive


_LINEAR_FILTER: list = []  # [f] once resolved: lfilter's C core, or scipy's public lfilter


def _linear_filter() -> Any:
    """``f(b, a, x, axis, zi) -> (y, zf)``: scipy's C core of ``lfilter`` (skipping its
    array-API wrapper, ~15 us a call) when present and exact on a probe, else ``lfilter``."""
    if not _LINEAR_FILTER:
        from scipy.signal import lfilter

        def public(b: Any, a: Any, x: Any, axis: int, zi: Any) -> Any:
            return lfilter(b, a, x, axis=axis, zi=zi)

        f = public
        try:
            from scipy.signal._sigtools import _linear_filter as core

            rng = np.random.default_rng(0)
            x = rng.standard_normal((3, 40))
            zi = rng.standard_normal((3, 1))
            b, a = np.array([1.0, 0.0]), np.array([1.0, -0.8])
            y, zf = core(b, a, x, -1, zi)
            ref, ref_zf = public(b, a, x, -1, zi)
            if np.array_equal(y, ref) and np.array_equal(zf, ref_zf):
                f = core
        except Exception:  # any trouble with the private core: the public API
            f = public
        _LINEAR_FILTER.append(f)
    return _LINEAR_FILTER[0]


def _ar1_lfilter(x0: np.ndarray, coef: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """:func:`_ar1` through ``lfilter(b=[1, 0], a=[1, -c])``, series by distinct ``c``.

    Its direct form II transposed computes ``y_t = z + 1 * x_t`` with ``z = 0 * x - (-c)
    y_{t-1}``, i.e. ``x_t + c y_{t-1}`` in the loop's roundings (products by 1 and 0 are
    exact; with ``zi = c y_0`` the first output is ``x_1 + c y_0``).
    """
    lfilt = _linear_filter()
    flat = drive.reshape(drive.shape[0], -1)
    cf = coef.reshape(-1)
    x0f = np.ascontiguousarray(x0).reshape(-1)
    values = np.unique(cf)
    b = np.array([1.0, 0.0])
    if values.size == 1:
        val = values[0]
        seg = np.ascontiguousarray(flat.T)
        y, _ = lfilt(b, np.array([1.0, -val]), seg, -1, (x0f * val)[:, None])
        flat[...] = y.T
        return drive
    for val in values:
        cols = np.flatnonzero(cf == val)
        seg = np.ascontiguousarray(flat[:, cols].T)
        y, _ = lfilt(b, np.array([1.0, -val]), seg, -1, (x0f[cols] * val)[:, None])
        flat[:, cols] = y.T
    return drive


def _mobility_walk(
    params: ChannelParams, state: ChannelState, uniforms: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions over ``C`` cycles, ``(C,) + B + (2, K, 2)``, and the final heading and
    waypoint. Sequential in time (reflections are nonlinear), vectorized over the rest."""
    c = uniforms.shape[0]
    batch = state.position_m.shape[:-3]
    u = uniforms.reshape((c, *batch, 2, 2, params.n_loops))  # (.., [u1, u2], endpoint, K)
    step_m = params.speed_m_per_s * params.cycle_s  # (K,)
    r0, r1 = params.min_distance_m, params.cell_radius_m
    pos = state.position_m
    heading = state.heading_rad
    waypoint = state.waypoint_m
    out = np.empty((c, *pos.shape))
    p_turn = -np.expm1(-params.cycle_s / params.turn_interval_s)  # (K,)
    for t in range(c):
        u1, u2 = u[t, ..., 0, :, :], u[t, ..., 1, :, :]
        if params.mobility == "random_direction":
            heading = np.where(u1 < p_turn, _TWO_PI * u2, heading)
            new = pos + step_m[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
            r = np.linalg.norm(new, axis=-1)
            # Reflect radially at the borders and turn back.
            outside = r > r1
            inside = r < r0
            factor = np.where(outside, (2.0 * r1 - r) / r, np.where(inside, (2.0 * r0 - r) / r, 1))
            new = new * np.clip(factor, 0.0, None)[..., None]
            heading = np.where(outside | inside, heading + math.pi, heading)
        else:  # random waypoint
            delta = waypoint - pos
            dist = np.linalg.norm(delta, axis=-1)
            arrive = dist <= step_m
            frac = np.where(arrive, 1.0, step_m / np.maximum(dist, 1e-300))
            new = pos + delta * frac[..., None]
            fresh = _annulus_points(params, u1, u2)
            waypoint = np.where(arrive[..., None], fresh, waypoint)
        pos = new
        out[t] = pos
    return out, heading, waypoint


@dataclass(frozen=True, eq=False)
class TraceParts:
    """The factors of a trace's gains ``g = large * |h|^2`` (for CSI models).

    ``large``: linear large-scale gain (path loss and shadowing), ``(C,) + B + (2, K)`` (a
    read-only broadcast view when it does not vary);
    ``fading``: the diffuse gain ``x``, ``(C,) + B + (L, K)`` (``None`` without fading);
    ``los_phase``: ``B + (L, K)`` (TDL LoS profiles: per cycle, ``(C,) + B + (L, K)``).
    """

    large: np.ndarray
    fading: np.ndarray | None
    los_phase: np.ndarray


def simulate(
    params: ChannelParams,
    state: ChannelState,
    normals: np.ndarray,
    uniforms: np.ndarray,
    *,
    parts: bool = False,
    fading_trace: np.ndarray | None = None,
    los_phase_trace: np.ndarray | None = None,
    out: np.ndarray | None = None,
    work: np.ndarray | None = None,
) -> tuple[ChannelState, np.ndarray] | tuple[ChannelState, np.ndarray, TraceParts]:
    """Advance ``C = normals.shape[0]`` cycles; returns the final state and the power gains
    of the ``C`` new cycles, ``(C,) + B + (2, K)`` (axis -2: UL, DL), and with
    ``parts=True`` also their :class:`TraceParts` (the gains are the same bits either way).

    ``channel_model="tdl"``: the small-scale fading is given, not simulated here:
    ``fading_trace`` (the diffuse gain ``x`` of the ``C`` cycles, ``(C,) + B + (L, K)``) and,
    for a LoS profile, ``los_phase_trace`` (same shape; the LoS phase moves with its
    Doppler), from :class:`sc3env.sionna_channel.TDLFading`.

    ``normals``/``uniforms`` are ``(C,) + B + (n,)`` (:func:`draw_innovations`, stacked on
    axis 1 for a batch). Cycle ``t`` of the result is the state after ``t + 1`` updates, the
    same as ``t + 1`` calls of :func:`advance` with the same innovations. ``out`` (float,
    ``(C,) + B + (2, K)``): where to write the gains (returned), instead of a new array;
    ``work`` (complex, ``(C,) + B + (L, K)``): where to build the fading trace (then the
    returned parts' ``fading`` is ``work``, valid until the caller reuses it; the state
    holds a copy of its last row).
    """
    c = normals.shape[0]
    batch = state.fading.shape[:-2]
    nl, k = params.n_fading_links, params.n_loops
    lk = nl * k
    col = 0
    fading = state.fading
    los_phase = state.los_phase
    if params.channel_model != "gauss_markov":
        if fading_trace is None or fading_trace.shape != (c, *state.fading.shape):
            raise ValueError(f"channel_model={params.channel_model!r} needs its fading_trace")
        fading = fading_trace[-1]
        if los_phase_trace is not None:
            los_phase = los_phase_trace
    elif fading_trace is not None or los_phase_trace is not None:
        raise ValueError("fading_trace / los_phase_trace are for channel_model='tdl' only")
    elif params.fading != "none":
        # Consecutive normal pairs are (re, im) of the CN(0, 1) innovation.
        w = normals[..., : 2 * lk]
        if w.strides[-1] != w.itemsize:
            w = np.ascontiguousarray(w)
        w = w.view(np.complex128)
        w = w.reshape((c, *batch, nl, k))
        col = 2 * lk
        rho = params.fading_coefficient
        gm = np.sqrt(0.5 * (1.0 - rho * rho))  # sqrt(1 - J0^2) times the CN(0, 1) scale
        if params.block_cycles == 1:
            # Cycle-major (a batch's draws are env-major): _ar1 steps over contiguous rows.
            # A transposing copy, then the product in place, beats a transposing product.
            if work is not None and work.shape == w.shape and work.dtype == complex:
                drive = work
            else:
                drive = np.empty(w.shape, dtype=complex)
            drive[...] = w
            fading_trace = _ar1(fading, rho, np.multiply(drive, gm, out=drive))
            fading = fading_trace[-1].copy() if drive is work else fading_trace[-1]
        else:
            # Updates on cycles whose index is a multiple of block_cycles (Gauss-Markov with
            # the block's J0 coefficient), held in between.
            cycles = state.cycle + 1 + np.arange(c)
            upd = np.flatnonzero(cycles % params.block_cycles == 0)
            if upd.size:
                ups = _ar1(fading, rho, w[upd] * gm)
                fading = ups[-1]
                idx = np.searchsorted(upd, np.arange(c), side="right")
                fading_trace = np.concatenate([state.fading[None], ups])[idx]
            else:
                fading_trace = np.broadcast_to(state.fading, (c, *state.fading.shape))
    shadow = state.shadowing_db
    if params.shadowing_varies:
        r = params.shadowing_coefficient
        v = normals[..., col : col + lk].reshape((c, *batch, nl, k))
        drive = np.empty(v.shape)
        drive[...] = v  # cycle-major, as the fading's drive
        np.multiply(params.shadowing_std_db * np.sqrt(1.0 - r * r), drive, out=drive)
        shadow_trace = _ar1(shadow, r, drive)
        shadow = shadow_trace[-1]
    else:
        shadow_trace = shadow  # static: broadcast over cycles inside _gain
    heading, waypoint = state.heading_rad, state.waypoint_m
    if params.mobility != "none":
        pos_trace, heading, waypoint = _mobility_walk(params, state, uniforms)
        dist = np.linalg.norm(pos_trace, axis=-1)
        pl = path_loss_db(params.path_loss_model, params.carrier_hz, dist)
        position = pos_trace[-1]
    else:
        pl = params.static_path_loss_db
        position = state.position_m
    shape = (c, *batch, 2, k)
    gains = _gain(params, pl, shadow_trace, fading_trace, los_phase, shape, out)
    los_last = los_phase if los_phase_trace is None else los_phase_trace[-1]
    new_state = ChannelState(fading, los_last, shadow, position, heading, waypoint, state.cycle + c)
    if not parts:
        return new_state, gains
    large = np.broadcast_to(_large(pl, shadow_trace), shape)  # a view: often static
    return new_state, gains, TraceParts(large, fading_trace, los_phase)


def _large(pl_db: np.ndarray, shadow_db: np.ndarray) -> np.ndarray:
    return np.exp(np.add(pl_db, shadow_db) * (-math.log(10.0) / 10.0))  # 10^(-dB/10)


def small_scale_power(
    params: ChannelParams, fading: np.ndarray, los_phase: np.ndarray
) -> np.ndarray:
    """``|h|^2`` from the diffuse gain ``x`` (Rayleigh: ``|x|^2``; Rician: with the LOS)."""
    return _small_scale_power(params, fading, los_phase)


def estimated_power(
    params: ChannelParams,
    large: np.ndarray,
    fading: np.ndarray,
    los_phase: np.ndarray,
    normals: np.ndarray,
    nmse: float,
) -> np.ndarray:
    """The power ``large |hhat|^2`` of an MMSE estimate of the diffuse gain ``x``.

    ``xhat = (1 - e) x + sqrt(e (1 - e)) z`` with ``z ~ CN(0, 1)`` from ``normals`` (pairs
    (re, im) on the last axis, ``fading.shape[:-2] + (2 L K,)``): then ``xhat ~ CN(0, 1 - e)``
    and the error ``x - xhat ~ CN(0, e)`` is independent of it (the MMSE estimate from a
    pilot at SNR ``(1 - e) / e``); the LOS part of a Rician link is known. ``large`` is
    ``fading.shape[:-2] + (2, K)``; TDD's single estimate serves both links.
    """
    z = np.ascontiguousarray(normals).view(np.complex128).reshape(fading.shape)
    xhat = (1.0 - nmse) * fading + math.sqrt(0.5 * nmse * (1.0 - nmse)) * z
    return large * _small_scale_power(params, xhat, los_phase)


def _state_path_loss(
    params: ChannelParams, state: ChannelState
) -> tuple[np.ndarray, tuple[int, ...]]:
    """The path loss (dB) at the state's positions, and the shape ``B + (2, K)`` of the
    state's gains."""
    if params.mobility != "none":
        pl = path_loss_db(
            params.path_loss_model, params.carrier_hz, np.linalg.norm(state.position_m, axis=-1)
        )
    else:
        pl = params.static_path_loss_db
    return pl, (*state.fading.shape[:-2], 2, params.n_loops)


def large_scale_gain(params: ChannelParams, state: ChannelState) -> np.ndarray:
    """Linear large-scale gains ``B + (2, K)`` (path loss and shadowing) of the state's cycle."""
    pl, shape = _state_path_loss(params, state)
    return np.ascontiguousarray(np.broadcast_to(_large(pl, state.shadowing_db), shape))


def _small_scale_power(params: ChannelParams, fading: np.ndarray, los_phase: np.ndarray):
    if params.fading == "rayleigh":
        power = np.abs(fading)
        return np.square(power, out=power)
    k = params.rician_k
    a = math.sqrt(k / (k + 1.0))
    b = math.sqrt(1.0 / (k + 1.0))
    re = a * np.cos(los_phase) + b * fading.real
    im = a * np.sin(los_phase) + b * fading.imag
    return re * re + im * im


def _gain(
    params: ChannelParams,
    pl_db: np.ndarray,
    shadow_db: np.ndarray,
    fading: np.ndarray | None,
    los_phase: np.ndarray,
    shape: tuple[int, ...],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Gains of ``shape`` (into ``out`` if given): the large-scale part at the (often
    smaller) broadcast shape of path loss and shadowing (TDD: ``L = 1`` broadcasts to both
    links), times the small-scale power."""
    large = np.exp(np.add(pl_db, shadow_db) * (-math.log(10.0) / 10.0))  # 10^(-dB/10)
    if out is None:
        out = np.empty(shape)
    if params.fading == "none":
        out[...] = large
        return out
    if params.fading == "rayleigh" and fading.shape == out.shape:
        # |x|^2 built in out itself: the same operations, no temporary of out's size.
        np.abs(fading, out=out)
        np.square(out, out=out)
        return np.multiply(large, out, out=out)
    return np.multiply(large, _small_scale_power(params, fading, los_phase), out=out)


def power_gain(params: ChannelParams, state: ChannelState) -> np.ndarray:
    """Linear power gains ``B + (2, K)`` (UL, DL) of the state's cycle."""
    pl, shape = _state_path_loss(params, state)
    return _gain(params, pl, state.shadowing_db, state.fading, state.los_phase, shape)


def advance(
    params: ChannelParams, state: ChannelState, normals: np.ndarray, uniforms: np.ndarray
) -> ChannelState:
    """One cycle with the given innovations (``B + (n,)`` each): the state out."""
    new, _ = simulate(params, state, normals[None], uniforms[None])
    return new


def step(params: ChannelParams, state: ChannelState, rng: np.random.Generator) -> ChannelState:
    """One cycle of one env (no batch dims): state + rng in, state out."""
    normals, uniforms = draw_innovations(params, rng, 1)
    return advance(params, state, normals[0], uniforms[0])
