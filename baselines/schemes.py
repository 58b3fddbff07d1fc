"""Every scheme as a policy with stable-baselines3's ``predict`` interface.

A scheme is built from an env (``Scheme(env)``), computes each cycle the allocation its rule
prescribes and returns the action that makes the env realize exactly that allocation (through
the env's inverse action map). So ``stable_baselines3.common.evaluation.evaluate_policy``,
``evaluate.py`` and RL code run schemes and trained agents the same way, on the same traces.

Schemes that read the true channel (rather than the observation) are *oracles* and say so
with ``privileged = True``; they read it through the env's public state
(``env.unwrapped.current_gain_ul`` / ``current_gain_dl``: the gains of the cycle the next
action applies to), never by re-simulating. Schemes with their own time rule declare
``env_options = {"time_control": "action"}`` so that evaluation builds their env accordingly
(on the same seeds, so on the same channel traces).

Schemes (issue: multi-loop schemes):

* :class:`JointOptimal` — the exact per-cycle minimizer of what the reward counts, over all
  loops' bandwidths (and shared CPU): :func:`baselines.joint.solve_joint`.
* :class:`PerLoopOptimal` — the paper's Algorithm 1 on each loop's equal share of bandwidth
  (and of the CPU pool when shared).
* :class:`Static5G` — per loop on an equal share: FDD 1:1, NR slot format 34 times.
* :class:`SumRate` — per loop on an equal share: the [ref1] sum-rate program (its own times).
* :class:`EqualShare` — all 2K links equal, times by the closed form (a floor).
* :class:`RandomScheme` — uniformly random actions (a floor).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from baselines.joint import JointProblem, solve_joint
from baselines.p3 import solve_p3
from baselines.static5g import STATIC_TIME_FRACTIONS
from baselines.sumrate import sum_rate_batch
from sc3env.config import LoopConfig, loop_array
from sc3env.link import snr_coefficient_hz

__all__ = [
    "SCHEMES",
    "EqualShare",
    "JointOptimal",
    "PerLoopOptimal",
    "RandomScheme",
    "Scheme",
    "Static5G",
    "SumRate",
    "allocation_action",
    "make_scheme",
]


@dataclass(frozen=True)
class CellState:
    """What an allocator may know about the cells of an env, arrays ``(N, K)`` / ``(N,)``."""

    loops: tuple[LoopConfig, ...]
    gain_ul: np.ndarray
    gain_dl: np.ndarray
    bandwidth_hz: np.ndarray
    cpu_hz: np.ndarray
    """Per-loop CPU ``(N, K)``, or the shared pool ``(N,)`` when ``cpu_shared``."""
    cpu_shared: bool
    cost_mode: str
    penalty: np.ndarray
    entropy_state: np.ndarray | None

    @property
    def n_cells(self) -> int:
        return self.gain_ul.shape[0]

    def loop_array(self, field: str) -> np.ndarray:
        return loop_array(self.loops, field)


def _cores(env: Any) -> list[Any]:
    """The underlying MultiLoop env(s): a gymnasium env (maybe wrapped), our vector env, or an
    SB3 VecEnv of such envs."""
    if hasattr(env, "envs"):  # SB3 DummyVecEnv
        return [e.unwrapped for e in env.envs]
    return [env.unwrapped]


def _core_state(core: Any) -> dict[str, Any]:
    """One env's (or vector env's) public state as arrays with a leading cell axis."""
    sc = core.scenario
    loops = tuple(core.loops)
    g_u = np.atleast_2d(np.asarray(core.current_gain_ul, dtype=float))
    g_d = np.atleast_2d(np.asarray(core.current_gain_dl, dtype=float))
    ent = core.entropy_state
    return {
        "loops": loops,
        "gain_ul": g_u,
        "gain_dl": g_d,
        **cell_resources(sc, loops, g_u.shape[0]),
        "time_control": str(sc.time_control),
        "entropy_state": None if ent is None else np.atleast_2d(np.asarray(ent, dtype=float)),
    }


def cell_resources(sc: Any, loops: Sequence[LoopConfig], n: int) -> dict[str, Any]:
    """The static :class:`CellState` fields of ``n`` cells of scenario ``sc``: bandwidth,
    CPU (per loop, or the pool), cost mode and the penalty cap."""
    if sc.cpu_shared:
        cpu = np.full(n, float(sc.cpu_hz))
    else:
        cpu = np.tile(loop_array(loops, "cpu_hz"), (n, 1))
    return {
        "bandwidth_hz": np.full(n, float(sc.bandwidth_hz)),
        "cpu_hz": cpu,
        "cpu_shared": bool(sc.cpu_shared),
        "cost_mode": str(sc.cost_mode),
        # The env caps every loop-cycle's excess at unstable_penalty * lqr_scale (both modes).
        "penalty": np.tile(float(sc.unstable_penalty) * loop_array(loops, "lqr_scale"), (n, 1)),
    }


def read_cell_state(env: Any) -> CellState:
    """Public state of the env(s) as arrays with a leading cell axis ``(N, K)``."""
    parts = [_core_state(core) for core in _cores(env)]
    first = parts[0]

    def cat(key: str) -> np.ndarray | None:
        if first[key] is None:
            return None
        return np.concatenate([p[key] for p in parts], axis=0)

    return CellState(
        loops=first["loops"],
        gain_ul=cat("gain_ul"),
        gain_dl=cat("gain_dl"),
        bandwidth_hz=cat("bandwidth_hz"),
        cpu_hz=cat("cpu_hz"),
        cpu_shared=first["cpu_shared"],
        cost_mode=first["cost_mode"],
        penalty=cat("penalty"),
        entropy_state=cat("entropy_state"),
    )


class Scheme:
    """Base class: ``predict`` maps the env's state to the action of the scheme's allocation.

    Subclasses implement :meth:`allocate`, returning per-loop arrays ``(N, K)`` with keys
    ``bandwidth_ul_hz``, ``bandwidth_dl_hz`` and optionally ``cpu_hz`` (shared CPU) and
    ``time_fractions`` (``(N, K, 3)``, with ``time_control="action"``).
    """

    name: ClassVar[str] = "scheme"
    privileged: ClassVar[bool] = False
    env_options: ClassVar[dict[str, Any]] = {}

    def __init__(self, env: Any, *, seed: int | None = None) -> None:
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.last_allocation: dict[str, np.ndarray] | None = None
        scenario = _cores(env)[0].scenario
        for key, want in self.env_options.items():
            have = getattr(scenario, key, None)
            if have != want:
                raise ValueError(
                    f"{type(self).__name__} needs the env built with {key}={want!r} "
                    f"(got {have!r}); see {type(self).__name__}.env_options"
                )

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3's policy interface; ``observation`` only fixes the batch shape."""
        obs = np.asarray(observation)
        cores = _cores(self.env)
        single_obs_dim = cores[0].observation_space.shape[-1]
        batched = obs.ndim == 2 or (obs.ndim == 1 and obs.shape[0] != single_obs_dim)
        cell_state = read_cell_state(self.env)
        alloc = self.allocate(cell_state)
        self.last_allocation = alloc
        return allocation_action(self.env, alloc, batched), state


