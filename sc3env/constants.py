"""Per-loop constant arrays: one owner for the numbers every layer reads.

:class:`LoopConstants` turns a :class:`~sc3env.scenario.Scenario`'s loop configurations into
the arrays the step's pure functions, the joint solver, the schemes and the agents' maps use
(plant constants, radio SNR coefficients ``P/N0``, penalties), built once per scenario.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sc3env.config import loop_array
from sc3env.link import snr_coefficient_hz
from sc3env.scenario import Scenario

__all__ = ["LoopConstants"]


@dataclass(frozen=True, eq=False)
class LoopConstants:
    """Per-loop constant arrays ``(K,)`` (radio ones ``(2K,)``: UL then DL), built once.

    The parameters that the step's pure functions read; see :class:`LoopConfig` for the
    meaning of the fields.
    """

    n_state: np.ndarray
    log2_det_a: np.ndarray
    lqr_scale: np.ndarray
    lqr_floor: np.ndarray
    noise_entropy_power: np.ndarray
    det_m_root: np.ndarray
    rho: np.ndarray
    alpha_cycles_per_bit: np.ndarray
    cycle_s: np.ndarray
    cpu_hz: np.ndarray
    """The loops' own CPUs (per-loop mode) or an equal split of the pool (shared mode)."""
    snr_per_gain_hz: np.ndarray
    """``P / N0`` (Hz), (2K,): the SNR coefficient is ``c = g P / N0``."""
    penalty: np.ndarray
    """``unstable_penalty * lqr_scale``: the cap on a loop-cycle's excess cost."""
    bandwidth_hz: float
    cpu_pool_hz: float
    unstable_penalty: float

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> LoopConstants:
        loops = scenario.effective_loops
        arr = scenario.loop_array
        k = len(loops)
        power = np.concatenate([arr("power_ul_w"), arr("power_dl_w")])
        noise = loop_array(loops, "noise_w_per_hz")
        cpu = np.full(k, scenario.cpu_hz / k) if scenario.cpu_shared else arr("cpu_hz")
        scale = arr("lqr_scale")
        out = cls(
            n_state=arr("n_state"),
            log2_det_a=arr("log2_det_a"),
            lqr_scale=scale,
            lqr_floor=arr("lqr_floor"),
            noise_entropy_power=loop_array(loops, "noise_entropy_power"),
            det_m_root=loop_array(loops, "det_m_root"),
            rho=arr("rho"),
            alpha_cycles_per_bit=arr("alpha_cycles_per_bit"),
            cycle_s=arr("cycle_s"),
            cpu_hz=cpu,
            snr_per_gain_hz=snr_coefficient_hz(power, 1.0, np.concatenate([noise, noise])),
            penalty=scenario.unstable_penalty * scale,
            bandwidth_hz=float(scenario.bandwidth_hz),
            cpu_pool_hz=float(scenario.cpu_hz),
            unstable_penalty=float(scenario.unstable_penalty),
        )
        for name in out.__dataclass_fields__:
            val = getattr(out, name)
            if isinstance(val, np.ndarray):
                val.setflags(write=False)
        return out

    @property
    def n_loops(self) -> int:
        return int(self.n_state.size)
