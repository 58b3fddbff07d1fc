"""The env's action map (docs/CONTRACTS.md) and its exact inverse, pure numpy.

An action is a float32 vector in ``[-1, 1]`` (leading batch dims allowed) laid out as

    [a_share (K), a_ul (K), a_cpu (K, only if the CPU is shared),
     a_time (3K, only if time_control="action"; loop-major (ul, comp, dl))]

and maps, in float64, to

* loop shares ``w = softmax(KAPPA_SHARE a_share)`` of the cell bandwidth ``B``;
* UL fractions ``phi = sigmoid(KAPPA_UL a_ul)``: ``B_u = B w phi``, ``B_d = B w (1 - phi)``
  (the whole cell bandwidth is always allocated);
* CPU ``f = f_max softmax(KAPPA_CPU a_cpu)`` (shared pool);
* times ``(t_u, t_c, t_d) = T_k softmax(KAPPA_TIME a_time[k])``.

Reachable values (the scalings make shares from near 0 to near 1 reachable; a plain
softmax of values in [-1, 1] would span only a factor e^2):

* loop share: ``[1 / (1 + (K-1) e^(2 KAPPA_SHARE)), 1 / (1 + (K-1) e^(-2 KAPPA_SHARE))]``,
  i.e. ``w >= e^-5 / (e^-5 + (K-1) e^5) = e^-10 / (e^-10 + K - 1)`` (K = 4: 1.5e-5;
  K = 16: 3.1e-6), and any two shares within a factor ``e^10 = 22026`` of each other;
* UL fraction: ``[sigmoid(-6), sigmoid(6)] = [0.00247, 0.99753]``;
* CPU share: as the loop share with ``KAPPA_CPU``;
* time fraction of each of the 3 slots: ``[1 / (1 + 2 e^10), 1 / (1 + 2 e^-10)] =
  [2.3e-5, 0.99991]``.

:func:`allocation_to_action` inverts the map; targets inside the reachable set come back
to about 5e-7 relative after the float32 round trip (the shift of each softmax is chosen
to centre the logits, minimising ``max |a|`` and so the float32 rounding); targets outside
clip to the nearest reachable value (shares below the reachable floor are raised to it,
UL fractions clip to the interval).
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "KAPPA_CPU",
    "KAPPA_SHARE",
    "KAPPA_TIME",
    "KAPPA_UL",
    "action_size",
    "action_slices",
    "action_to_allocation",
    "allocation_to_action",
    "as_action_array",
    "bandwidth_map",
    "reachable_ranges",
    "softmax",
]

KAPPA_SHARE = 5.0
"""Loop-share softmax scale: shares within a factor e^10 of each other are reachable."""
KAPPA_UL = 6.0
"""UL-fraction sigmoid scale: fractions in [sigmoid(-6), sigmoid(6)] are reachable."""
KAPPA_CPU = 5.0
"""CPU-share softmax scale (shared computing center)."""
KAPPA_TIME = 5.0
"""Time-share softmax scale (time_control="action")."""


def action_size(
    n_loops: int, *, cpu_shared: bool = False, time_control: str = "closed_form"
) -> int:
    """Length of the action vector."""
    return n_loops * (2 + int(cpu_shared) + (3 if time_control == "action" else 0))


def action_slices(
    n_loops: int, *, cpu_shared: bool = False, time_control: str = "closed_form"
) -> dict[str, slice]:
    """Where each part sits: keys ``share``, ``ul``, and ``cpu``/``time`` when present."""
    k = n_loops
    out = {"share": slice(0, k), "ul": slice(k, 2 * k)}
    end = 2 * k
    if cpu_shared:
        out["cpu"] = slice(end, end + k)
        end += k
    if time_control == "action":
        out["time"] = slice(end, end + 3 * k)
    return out


def reachable_ranges(n_loops: int) -> dict[str, tuple[float, float]]:
    """Smallest and largest reachable loop share, UL fraction, CPU share and time fraction."""
    k = n_loops

    def share(kappa: float, m: int) -> tuple[float, float]:
        if m == 1:
            return 1.0, 1.0
        return 1.0 / (1.0 + (m - 1) * np.exp(2 * kappa)), 1.0 / (1.0 + (m - 1) * np.exp(-2 * kappa))

    sig = 1.0 / (1.0 + np.exp(-KAPPA_UL))
    return {
        "loop_share": share(KAPPA_SHARE, k),
        "ul_fraction": (1.0 - sig, sig),
        "cpu_share": share(KAPPA_CPU, k),
        "time_fraction": share(KAPPA_TIME, 3),
    }


def bandwidth_map(
    a_share: np.ndarray, a_ul: np.ndarray, bandwidth_hz: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(B_u, B_d)`` from clipped float64 logits (the env's step uses the same sequence).

    ``u = e^(KAPPA_SHARE a_share)``, ``v = e^(-KAPPA_UL a_ul)``, ``w = u / sum u``,
    ``B_u = B w / (1 + v)`` (``= B w phi``), ``B_d = B_u v`` (``= B w (1 - phi)``, accurate
    for ``phi`` near 1). With ``|a| <= 1`` no exponent leaves ``[-6, 6]``: no shift needed.
    """
    u = np.exp(KAPPA_SHARE * a_share)
    v = np.exp(-KAPPA_UL * a_ul)
    w = u / np.add.reduce(u, axis=-1, keepdims=True)
    b_u = (w * bandwidth_hz) / (1.0 + v)
    return b_u, b_u * v


