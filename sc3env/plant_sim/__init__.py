"""Simulated quantized control loops: a real code-controller measured against the paper's bound.

The paper's LQR cost (eq. (9)) is a *lower bound* from rate-cost theory (Kostina & Hassibi,
"Rate-cost tradeoffs in control", IEEE TAC 2019):

    l(D) = n N(v) |det M|^(1/n) / (2^(2 (D - log2|det A|)/n) - 1) + tr(Sigma_v S).

This package runs actual loops behind it, so that the bound can be checked and its gap
measured. Each loop is ``x_{i+1} = A x_i + B u_i + v_i`` with ``v_i ~ N(0, Sigma_v)``, and
each cycle ``i`` the sensor may send at most ``D_i`` bits (the cycle's task bits) to the
actuator.

Modules, bottom up:

* :mod:`~sc3env.plant_sim.plants`: the plant models (the paper's isotropic plant, scalar,
  diagonal and random plants, the plant behind a ``LoopConfig``).
* :mod:`~sc3env.plant_sim.quantizers`: scalar quantizers of a Gaussian, their operational
  rate-distortion curves and the bit allocation (reverse water-filling) on them.
* :mod:`~sc3env.plant_sim.codes`: the codes (``"ecsq"``, ``"ecdq"``, ``"fixed"``, ``"auto"``),
  their entropy coder, rate control and refinement layer, within ``D_i`` bits every cycle.
* :mod:`~sc3env.plant_sim.simulator`: :class:`SimulatedCost`, the closed-loop simulation
  (prediction, transform, code, certainty-equivalent LQR), vectorized over loops and replicas.
* :mod:`~sc3env.plant_sim.cost`: :class:`SimulatedCostModel`, the env's ``simulated`` cost mode.
"""

from sc3env.plant_sim.codes import (
    AUTO_ENTROPY_MIN_DIM,
    CODES,
    STEPS_PER_SD,
    ZOOM,
    auto_min_rate,
    resolve_code,
)
from sc3env.plant_sim.cost import SimulatedCostModel
from sc3env.plant_sim.plants import (
    diagonal_plant,
    isotropic_plant,
    plant_from_loop,
    random_plant,
    scalar_plant,
)
from sc3env.plant_sim.quantizers import MAX_BITS_PER_DIM
from sc3env.plant_sim.simulator import SimulatedCost

__all__ = [
    "AUTO_ENTROPY_MIN_DIM",
    "CODES",
    "MAX_BITS_PER_DIM",
    "STEPS_PER_SD",
    "ZOOM",
    "SimulatedCost",
    "SimulatedCostModel",
    "auto_min_rate",
    "diagonal_plant",
    "isotropic_plant",
    "plant_from_loop",
    "random_plant",
    "resolve_code",
    "scalar_plant",
]