def allocation_action(env: Any, alloc: dict[str, np.ndarray], batched: bool) -> np.ndarray:
    """The action that makes the env(s) realize ``alloc`` (per-loop arrays ``(N, K)`` over
    the cells of every core, in order), through each core's inverse action map; one row
    without the batch axis when ``batched`` is False and there is a single cell."""
    actions = []
    row = 0
    for core in _cores(env):
        n = int(getattr(core, "num_envs", 1))
        sl = slice(row, row + n)
        kwargs = {k: v[sl] for k, v in alloc.items() if k in ("cpu_hz", "time_fractions")}
        act = core.allocation_to_action(
            alloc["bandwidth_ul_hz"][sl], alloc["bandwidth_dl_hz"][sl], **kwargs
        )
        actions.append(np.asarray(act, dtype=np.float32).reshape(n, -1))
        row += n
    action = np.concatenate(actions, axis=0)
    if not batched and action.shape[0] == 1:
        action = action[0]
    return action


def _equal_share(state: CellState) -> tuple[np.ndarray, np.ndarray]:
    """Each loop's share of the cell: ``B / K`` and its CPU (own, or pool / K)."""
    k = len(state.loops)
    b = np.broadcast_to(state.bandwidth_hz[:, None] / k, state.gain_ul.shape)
    if state.cpu_shared:
        f = np.broadcast_to(state.cpu_hz[:, None] / k, state.gain_ul.shape)
    else:
        f = np.broadcast_to(state.cpu_hz, state.gain_ul.shape)
    return b, f