def softmax(x: np.ndarray) -> np.ndarray:
    """Softmax over the last axis (shifted by the row maximum)."""
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def as_action_array(action: Any) -> np.ndarray:
    """``action`` as a float64 array, refusing what is not an array of real numbers.

    ``np.asarray(x, dtype=float)`` would silently drop the imaginary part of a complex
    action, parse numeric strings (``"0.5"``), take booleans as 0/1, and raise ``TypeError``
    for a dict: each is a caller's bug, so each raises ``ValueError`` here, naming the type.
    """
    if isinstance(action, Mapping | str | bytes) or action is None:
        raise ValueError(f"action must be an array of real numbers, got a {type(action).__name__}")
    try:
        a = np.asarray(action)
    except (TypeError, ValueError) as err:  # ragged nesting and the like
        raise ValueError(f"action must be an array of real numbers ({err})") from None
    if a.dtype.kind == "O":  # mixed Python objects: numbers only
        flat = a.ravel().tolist()
        if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in flat):
            bad = next(v for v in flat if not isinstance(v, numbers.Real) or isinstance(v, bool))
            raise ValueError(f"action must hold real numbers, got {type(bad).__name__} {bad!r}")
        a = a.astype(np.float64)
    elif a.dtype.kind not in "iuf":
        raise ValueError(f"action must hold real numbers, got dtype {a.dtype} ({a.dtype.kind})")
    return a.astype(np.float64, copy=False)


