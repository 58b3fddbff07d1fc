"""Causal MPC: receding-horizon planning on predicted channels (dynamic cost mode).

:class:`~baselines.sequential.MPC` plans over the next ``H`` cycles with the true future
channel (privileged, non-causal). :class:`PredictiveMPC` is its deployable twin: it reads
only the observation and the scenario's static configuration, like every scheme of
:mod:`baselines.causal`. Each cycle it

1. decodes the loops' entropy state from the observation (the dynamic mode's feature) and
   the observed gains, ``d`` cycles old (``csi_delay``);
2. predicts the gains of the next ``H`` cycles by the MMSE predictor of
   :class:`~baselines.causal.Predictive` at lags ``d, d + 1, ..., d + H - 1`` (for the
   Gauss-Markov fading ``E[g_{t+j} | x] = L (a^(2(d+j)) x / L + 1 - a^(2(d+j)))``: the
   prediction relaxes toward the mean power as the lag grows), with the statistics
   ``"estimated"`` online or ``"known"``;
3. solves the convex sequential program of :mod:`baselines.sequential` over that window
   (certainty equivalence over the horizon: the predicted gains stand in for the future
   ones) and plays the first cycle's allocation.

With ``H = 1`` it is :class:`~baselines.causal.Predictive`'s myopic allocation for the
served loops (the convex program gives no loop up). Near the episode's end the window
shrinks to the cycles left (the scheduler knows the horizon, a static setting, and counts
its own cycles). Only single envs in ``cost_mode="dynamic"`` with per-loop CPU and
closed-form times are supported (as for :class:`~baselines.sequential.MPC`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.causal import Predictive
from baselines.schemes import SCHEMES
from baselines.sequential import Receding, SequentialProblem, WindowPlanner, _check_env

__all__ = ["PredictiveMPC", "PredictiveMPC2", "PredictiveMPC5"]


class PredictiveMPC(Receding, Predictive):
    """Receding-horizon control over ``horizon`` cycles on MMSE-predicted channels
    (causal: reads only the observation and the static configuration)."""

    name = "PredictiveMPC"

    def __init__(
        self,
        env: Any,
        *,
        seed: int | None = None,
        statistics: str = "estimated",
        horizon: int | None = None,
    ) -> None:
        super().__init__(env, seed=seed, statistics=statistics)
        core = _check_env(env)
        self.horizon = self._resolve_horizon(horizon)
        sc = core.scenario
        self._episode_cycles = int(sc.horizon)
        self._bandwidth_hz = float(sc.bandwidth_hz)
        self._unstable_penalty = float(sc.unstable_penalty)
        self._planner = WindowPlanner()

    @property
    def fallbacks(self) -> int:
        """Cycles whose cached program failed numerically (re-solved afresh or, if that
        failed too, decided by Predictive)."""
        return self._planner.fallbacks

    def window(self, obs: np.ndarray, age: np.ndarray) -> SequentialProblem:
        """The planning window of the first env of ``obs``: predicted gains ``(H', K)``
        from its CSI age on, and the entropy state decoded from the observation."""
        t = int(self._stats["t"][0])  # this episode's cycle, counted by the scheme itself
        length = max(1, min(self.horizon, self._episode_cycles - t))
        gains = np.stack([self.predicted_gains(obs[:1], age[:1] + j)[0] for j in range(length)])
        entropy = self._entropy(obs[:1])[0]
        return SequentialProblem.from_loops(
            self._loops,
            bandwidth_hz=self._bandwidth_hz,
            gain_ul=gains[:, : self.k],
            gain_dl=gains[:, self.k :],
            unstable_penalty=self._unstable_penalty,
            entropy_ratio0=np.maximum(entropy / self._nv, 1.0),
        )

    def allocate_causal(self, obs: np.ndarray, age: np.ndarray) -> dict[str, np.ndarray]:
        if obs.shape[0] != 1:
            raise ValueError(f"{type(self).__name__} runs on a single (unbatched) env")
        alloc = self._planner.first_cycle(self.window(obs, age))
        return super().allocate_causal(obs, age) if alloc is None else alloc


class PredictiveMPC2(PredictiveMPC, horizon=2):
    """:class:`PredictiveMPC` with ``horizon = 2``: ``"PredictiveMPC-H2"``."""


class PredictiveMPC5(PredictiveMPC, horizon=5):
    """:class:`PredictiveMPC` with ``horizon = 5``: ``"PredictiveMPC-H5"``."""


SCHEMES.update({cls.name: cls for cls in (PredictiveMPC2, PredictiveMPC5)})