def _snr(state: CellState) -> tuple[np.ndarray, np.ndarray]:
    n0 = state.loop_array("noise_w_per_hz")
    return (
        snr_coefficient_hz(state.loop_array("power_ul_w"), state.gain_ul, n0),
        snr_coefficient_hz(state.loop_array("power_dl_w"), state.gain_dl, n0),
    )


class JointOptimal(Scheme):
    """Exact per-cycle optimum of the reward over all loops (oracle: reads the true channel).

    Stationary mode: minimizes ``sum_k min(excess_k, penalty_k)``; dynamic mode: the myopic
    next-cycle excess of the entropy-power recursion; simulated mode: the stationary bound
    (the simulated plant has no closed form; the bound is what it is measured against).
    See :mod:`baselines.joint` for the method and the proof of optimality
    (``last_solution.optimality_gap``). Loops given up receive the env's smallest reachable
    share.
    """

    name = "JointOptimal"
    privileged = True

    def problem(self, state: CellState) -> JointProblem:
        """The joint problem of the cells' current state (what :meth:`allocate` solves)."""
        return JointProblem.from_loops(
            state.loops,
            bandwidth_hz=state.bandwidth_hz,
            gain_ul=state.gain_ul,
            gain_dl=state.gain_dl,
            cpu_hz=state.cpu_hz,
            cpu_shared=state.cpu_shared,
            # The simulated plant has no closed form: optimize the bound it is measured against.
            cost_mode="dynamic" if state.cost_mode == "dynamic" else "stationary",
            penalty=state.penalty,
            entropy_state=state.entropy_state if state.cost_mode == "dynamic" else None,
        )

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        sol = solve_joint(self.problem(state))
        self.last_solution = sol
        out = {
            "bandwidth_ul_hz": np.atleast_2d(sol.bandwidth_ul_hz),
            "bandwidth_dl_hz": np.atleast_2d(sol.bandwidth_dl_hz),
        }
        if state.cpu_shared:
            out["cpu_hz"] = np.atleast_2d(sol.cpu_hz)
        return out


class PerLoopOptimal(Scheme):
    """The paper's Algorithm 1 on each loop's equal share (oracle: reads the true channel)."""

    name = "PerLoopOptimal"
    privileged = True

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        b, f = _equal_share(state)
        c_u, c_d = _snr(state)
        sol = solve_p3(c_u, c_d, state.loop_array("rho"), b)
        out = {"bandwidth_ul_hz": sol.bandwidth_ul_hz, "bandwidth_dl_hz": sol.bandwidth_dl_hz}
        if state.cpu_shared:
            out["cpu_hz"] = np.array(f)
        return out


class EqualShare(Scheme):
    """All 2K links get ``B / 2K``; times by the closed form. Needs no channel knowledge."""

    name = "EqualShare"

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        b, f = _equal_share(state)
        out = {"bandwidth_ul_hz": 0.5 * b, "bandwidth_dl_hz": 0.5 * b}
        if state.cpu_shared:
            out["cpu_hz"] = np.array(f)
        return out


