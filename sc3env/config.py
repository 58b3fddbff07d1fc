"""Frozen, validated configuration of one SC³ loop (virtual user), units in field names."""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sc3env.control import Plant
from sc3env.link import (
    dbm_per_hz_to_w_per_hz,
    gain_from_path_loss_db,
    path_loss_db_paper,
    snr_coefficient_hz,
)

__all__ = ["LoopConfig", "loop_array"]


def loop_array(loops: Sequence[LoopConfig], field: str) -> np.ndarray:
    """``(K,)`` float array of one field (or derived property) of each loop: how every
    layer turns loop configurations into per-loop arrays (a fresh array on every call)."""
    # Schemes read the same fields of the same (cached, immutable) loop tuple every cycle,
    # and at K = 1024 the Python loop costs about 1 ms: remember the array per tuple. The
    # entry holds the tuple itself, so its id cannot be reused while the entry lives.
    if type(loops) is tuple:
        key = (id(loops), field)
        hit = _LOOP_ARRAYS.get(key)
        if hit is not None and hit[0] is loops:
            return hit[1].copy()
        arr = np.array([float(getattr(lp, field)) for lp in loops])
        if len(_LOOP_ARRAYS) >= _LOOP_ARRAYS_MAX:
            _LOOP_ARRAYS.clear()
        _LOOP_ARRAYS[key] = (loops, arr)
        return arr.copy()
    return np.array([float(getattr(lp, field)) for lp in loops])


_LOOP_ARRAYS: dict[tuple[int, str], tuple[tuple[LoopConfig, ...], np.ndarray]] = {}
_LOOP_ARRAYS_MAX = 1024


