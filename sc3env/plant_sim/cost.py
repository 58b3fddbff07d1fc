"""The env's ``simulated`` cost mode: :class:`SimulatedCostModel`, an ordinary ``CostModel``.

Registered in :data:`sc3env.scenario.COST_MODES` as
``"simulated": "sc3env.plant_sim.cost:SimulatedCostModel"`` (the name
``"sc3env.plant_sim:SimulatedCostModel"`` resolves to the same class).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sc3env.constants import LoopConstants
from sc3env.costs import CostModel
from sc3env.plant_sim.plants import isotropic_plant
from sc3env.plant_sim.simulator import SimulatedCost

__all__ = ["SimulatedCostModel"]


class SimulatedCostModel(CostModel):
    """:class:`~sc3env.plant_sim.SimulatedCost` behind the env's :class:`~sc3env.costs.CostModel`.

    * Plants: the env passes only the loops' constants, so each loop runs the isotropic plant
      with its numbers (:func:`~sc3env.plant_sim.isotropic_plant`: ``A = 2^(a/n) I``,
      ``B = Q = I``, ``R = 0``, ``Sigma_v = (lqr_floor / n) I``), which needs
      ``lqr_scale == lqr_floor`` (true of the presets); code ``"auto"``.
    * :meth:`reset` gets one generator per env: each env draws from its own, so a batch of
      envs reproduces the single envs.
    * :meth:`step` returns the cycle's excess as ``e^T A^T M A e``
      (:attr:`~sc3env.plant_sim.SimulatedCost.error_cost`: finite, ``>= 0``, the same long-run
      mean as ``cost - tr(Sigma S)`` without the process-noise term), capped at the env's
      penalty; a diverged loop costs the penalty. ``info``: ``sim_cost`` (the raw
      ``u^T R u + x'^T Q x'``), ``sim_bits_used``, ``sim_diverged``.
    * Observation feature: ``log(tr(P) / tr(Sigma_v))`` of the decoder's prior covariance
      (:meth:`~sc3env.plant_sim.SimulatedCost.prior_trace`), scaled by
      ``log(1 + unstable_penalty)`` to ``[-1, 1]``.
    """

    obs_features = 1

    def __init__(self, consts: LoopConstants, batch: tuple[int, ...]) -> None:
        super().__init__(consts, batch)
        plants = []
        for k, (n, a, scale, floor) in enumerate(
            zip(consts.n_state, consts.log2_det_a, consts.lqr_scale, consts.lqr_floor, strict=True)
        ):
            if not (floor > 0 and math.isclose(scale, floor, rel_tol=1e-9)):
                raise ValueError(
                    f"cost_mode='simulated': loop {k} needs lqr_scale == lqr_floor > 0 "
                    f"(got {scale!r}, {floor!r}) to define its plant"
                )
            plants.append(isotropic_plant(int(n), float(a), float(floor) / int(n)))
        self.sim = SimulatedCost(plants, 0, batch_shape=batch)
        self._cap = np.broadcast_to(np.asarray(consts.penalty, float), self.sim.shape)
        self._log_span = math.log1p(consts.unstable_penalty)
        self._tr_sigma = np.array([float(np.trace(p.sigma_v)) for p in plants])

    def reset(self, rngs: Sequence[np.random.Generator]) -> None:
        self.sim.reset(list(rngs) if self.batch else rngs[0])
        self.info = {}

    def step(self, task_bits: np.ndarray) -> np.ndarray:
        cost = self.sim.step(task_bits)
        err = self.sim.error_cost
        dead = self.sim.diverged
        excess = np.where(dead, self._cap, np.minimum(err, self._cap))
        self.info = {
            "sim_cost": cost,
            "sim_bits_used": self.sim.bits_used,
            "sim_diverged": dead,
        }
        return excess

    def observe(self) -> np.ndarray:
        x = np.log(self.sim.prior_trace() / self._tr_sigma) * (2.0 / self._log_span) - 1.0
        return np.clip(x, -1.0, 1.0).astype(np.float32)