class Static5G(Scheme):
    """5G static per loop on an equal share: ``B_u = B_d = B/(2K)``, slot format 34 times
    (``t_u, t_c, t_d = 6T/7, T/14, T/14``); the compute slot caps processed bits."""

    name = "Static5G"
    env_options: ClassVar[dict[str, Any]] = {"time_control": "action"}

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        b, f = _equal_share(state)
        times = np.broadcast_to(np.array(STATIC_TIME_FRACTIONS), (*b.shape, 3)).copy()
        out = {"bandwidth_ul_hz": 0.5 * b, "bandwidth_dl_hz": 0.5 * b, "time_fractions": times}
        if state.cpu_shared:
            out["cpu_hz"] = np.array(f)
        return out


class SumRate(Scheme):
    """[ref1] sum rate with the disparity bound, per loop on an equal share, with its own
    times (oracle: reads the true channel). ``weight_ul=None`` is ``rho`` (the text)."""

    name = "SumRate"
    privileged = True
    env_options: ClassVar[dict[str, Any]] = {"time_control": "action"}

    def __init__(
        self,
        env: Any,
        *,
        seed: int | None = None,
        d0_bits: float = 100.0,
        weight_ul: float | None = None,
        weight_dl: float = 1.0,
    ) -> None:
        super().__init__(env, seed=seed)
        self.d0_bits = d0_bits
        self.weight_ul = weight_ul
        self.weight_dl = weight_dl

    def allocate(self, state: CellState) -> dict[str, np.ndarray]:
        b, f = _equal_share(state)
        c_u, c_d = _snr(state)
        t = state.loop_array("cycle_s")
        sol = sum_rate_batch(
            c_u,
            c_d,
            rho=state.loop_array("rho"),
            alpha_cycles_per_bit=state.loop_array("alpha_cycles_per_bit"),
            cpu_hz=f,
            cycle_s=t,
            bandwidth_hz=b,
            d0_bits=self.d0_bits,
            weight_ul=self.weight_ul,
            weight_dl=self.weight_dl,
        )
        times = np.stack([sol.time_ul_s, sol.time_comp_s, sol.time_dl_s], axis=-1) / t[..., None]
        # The program may leave part of the cycle idle; idle time is harmless (no bits).
        out = {
            "bandwidth_ul_hz": sol.bandwidth_ul_hz,
            "bandwidth_dl_hz": sol.bandwidth_dl_hz,
            "time_fractions": times,
        }
        if state.cpu_shared:
            out["cpu_hz"] = np.array(f)
        return out


class RandomScheme(Scheme):
    """Uniformly random actions in the action space (seeded)."""

    name = "Random"

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        space = _cores(self.env)[0].action_space
        obs = np.asarray(observation)
        shape = (obs.shape[0], *space.shape[-1:]) if obs.ndim == 2 else space.shape[-1:]
        return self.rng.uniform(-1.0, 1.0, size=shape).astype(np.float32), state


SCHEMES: dict[str, type[Scheme]] = {
    cls.name: cls
    for cls in (JointOptimal, PerLoopOptimal, Static5G, SumRate, EqualShare, RandomScheme)
}

# The planning references (baselines.sequential) and the causal schemes (baselines.causal)
# build on Scheme above and add themselves to SCHEMES at the end of their modules; the
# package's __init__ imports both, so SCHEMES is complete after any import of baselines.


def make_scheme(name: str, env: Any, **kwargs: Any) -> Scheme:
    """Build a scheme by name (``SCHEMES`` lists them)."""
    try:
        cls = SCHEMES[name]
    except KeyError:
        raise ValueError(f"unknown scheme {name!r}; choose from {sorted(SCHEMES)}") from None
    return cls(env, **kwargs)


def scheme_names() -> Sequence[str]:
    return tuple(SCHEMES)