def _check(action: np.ndarray | list, size: int) -> np.ndarray:
    a = as_action_array(action)
    if a.ndim == 0 or a.shape[-1] != size:
        raise ValueError(f"action must have last dimension {size}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("action must be finite (got NaN or inf)")
    return np.clip(a, -1.0, 1.0)


def action_to_allocation(
    action: np.ndarray,
    *,
    n_loops: int,
    bandwidth_hz: float,
    cpu_hz: float | np.ndarray | None = None,
    cpu_shared: bool = False,
    time_control: str = "closed_form",
    cycle_s: float | np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Map an action (``(..., n)``, values clipped to [-1, 1]) to per-loop allocations.

    Arguments:
        n_loops: K.
        bandwidth_hz: the cell bandwidth ``B``.
        cpu_hz: with ``cpu_shared`` the pool ``f_max``; otherwise per-loop CPUs (echoed).
        cpu_shared: whether the action carries CPU logits.
        time_control: ``"action"`` if it carries time logits.
        cycle_s: per-loop cycles; with time logits gives the times in seconds.

    Returns ``(..., K)`` arrays: ``share``, ``ul_fraction``, ``bandwidth_ul_hz``,
    ``bandwidth_dl_hz``; ``cpu_hz`` (when known), ``cpu_share`` (shared); with time logits
    ``time_fractions`` (``(..., K, 3)``) and, given ``cycle_s``, ``time_ul_s``,
    ``time_comp_s``, ``time_dl_s``. Raises ``ValueError`` for a wrong size or NaN/inf.
    """
    sl = action_slices(n_loops, cpu_shared=cpu_shared, time_control=time_control)
    a = _check(action, action_size(n_loops, cpu_shared=cpu_shared, time_control=time_control))
    b_u, b_d = bandwidth_map(a[..., sl["share"]], a[..., sl["ul"]], bandwidth_hz)
    share = softmax(KAPPA_SHARE * a[..., sl["share"]])
    out = {
        "share": share,
        "ul_fraction": 1.0 / (1.0 + np.exp(-KAPPA_UL * a[..., sl["ul"]])),
        "bandwidth_ul_hz": b_u,
        "bandwidth_dl_hz": b_d,
    }
    if cpu_shared:
        if cpu_hz is None:
            raise ValueError("cpu_hz (the shared pool) is required when cpu_shared=True")
        cpu_share = softmax(KAPPA_CPU * a[..., sl["cpu"]])
        out["cpu_share"] = cpu_share
        out["cpu_hz"] = cpu_share * np.asarray(cpu_hz, dtype=float)
    elif cpu_hz is not None:
        out["cpu_hz"] = np.broadcast_to(np.asarray(cpu_hz, dtype=float), b_u.shape).copy()
    if time_control == "action":
        logits = a[..., sl["time"]].reshape((*a.shape[:-1], n_loops, 3))
        frac = softmax(KAPPA_TIME * logits)
        out["time_fractions"] = frac
        if cycle_s is not None:
            t = np.asarray(cycle_s, dtype=float)
            out["time_ul_s"] = t * frac[..., 0]
            out["time_comp_s"] = t * frac[..., 1]
            out["time_dl_s"] = t * frac[..., 2]
    return out


def _softmax_logits(weights: np.ndarray, kappa: float, name: str) -> np.ndarray:
    """Logits ``a`` in [-1, 1] with ``softmax(kappa a)`` proportional to ``weights``.

    Shares below the reachable floor (``max / e^(2 kappa)``) are raised to it; the shift is
    chosen to centre the logits (minimal ``max |a|``, hence minimal float32 rounding).
    """
    p = np.asarray(weights, dtype=float)
    if not np.all(np.isfinite(p)) or np.any(p < 0):
        raise ValueError(f"{name} must be finite and >= 0")
    if np.any(p.max(axis=-1) <= 0):
        raise ValueError(f"{name} must have a positive entry in every row")
    with np.errstate(divide="ignore"):
        lp = np.log(p)
    hi = lp.max(axis=-1, keepdims=True)
    lp = np.maximum(lp, hi - 2.0 * kappa)
    lo = lp.min(axis=-1, keepdims=True)
    return np.clip((lp - 0.5 * (hi + lo)) / kappa, -1.0, 1.0)


def allocation_to_action(
    bandwidth_ul_hz: np.ndarray,
    bandwidth_dl_hz: np.ndarray,
    *,
    cpu_hz: np.ndarray | None = None,
    time_fractions: np.ndarray | None = None,
) -> np.ndarray:
    """The float32 action that realises the given per-loop allocation (``(..., K)`` arrays).

    Loop shares are ``(B_u + B_d) / sum_k (B_u + B_d)`` (the map always hands out the whole
    cell bandwidth, so a scheme that leaves some unused gets it spread proportionally);
    UL fractions ``B_u / (B_u + B_d)``. ``cpu_hz`` (shared pool) adds the CPU logits and
    ``time_fractions`` (``(..., K, 3)``: UL, compute, DL; times in seconds also work, each
    loop is normalised) the time logits, in the layout of :func:`action_slices`.
    """
    b_u = np.asarray(bandwidth_ul_hz, dtype=float)
    b_d = np.asarray(bandwidth_dl_hz, dtype=float)
    if b_u.shape != b_d.shape or b_u.ndim == 0:
        raise ValueError(
            f"bandwidth_ul_hz and bandwidth_dl_hz must have the same shape (..., K), got "
            f"{b_u.shape} and {b_d.shape}"
        )
    if not (np.all(np.isfinite(b_u)) and np.all(np.isfinite(b_d))):
        raise ValueError("bandwidths must be finite")
    if np.any(b_u < 0) or np.any(b_d < 0):
        raise ValueError("bandwidths must be >= 0")
    total = b_u + b_d
    parts = [_softmax_logits(total, KAPPA_SHARE, "bandwidth_ul_hz + bandwidth_dl_hz")]
    with np.errstate(divide="ignore", invalid="ignore"):
        logit = np.log(b_u) - np.log(b_d)
    logit = np.where(total > 0, logit, 0.0)  # an empty loop: any fraction (take 1/2)
    parts.append(np.clip(np.nan_to_num(logit / KAPPA_UL, posinf=1.0, neginf=-1.0), -1.0, 1.0))
    if cpu_hz is not None:
        f = np.broadcast_to(np.asarray(cpu_hz, dtype=float), b_u.shape)
        parts.append(_softmax_logits(f, KAPPA_CPU, "cpu_hz"))
    if time_fractions is not None:
        tf = np.asarray(time_fractions, dtype=float)
        if tf.shape != (*b_u.shape, 3):
            raise ValueError(f"time_fractions must have shape {(*b_u.shape, 3)}, got {tf.shape}")
        parts.append(
            _softmax_logits(tf, KAPPA_TIME, "time_fractions").reshape((*b_u.shape[:-1], -1))
        )
    return np.clip(np.concatenate(parts, axis=-1).astype(np.float32), -1.0, 1.0)
