"""The multi-loop Gymnasium environment: K SC³ loops (virtual users) share one cell.

Orchestration only: :class:`MultiLoopEnv` (its Gymnasium documentation below) builds a
:class:`~sc3env.core.SimCore` with no batch dims (the batch of one) and hands it each
checked action; the step, the channel trace and the observations live there, the physics
in the pure functions of :mod:`sc3env.link`, :mod:`sc3env.cycle`, :mod:`sc3env.control`,
:mod:`sc3env.channel` and :mod:`sc3env.action`. Also here: :func:`scenario_from_kwargs`,
the constructor arguments of both envs as a :class:`~sc3env.scenario.Scenario`.

Names that lived here before the split stay importable: the cost models
(:mod:`sc3env.costs`), :class:`LoopConstants` (:mod:`sc3env.constants`), the observation
codec (:mod:`sc3env.observation`), the core's names (:mod:`sc3env.core`) and the
renderers (:mod:`sc3env.render`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sc3env import core as _core_module
from sc3env.constants import LoopConstants
from sc3env.core import INFO_KEYS, CoreViews, SimCore, check_action
from sc3env.costs import CostModel, DynamicCost, StationaryCost, resolve_cost_model
from sc3env.observation import (
    GAIN_SPAN_DB,
    MAX_CSI_DELAY,
    STATIC_FEATURES,
    gain_center_db,
)
from sc3env.render import render_ansi, render_rgb
from sc3env.scenario import Scenario

__all__ = [
    "GAIN_SPAN_DB",
    "INFO_KEYS",
    "MAX_CHUNK_CYCLES",
    "MAX_CSI_DELAY",
    "STATIC_FEATURES",
    "CostModel",
    "DynamicCost",
    "LoopConstants",
    "MultiLoopEnv",
    "StationaryCost",
    "gain_center_db",
    "resolve_cost_model",
    "scenario_from_kwargs",
]

MAX_CHUNK_CYCLES = _core_module.MAX_CHUNK_CYCLES
"""Channel traces are generated this many cycles at a time (the whole episode if shorter).
Read when an env is built (:class:`MultiLoopEnv`, :class:`sc3env.vector.MultiLoopVectorEnv`):
setting it here (tests do, for short chunks) applies to the envs built afterwards."""

# Old private names, kept for code that imported them.
_Core = SimCore
_check_action = check_action


def scenario_from_kwargs(
    scenario: str | Scenario,
    n_loops: int | None,
    cost_mode: str | None,
    time_control: str | None,
    overrides: dict[str, Any],
) -> Scenario:
    """The scenario of an env's constructor arguments: ``scenario`` (a preset, a TOML/YAML
    path or a :class:`Scenario`) with ``n_loops``, ``cost_mode``, ``time_control`` (where
    not ``None``) and the field ``overrides`` applied."""
    kw = dict(overrides)
    if n_loops is not None:
        kw["n_loops"] = n_loops
    if cost_mode is not None:
        kw["cost_mode"] = cost_mode
    if time_control is not None:
        kw["time_control"] = time_control
    return Scenario.load(scenario, **kw)


_scenario_from_kwargs = scenario_from_kwargs


# -- the env -------------------------------------------------------------------------------
class MultiLoopEnv(CoreViews, gym.Env[np.ndarray, np.ndarray]):
    """
    ## Description

    K sensing-communication-computing-control (SC³) loops share one cell. Each loop is a
    *virtual user*: its sensor uploads raw data to the computing center (UL), which
    computes a command and sends it to the actuator (DL), once per control cycle (Fang et
    al., the paper; ``docs/model.md``). A loop stays stable only if the task
    information ``D = min(rho D_u, D_d)`` delivered per cycle exceeds its intrinsic entropy
    rate ``log2|det A|``, and its LQR cost falls as ``D`` grows (the paper's eq. (9)). Each
    step is one SC³ cycle of every loop: the agent splits the cell's bandwidth (and, where
    shared, the computing center's CPU) among the loops' ULs and DLs; within each loop's
    cycle, time follows the paper's closed form (Theorem 1) unless
    ``time_control="action"``. Channels vary from cycle to cycle (path loss, log-normal
    shadowing, Gauss-Markov Rayleigh/Rician fading, optional mobility) and never depend on
    the actions: the same seed gives every scheme the same channels.

    ## Action Space

    ``Box(-1, 1, (A,), float32)``, ``A = 2K`` (+K with a shared CPU, +3K with
    ``time_control="action"``), laid out ``[a_share (K), a_ul (K), a_cpu (K), a_time (3K,
    loop-major ul, comp, dl)]`` and mapped (:mod:`sc3env.action`) to

    - bandwidth ``B_u,k = B w_k phi_k``, ``B_d,k = B w_k (1 - phi_k)`` with loop shares
      ``w = softmax(5 a_share)`` (any two within a factor e^10; at least
      ``e^-10 / (e^-10 + K - 1)``) and UL fractions ``phi = sigmoid(6 a_ul)`` in
      ``[0.0025, 0.9975]``; the whole cell bandwidth is always allocated;
    - CPU ``f = f_max softmax(5 a_cpu)`` (shared computing center);
    - times ``(t_u, t_c, t_d)_k = T_k softmax(5 a_time[k])``; bits are then
      ``D_u = min(t_u R_u, t_c f / alpha)`` (the compute slot caps processing), ``D_d = t_d
      R_d``.

    Out-of-range values are clipped; NaN/inf or a wrong shape raise ``ValueError``.
    ``env.unwrapped.allocation_to_action(B_u, B_d, cpu_hz=..., time_fractions=...)`` gives
    the action that realises an allocation (relative 1e-6 after float32 rounding).

    ## Observation Space

    ``Box(-1, 1, (9K + C,) or (10K + C,), float32)``, feature-major blocks of K loops
    (``C`` = 0 unless CSI features are on, below):

    | Index          | Observation (per loop k)                                   | Min | Max |
    |----------------|------------------------------------------------------------|-----|-----|
    | 0 .. K-1       | UL gain ``(10 log10 g_u - c0) / 50 dB``                     | -1  | 1   |
    | K .. 2K-1      | DL gain ``(10 log10 g_d - c0) / 50 dB``                     | -1  | 1   |
    | 2K .. 3K-1     | ``log2_det_a / n_state``                                    | -1  | 1   |
    | 3K .. 4K-1     | ``log10(n_state) / 3``                                      | -1  | 1   |
    | 4K .. 5K-1     | ``log10(rho) / 4``                                          | -1  | 1   |
    | 5K .. 6K-1     | ``log10(alpha_cycles_per_bit) / 4``                         | -1  | 1   |
    | 6K .. 7K-1     | ``log10(cycle_s / 1 ms) / 3``                               | -1  | 1   |
    | 7K .. 8K-1     | ``log10(cpu_hz / 1 GHz) / 3`` (pool / K when shared)        | -1  | 1   |
    | 8K .. 9K-1     | ``log10(lqr_scale) / 3``                                    | -1  | 1   |
    | 9K .. 10K-1    | dynamic mode: ``2 log(N / N(v)) / log(1 + penalty) - 1``    | -1  | 1   |
    | next K         | CSI features on: age of the shown CSI, ``age / 16``         | 0   | 1   |
    | next 2K W      | ``csi_history=W``: UL, DL gains of the cycle 1, ..., W older | -1  | 1   |

    All clipped to [-1, 1]. ``c0`` (``env.unwrapped.gain_center_db``) is the scenario's mean
    nominal path gain in dB, fixed when the env is built. The gains are those of the cycle
    the next action applies to, or with ``csi_delay=d`` (0..16) those of ``d`` cycles
    before (at an episode's start the first cycle's, and the age says so: ``min(d, t +
    1)`` before action ``t``). CSI errors change only what is seen, never the channel (a
    random stream of their own): ``csi_estimation_nmse=e`` shows the power of an MMSE
    estimate of the diffuse fading with normalized error ``e``; ``csi_noise_std_db`` adds
    Gaussian noise in dB. The CSI features (the age block, then the history) appear when
    ``csi_age_feature=True``, or by default (``None``) when any of ``csi_delay``,
    ``csi_history``, ``csi_noise_std_db``, ``csi_estimation_nmse`` is set: the default
    observation is unchanged. ``env.unwrapped.csi_statistics()`` gives what causal schemes
    may be granted as known statistics (``docs/csi.md``). True gains:
    ``env.unwrapped.current_gain_ul`` / ``_dl``.

    ## Rewards

    ``-sum_k excess_k / K``: the cost above each loop's full-information floor
    ``tr(Sigma S)``. ``cost_mode="stationary"``: the paper's bound per cycle, capped at
    ``P_k = unstable_penalty * lqr_scale_k`` (default 100): an unstable loop-cycle costs
    ``P_k`` and has ``info["stable"] = False``. ``cost_mode="dynamic"``: the entropy-power
    recursion of ``docs/model.md`` ("Time-varying channels, dynamic cost"), from ``N_0 =
    N(v)``, its state capped at ``(1 + unstable_penalty) N(v)`` (flag
    ``info["entropy_capped"]``).

    Units: the reward is minus the *mean* excess per loop of one cycle. Reports
    (``evaluate.py compare``, column ``summed_excess_cost``) and TensorBoard's
    ``eval/summed_excess_cost`` show the *summed* excess ``sum_k excess_k`` (``-K`` times
    the reward); ``*/env_reward_per_cycle`` is the reward itself and SB3's
    ``rollout/ep_rew_mean`` an episode's sum of it (``horizon`` times the per-cycle value).

    ## Starting State

    Each reset draws a new channel trace (initial fading, shadowing, positions and all the
    innovations) from a generator seeded from ``np_random``; the dynamic state starts at
    ``N(v)``.

    ## Episode End

    Truncation after ``horizon`` cycles (default 200). ``terminated`` is always ``False``:
    an unstable loop is penalised, not terminal.

    ## Info

    Per-loop arrays (shape ``(K,)``): ``gain_ul``, ``gain_dl`` (true linear power gains of
    the cycle), ``bandwidth_ul_hz``, ``bandwidth_dl_hz``, ``cpu_hz``, ``time_ul_s``,
    ``time_comp_s``, ``time_dl_s``, ``task_bits``, ``lqr_cost`` (excess + floor),
    ``stable``, ``excess_cost``, ``bits_ul`` (raw UL bits uploaded and processed),
    ``bits_dl``; dynamic mode adds ``entropy_power``, ``entropy_capped``.

    ## Arguments

    ```python
    >>> import gymnasium as gym, sc3env
    >>> env = gym.make("sc3env/MultiLoop-v0", n_loops=4, scenario="default")
    >>> obs, info = env.reset(seed=0, options={"fading": "rician"})

    ```

    | Parameter      | Type                | Default     | Description                       |
    |----------------|---------------------|-------------|-----------------------------------|
    | `n_loops`      | `int \\| None`       | `None`      | K (None: the preset's, default 4) |
    | `scenario`     | `str \\| Scenario`   | `"default"` | preset, TOML/YAML path, Scenario  |
    | `cost_mode`    | `str \\| None`       | `None`      | `"stationary"` or `"dynamic"`     |
    | `time_control` | `str \\| None`       | `None`      | `"closed_form"` or `"action"`     |
    | `render_mode`  | `str \\| None`       | `None`      | `"ansi"` or `"rgb_array"`         |
    | `**overrides`  |                     |             | Scenario / per-loop fields        |

    Presets: ``paper`` (the paper's single loop, static channel), ``default`` (4
    heterogeneous loops), ``dense`` (16). ``None`` for ``cost_mode``/``time_control`` keeps
    the scenario's (``"stationary"``/``"closed_form"`` in all presets). Another ``n_loops``
    cycles the preset's loops (distances varied) and scales the cell's bandwidth and shared
    CPU with it. Per-loop overrides take a scalar or K values (``loop_cpu_hz`` for each
    loop's CPU).

    ``reset(options={...})`` overrides scenario fields for that episode (not those that
    change the spaces).

    ## Vectorized environment

    ``gym.make_vec("sc3env/MultiLoop-v0", num_envs=N, vectorization_mode="vector_entry_point")``
    gives :class:`sc3env.vector.MultiLoopVectorEnv`, batched numpy, equal to N single envs
    seeded alike (autoreset ``NEXT_STEP``).

    ## Version History

    * v0: Initial release.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        n_loops: int | None = None,
        scenario: str | Scenario = "default",
        cost_mode: str | None = None,
        time_control: str | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        self._check_render_mode(render_mode)
        self.render_mode = render_mode
        self._base_scenario = scenario_from_kwargs(
            scenario, n_loops, cost_mode, time_control, overrides
        )
        self.gain_center_db = gain_center_db(self._base_scenario)
        self._core = SimCore(self._base_scenario, (), self.gain_center_db, MAX_CHUNK_CYCLES)
        self.action_space = spaces.Box(-1.0, 1.0, self._core.action_shape, dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, (self._core.n_obs,), dtype=np.float32)

    # -- public views --------------------------------------------------------------------
    @property
    def n_loops(self) -> int:
        return self._core.k

    @property
    def current_gain_ul(self) -> np.ndarray:
        """True UL linear power gains of the cycle the next action is applied to, (K,)."""
        return self._core.current_gains[: self._core.k]

    @property
    def current_gain_dl(self) -> np.ndarray:
        """True DL linear power gains of the cycle the next action is applied to, (K,)."""
        return self._core.current_gains[self._core.k :]

    @property
    def cycle(self) -> int:
        """Cycles completed in this episode."""
        return self._core.t

    # -- Gymnasium API -------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._core = core = self._core.for_options(self._base_scenario, options)
        return core.begin([self.np_random]), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        core = self._core
        obs, reward, info = core.step(check_action(action, core.action_shape))
        return obs, reward, False, core.t >= core.horizon, info

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='ansi' or 'rgb_array'"
            )
            return None
        if self.render_mode == "ansi":
            return render_ansi(self._core)
        return render_rgb(self._core)
