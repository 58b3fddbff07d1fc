"""The observation codec: how a gain becomes an observed value, and back.

One owner for the normalization that the env applies to the gains it reports and that every
causal scheme and agent map inverts: ``x = clip((10 log10 g - c0) / GAIN_SPAN_DB, -1, 1)``
with ``c0 = gain_center_db(scenario)``, the mean nominal path gain of the scenario's links.
Also the static per-loop features of the observation.
"""

from __future__ import annotations

import numpy as np

from sc3env import channel as ch
from sc3env.constants import LoopConstants
from sc3env.scenario import Scenario

__all__ = [
    "GAIN_SPAN_DB",
    "MAX_CSI_DELAY",
    "STATIC_FEATURES",
    "decode_csi_age",
    "decode_gains",
    "encode_gains_db",
    "gain_center_db",
    "static_features",
]

GAIN_SPAN_DB = 50.0
"""Observed gains are ``clip((10 log10 g - center_db) / GAIN_SPAN_DB, -1, 1)``."""

MAX_CSI_DELAY = 16
"""Largest ``csi_delay`` (and ``csi_history``); the age feature is ``age / MAX_CSI_DELAY``."""

STATIC_FEATURES = (
    "log2_det_a / n_state",
    "log10(n_state) / 3",
    "log10(rho) / 4",
    "log10(alpha_cycles_per_bit) / 4",
    "log10(cycle_s / 1 ms) / 3",
    "log10(cpu_hz / 1 GHz) / 3",
    "log10(lqr_scale) / 3",
)
"""Static per-loop observation features, each clipped to [-1, 1] (``cpu_hz``: the loop's,
or the pool over K when shared; ``lqr_scale`` floored at 1e-3)."""


def gain_center_db(scenario: Scenario) -> float:
    """Centre of the observed-gain normalisation: the mean nominal path gain (dB) of the
    scenario's links (fixed when the env is built)."""
    params = ch.ChannelParams.from_scenario(scenario)
    return float(-np.mean(params.static_path_loss_db))


def encode_gains_db(seen_db: np.ndarray, center_db: float) -> np.ndarray:
    """Observed values of gains given in dB (``seen_db`` is overwritten and returned)."""
    seen = np.subtract(seen_db, center_db, out=seen_db)
    np.divide(seen, GAIN_SPAN_DB, out=seen)
    np.maximum(seen, -1.0, out=seen)
    np.minimum(seen, 1.0, out=seen)
    return seen


def decode_gains(x: np.ndarray, center_db: float) -> np.ndarray:
    """Linear gains of observed values ``x`` (the inverse of :func:`encode_gains_db` inside
    the clip range; a clipped value decodes to the clip edge)."""
    return 10.0 ** ((GAIN_SPAN_DB * np.asarray(x, dtype=float) + center_db) / 10.0)


def decode_csi_age(x: np.ndarray) -> np.ndarray:
    """CSI ages in whole cycles (float) of observed age features ``x`` (``age /
    MAX_CSI_DELAY``)."""
    return np.rint(np.asarray(x, dtype=np.float64) * MAX_CSI_DELAY)


def static_features(scenario: Scenario, consts: LoopConstants) -> np.ndarray:
    c = consts
    feats = np.stack(
        [
            c.log2_det_a / c.n_state,
            np.log10(c.n_state) / 3.0,
            np.log10(c.rho) / 4.0,
            np.log10(c.alpha_cycles_per_bit) / 4.0,
            np.log10(c.cycle_s / 1e-3) / 3.0,
            np.log10(c.cpu_hz / 1e9) / 3.0,
            np.log10(np.maximum(c.lqr_scale, 1e-3)) / 3.0,
        ]
    )
    return np.clip(feats, -1.0, 1.0).astype(np.float32).reshape(-1)
