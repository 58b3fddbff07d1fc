"""Radio links: noise, path loss and the Shannon rate (paper eq. (4)), numpy over arrays.

A link is summarized by ``c = P g / N0`` (hertz): transmit power times linear power gain over
the noise density. The rate over bandwidth ``B`` is then ``R(B) = B log2(1 + c / B)``,
concave and increasing in ``B`` with limit ``c / ln 2`` as ``B -> inf``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "dbm_per_hz_to_w_per_hz",
    "gain_from_path_loss_db",
    "path_loss_db_paper",
    "path_loss_db_uma",
    "rate_bps",
    "rate_derivatives",
    "snr_coefficient_hz",
]

_LN2 = float(np.log(2.0))
SPEED_OF_LIGHT_M_PER_S = 299_792_458.0


def dbm_per_hz_to_w_per_hz(psd_dbm_per_hz: np.ndarray | float) -> np.ndarray:
    """-174 dBm/Hz -> 10^(-20.4) W/Hz."""
    return np.power(10.0, (np.asarray(psd_dbm_per_hz, dtype=float) - 30.0) / 10.0)


def path_loss_db_paper(
    carrier_hz: np.ndarray | float, distance_m: np.ndarray | float
) -> np.ndarray:
    """The paper's free-space-like model (Section IV, ref. [refd]):
    ``PL = 32.4 + 20 log10(f_c / MHz) + 20 log10(d / km)`` dB."""
    f_mhz = np.asarray(carrier_hz, dtype=float) / 1e6
    d_km = np.asarray(distance_m, dtype=float) / 1e3
    return 32.4 + 20.0 * np.log10(f_mhz) + 20.0 * np.log10(d_km)


def path_loss_db_uma(
    carrier_hz: np.ndarray | float,
    distance_m: np.ndarray | float,
    *,
    los: bool = False,
    height_bs_m: float = 25.0,
    height_ut_m: float = 1.5,
) -> np.ndarray:
    """3GPP TR 38.901 (v17) Table 7.4.1-1, Urban Macro (UMa), 3-D distance ``d`` in metres.

    LOS: ``PL1 = 28 + 22 log10 d + 20 log10 f_c[GHz]`` below the breakpoint
    ``d_BP = 4 h_BS' h_UT' f_c / c`` (effective heights, ``h_E = 1 m``), and
    ``PL2 = 28 + 40 log10 d + 20 log10 f_c - 9 log10(d_BP^2 + (h_BS - h_UT)^2)`` beyond it.
    NLOS: ``max(PL_LOS, 13.54 + 39.08 log10 d + 20 log10 f_c - 0.6 (h_UT - 1.5))``.
    Distances below 10 m are clamped to 10 m (the model's validity range starts there).
    """
    d = np.maximum(np.asarray(distance_m, dtype=float), 10.0)
    fc_ghz = np.asarray(carrier_hz, dtype=float) / 1e9
    d_bp = (
        4.0
        * (height_bs_m - 1.0)
        * (height_ut_m - 1.0)
        * np.asarray(carrier_hz)
        / (SPEED_OF_LIGHT_M_PER_S)
    )
    pl1 = 28.0 + 22.0 * np.log10(d) + 20.0 * np.log10(fc_ghz)
    pl2 = (
        28.0
        + 40.0 * np.log10(d)
        + 20.0 * np.log10(fc_ghz)
        - 9.0 * np.log10(d_bp**2 + (height_bs_m - height_ut_m) ** 2)
    )
    pl_los = np.where(d <= d_bp, pl1, pl2)
    if los:
        return pl_los
    pl_nlos = 13.54 + 39.08 * np.log10(d) + 20.0 * np.log10(fc_ghz) - 0.6 * (height_ut_m - 1.5)
    return np.maximum(pl_los, pl_nlos)


def gain_from_path_loss_db(path_loss_db: np.ndarray | float) -> np.ndarray:
    """Linear power gain ``|h|^2 = 10^(-PL/10)``."""
    return np.power(10.0, -np.asarray(path_loss_db, dtype=float) / 10.0)


def snr_coefficient_hz(
    power_w: np.ndarray | float, gain: np.ndarray | float, noise_w_per_hz: np.ndarray | float
) -> np.ndarray:
    """``c = P |h|^2 / N0`` in hertz: the SNR is ``c / B`` over bandwidth ``B``.

    The one formula for ``c``, evaluated as ``|h|^2 (P / N0)``: the env multiplies each
    cycle's gains by the fixed factor ``P / N0`` (:attr:`sc3env.constants.LoopConstants.
    snr_per_gain_hz`, this at ``|h|^2 = 1``), and the solvers and schemes call this, so every
    layer sees the same ``c`` to the bit."""
    return np.asarray(gain, dtype=float) * (
        np.asarray(power_w, dtype=float) / np.asarray(noise_w_per_hz, dtype=float)
    )


def rate_bps(bandwidth_hz: np.ndarray | float, c_hz: np.ndarray | float) -> np.ndarray:
    """Shannon rate ``R(B) = B log2(1 + c/B)`` in bit/s (paper eq. (4)); ``R(0) = 0``.

    Written ``B log1p(c/B) / ln 2`` so that it stays accurate at high bandwidth (low SNR).
    """
    b = np.asarray(bandwidth_hz, dtype=float)
    c = np.asarray(c_hz, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = b * np.log1p(c / b) / _LN2
    return np.where(b > 0, r, 0.0)


def rate_derivatives(
    bandwidth_hz: np.ndarray | float, c_hz: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R, R', R'')`` with respect to bandwidth, for ``B > 0``.

    ``R'(B) = log2(1 + c/B) - c / ((B + c) ln 2) > 0`` and
    ``R''(B) = -c^2 / (B (B + c)^2 ln 2) < 0`` (concavity).
    """
    b = np.asarray(bandwidth_hz, dtype=float)
    c = np.asarray(c_hz, dtype=float)
    lg = np.log1p(c / b)
    r = b * lg / _LN2
    r1 = (lg - c / (b + c)) / _LN2
    r2 = -(c * c) / (b * (b + c) ** 2) / _LN2
    return r, r1, r2