def _is_real(value: Any) -> bool:
    """A real number: Python or numpy ints/floats, never a bool (``True`` is not 1 s)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def _positive(name: str, value: float, hi: float = math.inf) -> None:
    if not (_is_real(value) and math.isfinite(value) and 0 < value <= hi):
        bound = "" if hi == math.inf else f" and <= {hi:g}"
        raise ValueError(f"{name} must be a finite number > 0{bound}, got {value!r}")


def _nonnegative(name: str, value: float) -> None:
    if not (_is_real(value) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


# Sane upper limits: far beyond any SC3 cell, but small enough that path loss, gains and
# times stay finite in float64 (1e160 m or 1e300 Hz would underflow the gain to 0).
_UPPER: dict[str, float] = {
    "bandwidth_hz": 1e12,
    "cpu_hz": 1e15,
    "power_ul_w": 1e6,
    "power_dl_w": 1e6,
    "distance_ul_m": 1e8,
    "distance_dl_m": 1e8,
    "cycle_s": 3600.0,
    "alpha_cycles_per_bit": 1e12,
}
CARRIER_RANGE_HZ = (1e6, 1e12)
"""Carrier frequencies accepted (1 MHz to 1 THz)."""


@dataclass(frozen=True)
class LoopConfig:
    """One SC³ loop: sensor -> UL -> computing center -> DL -> actuator (paper Section II).

    The control side enters the paper's bound (eq. (9)) only through four numbers:
    ``n_state``, ``log2_det_a`` and the two constants ``lqr_scale = n N(v) |det M|^(1/n)``
    and ``lqr_floor = tr(Sigma_v S)``. They are given directly (as the paper's simulation
    effectively does) or derived from a :class:`~sc3env.control.Plant` with
    :meth:`with_plant` / :meth:`from_plant`; when a plant is attached, validation checks that
    the four numbers agree with it, so an override cannot silently go stale.

    Radio quantities that follow from others (noise density in W/Hz, path-loss gains, the SNR
    coefficients ``c = P g / N0``) are properties, derived on access.
    """

    bandwidth_hz: float = 1e6
    """Available bandwidth ``B_max`` (Hz), shared by UL and DL (FDD)."""
    cpu_hz: float = 1e9
    """Maximum CPU frequency ``f_max`` at the computing center (cycles/s)."""
    power_ul_w: float = 0.1
    """Sensor transmit power ``P_umax`` (W)."""
    power_dl_w: float = 1.0
    """Computing-center transmit power ``P_dmax`` (W)."""
    noise_psd_dbm_per_hz: float = -174.0
    """Noise power spectral density ``N0`` (dBm/Hz)."""
    carrier_hz: float = 2e9
    """Carrier frequency ``f_c`` (Hz)."""
    distance_ul_m: float = 1000.0
    """Sensor-to-computing-center distance (m)."""
    distance_dl_m: float = 1000.0
    """Computing-center-to-actuator distance (m)."""
    cycle_s: float = 0.02
    """SC³ cycle ``T`` (s)."""
    rho: float = 0.01
    """Information-extraction ratio: task bits per raw UL bit, in (0, 1) (eq. (5))."""
    alpha_cycles_per_bit: float = 100.0
    """CPU cycles per raw UL bit (eq. (6))."""
    n_state: int = 100
    """Plant state dimension ``n``."""
    log2_det_a: float = 50.0
    """Intrinsic entropy rate ``log2|det A|`` (bits per cycle); stability needs ``D`` above it."""
    lqr_scale: float = 1.0
    """``n N(v) |det M|^(1/n)``: the numerator of the bound (eq. (9))."""
    lqr_floor: float = 1.0
    """``tr(Sigma_v S)``: the full-information cost, the bound's floor (eq. (9))."""
    plant: Plant | None = field(default=None, compare=False, repr=False)
    """Optional plant the four control numbers were derived from (checked for agreement)."""

    def __post_init__(self) -> None:
        # numpy scalars are numbers: store them as Python ones (JSON, hashing, repr).
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.integer | np.floating):
                object.__setattr__(self, f.name, v.item())
        for name, hi in _UPPER.items():
            _positive(name, getattr(self, name), hi)
        fc = self.carrier_hz
        lo, hi = CARRIER_RANGE_HZ
        if not (_is_real(fc) and math.isfinite(fc) and lo <= fc <= hi):
            raise ValueError(f"carrier_hz must be a number in [{lo:g}, {hi:g}] Hz, got {fc!r}")
        n0 = self.noise_psd_dbm_per_hz
        if not (_is_real(n0) and math.isfinite(n0) and -250.0 <= n0 <= 0.0):
            raise ValueError(f"noise_psd_dbm_per_hz must be in [-250, 0] dBm/Hz, got {n0!r}")
        if not (_is_real(self.rho) and 0.0 < self.rho < 1.0):
            raise ValueError(f"rho must be in the open interval (0, 1), got {self.rho!r}")
        if isinstance(self.n_state, bool) or not isinstance(self.n_state, int | np.integer):
            raise ValueError(f"n_state must be a positive integer, got {self.n_state!r}")
        if self.n_state < 1:
            raise ValueError(f"n_state must be a positive integer >= 1, got {self.n_state!r}")
        if not (_is_real(self.log2_det_a) and math.isfinite(self.log2_det_a)):
            raise ValueError(f"log2_det_a must be a finite number, got {self.log2_det_a!r}")
        _nonnegative("lqr_scale", self.lqr_scale)
        _nonnegative("lqr_floor", self.lqr_floor)
        # The ranges above keep these finite; check anyway, a NaN here would reach the times.
        for name, link in (("distance_ul_m", "ul"), ("distance_dl_m", "dl")):
            c = getattr(self, f"snr_coef_{link}_hz")
            if not (math.isfinite(c) and c > 0):
                raise ValueError(
                    f"{name}={getattr(self, name)!r} with carrier_hz={fc!r} gives a path gain "
                    f"that is not a finite positive number (SNR coefficient {c!r})"
                )
        if self.plant is not None:
            if not isinstance(self.plant, Plant):
                raise ValueError(f"plant must be a sc3env.Plant or None, got {type(self.plant)}")
            derived = _plant_numbers(self.plant)
            for name, value in derived.items():
                if not math.isclose(getattr(self, name), value, rel_tol=1e-9, abs_tol=1e-12):
                    raise ValueError(
                        f"{name}={getattr(self, name)!r} disagrees with the attached plant "
                        f"({value!r}); use with_plant() to derive it, or drop the plant"
                    )

    # -- constructors -------------------------------------------------------------------
    @classmethod
    def paper(cls, **overrides: Any) -> LoopConfig:
        """The paper's Section IV values; any field can be overridden by name.

        ``P_u = 0.1 W``, ``P_d = 1 W``, ``B_max = 1 MHz``, ``N0 = -174 dBm/Hz``,
        ``f_c = 2 GHz``, ``d = 1 km``, ``n = 100``, ``log2|det A| = 50``, ``Q = I``,
        ``R = 0``, ``Sigma_v = 0.01 I`` (so ``lqr_scale = lqr_floor = 1``), ``T = 20 ms``,
        ``f_max = 1 GHz``, ``alpha = 100`` cycles/bit, ``rho = 0.01``.
        """
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown LoopConfig field(s): {sorted(unknown)}")
        return cls(**overrides)

    @classmethod
    def from_plant(cls, plant: Plant, **fields: Any) -> LoopConfig:
        """A loop whose control numbers are derived from ``plant``."""
        return cls(**{**fields, **_plant_numbers(plant), "plant": plant})

    def with_plant(self, plant: Plant) -> LoopConfig:
        """This loop with its control numbers replaced by those of ``plant``."""
        return dataclasses.replace(self, **_plant_numbers(plant), plant=plant)

    def replace(self, **changes: Any) -> LoopConfig:
        """``dataclasses.replace`` with validation (and a clear error for unknown fields)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown LoopConfig field(s): {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-number fields (no plant matrices): what results files record."""
        return {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "plant"
        }

    # -- derived radio quantities ----------------------------------------------------------
    @property
    def noise_w_per_hz(self) -> float:
        return float(dbm_per_hz_to_w_per_hz(self.noise_psd_dbm_per_hz))

    @property
    def gain_ul(self) -> float:
        """UL linear power gain from the paper's path-loss model."""
        return float(
            gain_from_path_loss_db(path_loss_db_paper(self.carrier_hz, self.distance_ul_m))
        )

    @property
    def gain_dl(self) -> float:
        """DL linear power gain from the paper's path-loss model."""
        return float(
            gain_from_path_loss_db(path_loss_db_paper(self.carrier_hz, self.distance_dl_m))
        )

    @property
    def snr_coef_ul_hz(self) -> float:
        """``c_u = P_u g_u / N0`` (Hz): UL SNR over bandwidth ``B`` is ``c_u / B``."""
        return float(snr_coefficient_hz(self.power_ul_w, self.gain_ul, self.noise_w_per_hz))

    @property
    def snr_coef_dl_hz(self) -> float:
        """``c_d = P_d g_d / N0`` (Hz)."""
        return float(snr_coefficient_hz(self.power_dl_w, self.gain_dl, self.noise_w_per_hz))

    def snr_coefficients_hz(
        self,
        gain_ul: np.ndarray | float | None = None,
        gain_dl: np.ndarray | float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(c_u, c_d) = (P_u g_u / N0, P_d g_d / N0)`` (Hz) at full power, for given linear
        power gains (default: the path-loss gains). Arrays broadcast; gains must be > 0."""
        gains = []
        for name, g, default in (
            ("gain_ul", gain_ul, self.gain_ul),
            ("gain_dl", gain_dl, self.gain_dl),
        ):
            if g is None:
                gains.append(np.asarray(default))
                continue
            g = np.asarray(g, dtype=float)
            if not (np.all(np.isfinite(g)) and np.all(g > 0)):
                raise ValueError(f"{name} must be finite and > 0")
            gains.append(g)
        n0 = self.noise_w_per_hz
        return (
            snr_coefficient_hz(self.power_ul_w, gains[0], n0),
            snr_coefficient_hz(self.power_dl_w, gains[1], n0),
        )

    @property
    def noise_entropy_power(self) -> float:
        """``N(v)`` as implied by ``lqr_scale`` when no plant is attached (taking
        ``|det M|^(1/n) = 1``, as for the paper's plant); the plant's own value otherwise."""
        if self.plant is not None:
            return self.plant.noise_entropy_power
        return self.lqr_scale / self.n_state

    @property
    def det_m_root(self) -> float:
        """``|det M|^(1/n)``: the plant's value, or 1 when none is attached (see above)."""
        return self.plant.det_m_root if self.plant is not None else 1.0


def _plant_numbers(plant: Plant) -> dict[str, Any]:
    return {
        "n_state": plant.n_state,
        "log2_det_a": plant.log2_det_a,
        "lqr_scale": plant.lqr_scale,
        "lqr_floor": plant.lqr_floor,
    }
