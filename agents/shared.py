"""One parameter-shared PPO policy for every loop of a cell, whatever K.

One concept (hence its size): the shared policy, its per-loop map, the vectorized env that
trains it, the loaded agent and its training loop.

The policy sees **one loop's features plus a cell summary** (never the other loops'
features, never K-sized inputs) and emits **one value per loop**: the loop's share logit.
The same weights then serve K = 2 or K = 1024. It reuses the requirement structure of
:mod:`agents.structured`, per loop:

1. *Floors*: each loop's requirement (least bandwidth keeping its excess under the penalty,
   from its observed gains; :class:`agents.structured.RequirementMap`) is granted to the
   ``"fit"`` set (all loops when the requirements fit, as in nearly every cycle); with
   ``served_rule="drop"`` (default) floors are then dropped one at a time while that lowers
   the cell's estimated cost (:meth:`SharedMap.served_set`; K candidates per round, so any K:
   the single-agent map's ``"cost"`` rule enumerates 2^K sets).
2. *Slack*: ``S = B - sum floors`` is split ``softmax(KAPPA_SHARE a)`` over the loops, ``a_k``
   the shared policy's output for loop k; the UL/DL split of each loop's total is the exact
   (P3) optimum. Steps 1-2 are the cell's fixed mechanism (like the env's own softmax across
   loops): nothing in them is learned, and they read only observed gains and static
   configurations, never the env's true state.

**Per-loop features** (:data:`POLICY_FEATURES`, all in [-1, 1], from the observation and the
static scenario only): the loop's own env features (:func:`sc3env.multiagent.split_observation`),
the cell summary of :mod:`sc3env.multiagent`, then

* ``log(K req_k / B) / 3``: the requirement against the per-loop budget (1: none suffices);
* ``served_k`` (+-1) and ``2 S / B - 1`` (the slack share) and ``2 served_fraction - 1``;
* ``(log m_k - mean_j log m_j) / 10`` with ``m_k = -dE_k/dW`` the marginal value of bandwidth
  to loop k at the equal-slack point ``W_k = floor_k + S / K`` (the stationary bound at the
  observed gains, exact by the envelope theorem): what the joint optimum equalizes across loops
  (a price); the mean over loops is part of the cell summary a loop is told;
* ``log10(max(e_k, 1e-6)) / 6``: the loop's excess cost at that point.

Training: :class:`SharedLoopVecEnv` is an SB3 ``VecEnv`` whose "envs" are the loops of
several cells (K from ``cells``), with ``gamma = 0`` (a contextual bandit, as the shipped
single-agent PPO). The env's reward is the cell's, shared by its loops; its log transform
``G = -log(epsilon + sum_k excess_k / K)`` (:mod:`agents.factory`) is what is maximized. With
``credit="difference"`` (default) loop j is trained on ``G - G_j``, ``G_j`` the model's value
of the cell had loop j played the reference logit 0 (:meth:`SharedMap.counterfactual_cost`):
a baseline free of loop j's action, so the gradient stays that of the shared ``G`` while the
other loops' channel noise cancels; ``credit="shared"`` trains every loop on ``G`` itself.

Saved without pickle: ``policy.safetensors`` (weights) and ``shared_policy.json``;
:func:`load_shared_agent` rebuilds it and :meth:`SharedAgent.predict` maps a raw env
observation to a raw env action.

CLI: ``python -m agents.shared --out DIR --timesteps N --seed S`` (see
``agents/trained/ppo_shared_*/README.md`` for the shipped run's exact command).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

import sc3env  # noqa: F401  (registers the env id)
from agents.batched import vec_indices
from agents.structured import Plan, RequirementMap, static_map_kwargs
from baselines.p3 import solve_p3
from sc3env import ENV_ID
from sc3env.action import KAPPA_SHARE, allocation_to_action
from sc3env.multiagent import SUMMARY_FEATURES, cell_summary, n_loop_features, split_observation

__all__ = [
    "FORMAT",
    "POLICY_FEATURES",
    "SharedAgent",
    "SharedLoopVecEnv",
    "SharedMap",
    "load_shared_agent",
    "save_shared_agent",
    "train_shared",
]

FORMAT = "sc3env-shared-policy-v1"
EXTRA_FEATURES = (
    "log(K requirement / B) / 3",
    "served (+-1)",
    "(log marginal - cell mean) / 10",
    "log10(excess at the equal-slack point) / 6",
    "2 slack / B - 1",
    "2 served fraction - 1",
)
POLICY_FEATURES = ("<own env features>", *SUMMARY_FEATURES, *EXTRA_FEATURES)
"""The policy's input per loop: own env features (F), the summary, the structure features."""
REWARD_EPSILON = 1e-3
SERVED_RULES = ("drop", "fit")
"""Which loops keep their floors: :meth:`SharedMap.served_set`."""
CREDITS = ("difference", "shared")
"""Training reward of a loop: the cell's shared (log) reward minus its counterfactual
(``"difference"``), or the shared reward itself (``"shared"``)."""
DEFAULT_CELLS = ((2, 8), (4, 8), (8, 8))
"""``(K, number of cells)`` trained on: resized ``default`` cells (50 kHz per loop)."""


@dataclass(frozen=True)
class SharedPlan:
    """Requirement plan of a batch of cells ``(N, ...)`` and the policy's inputs."""

    plan: Plan
    features: np.ndarray
    """``(N, K, n_features)`` float32."""


class SharedMap:
    """Per-loop features and the cell's action mechanism for one cell configuration."""

    def __init__(
        self,
        loops: Sequence[Any],
        *,
        bandwidth_hz: float,
        center_db: float,
        unstable_penalty: float,
        n_obs: int,
        served_rule: str = "drop",
    ) -> None:
        if served_rule not in SERVED_RULES:
            raise ValueError(f"served_rule must be one of {SERVED_RULES}, got {served_rule!r}")
        self.served_rule = served_rule
        self.rmap = RequirementMap(
            loops,
            bandwidth_hz=bandwidth_hz,
            center_db=center_db,
            unstable_penalty=unstable_penalty,
            n_obs=n_obs,
            features=False,
            served_rule="fit",
        )
        self.k = len(tuple(loops))
        self.bandwidth_hz = float(bandwidth_hz)
        self.n_obs = int(n_obs)
        self.n_own = n_loop_features(self.n_obs, self.k)
        self.n_features = self.n_own + len(SUMMARY_FEATURES) + len(EXTRA_FEATURES)

    @classmethod
    def from_env(cls, env: gym.Env, served_rule: str = "drop") -> SharedMap:
        return cls(**static_map_kwargs(env, "the shared policy"), served_rule=served_rule)

    def cost_and_marginal(
        self, c_ul_hz: np.ndarray, c_dl_hz: np.ndarray, total_hz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-loop excess ``e`` (the stationary bound, capped at the penalty) and marginal
        value ``m = -de/dW >= 0`` of total bandwidths ``W`` at the observed gains.

        One (P3) solve: with ``G = F*(W) + gamma`` (``F*`` the (P3) value) and ``D = T / G``,
        ``dF*/dW`` is the solution's envelope-theorem marginal, so ``m = -e'(D) T / G^2
        (-dF*/dW)`` exactly; ``m = 0`` where the cap binds (the cost is flat there).
        """
        rm = self.rmap
        sol = solve_p3(c_ul_hz, c_dl_hz, rm.rho, total_hz)
        g = np.asarray(sol.objective_s_per_bit, dtype=float) + rm.gamma_s_per_bit
        d = rm.cycle_s / g
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            coef = 2.0 * math.log(2.0) / rm.n_state
            x = np.expm1(np.minimum(coef * (d - rm.log2_det_a), 700.0))
            e = rm.lqr_scale / x
            capped = ~(x > 0) | (e >= rm.penalty)
            de_dd = rm.lqr_scale * coef * (x + 1.0) / (x * x)
            m = de_dd * rm.cycle_s / (g * g) * -np.asarray(sol.marginal_s_per_bit_per_hz)
        e = np.where(capped, rm.penalty, e)
        m = np.where(capped | ~np.isfinite(m), 0.0, m)
        return e, m

    def plan(self, observation: np.ndarray) -> SharedPlan:
        """Requirements, floors and per-loop policy inputs of observations ``(N, n_obs)``."""
        obs = np.atleast_2d(np.asarray(observation, dtype=np.float32))
        plan = self.rmap.plan(obs)
        k, b = self.k, self.bandwidth_hz
        n = obs.shape[0]
        with np.errstate(divide="ignore"):
            req = np.where(
                np.isfinite(plan.requirement_hz), np.log(plan.requirement_hz * k / b) / 3.0, 1.0
            )
        w0 = plan.floor_hz + plan.slack_hz[:, None] / k
        e_mid, m = self.cost_and_marginal(plan.c_ul_hz, plan.c_dl_hz, w0)
        log_m = np.log(np.maximum(m, 1e-30))
        marg = (log_m - log_m.mean(axis=1, keepdims=True)) / 10.0
        exc = np.log10(np.maximum(e_mid, 1e-6)) / 6.0
        slack = np.broadcast_to((2.0 * plan.slack_hz / b - 1.0)[:, None], (n, k))
        frac = np.broadcast_to((2.0 * plan.served.mean(axis=1) - 1.0)[:, None], (n, k))
        extra = np.stack([req, np.where(plan.served, 1.0, -1.0), marg, exc, slack, frac], -1)
        summary = np.broadcast_to(cell_summary(obs, k, b)[:, None, :], (n, k, 4))
        feats = np.concatenate(
            [split_observation(obs, k), summary, np.clip(extra, -1.0, 1.0)], axis=-1
        ).astype(np.float32)
        return SharedPlan(plan, feats)

    def counterfactual_cost(self, splan: SharedPlan, logits: np.ndarray) -> np.ndarray:
        """``(N, K)``: the cell's summed excess (the model: stationary bound at the observed
        gains) had loop j played the reference logit 0, the others as in ``logits``.

        The baseline of the difference reward: it does not depend on loop j's own action, so
        subtracting it leaves loop j's policy gradient unbiased (gamma = 0) and removes the
        noise of the other loops' channels (counterfactual credit, as in COMA). It keeps the
        plan's ``"fit"`` floors (the ``"drop"`` rule's choice depends on every logit, loop j's
        too), so where ``"drop"`` gives a floor up it is a looser, still unbiased, baseline.
        """
        plan = splan.plan
        a = np.asarray(logits, dtype=np.float64).reshape(plan.obs.shape[0], self.k)
        k = self.k
        variants = np.repeat(a[:, None, :], k, axis=1)
        variants[:, np.arange(k), np.arange(k)] = 0.0
        z = KAPPA_SHARE * variants
        p = np.exp(z - z.max(axis=-1, keepdims=True))
        p /= p.sum(axis=-1, keepdims=True)
        w = plan.floor_hz[:, None, :] + plan.slack_hz[:, None, None] * p
        e, _ = self.cost_and_marginal(plan.c_ul_hz[:, None, :], plan.c_dl_hz[:, None, :], w)
        return e.sum(axis=-1)

    def _totals(self, plan: Plan, served: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Per-loop totals: floors of the ``served`` loops plus the slack split ``p``."""
        req = np.where(np.isfinite(plan.requirement_hz), plan.requirement_hz, 0.0)
        if served.ndim == 3:
            req, p = req[:, None, :], p[:, None, :]
        floors = np.where(served, req, 0.0)
        return floors + (self.bandwidth_hz - floors.sum(axis=-1, keepdims=True)) * p

    def served_set(self, plan: Plan, p: np.ndarray) -> np.ndarray:
        """Loops keeping their floors ``(N, K)``: the ``"fit"`` set, then (``served_rule=
        "drop"``) greedily without the floor whose removal lowers the cell's estimated cost
        most, while one does (a congested cycle: the joint optimum gives loops up too).
        K candidates per round, so it scales to any K (the single-agent map enumerates 2^K)."""
        served = plan.served.copy()
        if self.served_rule == "fit":
            return served
        c_u, c_d = plan.c_ul_hz[:, None, :], plan.c_dl_hz[:, None, :]
        e0, _ = self.cost_and_marginal(plan.c_ul_hz, plan.c_dl_hz, self._totals(plan, served, p))
        best_cost = e0.sum(axis=-1)
        eye = np.eye(self.k, dtype=bool)[None]
        rows = np.arange(served.shape[0])
        for _ in range(self.k):
            cand = served[:, None, :] & ~eye  # (N, K, K): row j drops loop j's floor
            e, _ = self.cost_and_marginal(c_u, c_d, self._totals(plan, cand, p))
            c = np.where(served, e.sum(axis=-1), np.inf)
            j = np.argmin(c, axis=1)
            better = c[rows, j] < best_cost * (1.0 - 1e-9)
            if not better.any():
                break
            served[rows[better], j[better]] = False
            best_cost = np.where(better, c[rows, j], best_cost)
        return served

    def allocation(self, splan: SharedPlan, logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(B_u, B_d)`` ``(N, K)`` for per-loop policy outputs ``(N, K)``: floors, the
        slack split ``softmax(KAPPA_SHARE a)``, each loop's (P3) UL/DL split."""
        plan = splan.plan
        a = np.clip(np.asarray(logits, dtype=np.float64), -1.0, 1.0)
        a = a.reshape(plan.obs.shape[0], self.k)
        z = KAPPA_SHARE * a
        p = np.exp(z - z.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        w = self._totals(plan, self.served_set(plan, p), p)
        sol = solve_p3(plan.c_ul_hz, plan.c_dl_hz, self.rmap.rho, w)
        return np.asarray(sol.bandwidth_ul_hz, float), np.asarray(sol.bandwidth_dl_hz, float)

    def env_action(self, splan: SharedPlan, logits: np.ndarray) -> np.ndarray:
        """Raw env actions ``(N, 2K)`` float32 for per-loop policy outputs ``(N, K)``."""
        return allocation_to_action(*self.allocation(splan, logits))


# -- training env ------------------------------------------------------------------------
class SharedLoopVecEnv(VecEnv):
    """SB3 VecEnv over the loops of several cells: one "env" per loop, each observing its
    own features; a cell's loops share its reward and its episode boundaries.

    ``cells``: ``(K, count)`` pairs of resized ``scenario`` cells (``env_kwargs`` apply to
    all). Cells of one K are planned together (one batched requirement solve per step).
    """

    def __init__(
        self,
        cells: Sequence[tuple[int, int]] = DEFAULT_CELLS,
        *,
        seed: int = 0,
        env_kwargs: dict[str, Any] | None = None,
        credit: str = "difference",
        served_rule: str = "drop",
    ) -> None:
        if credit not in CREDITS:
            raise ValueError(f"credit must be one of {CREDITS}, got {credit!r}")
        self.credit = credit
        kw = dict(env_kwargs or {})
        kw.setdefault("scenario", "default")
        self.groups: list[dict[str, Any]] = []
        seq = np.random.SeedSequence(seed)
        for n_loops, count in cells:
            if int(count) < 1 or int(n_loops) < 1:
                raise ValueError(f"cells must hold positive (K, count) pairs, got {cells!r}")
            envs = [gym.make(ENV_ID, n_loops=int(n_loops), **kw) for _ in range(int(count))]
            seeds = [int(s.generate_state(1)[0]) for s in seq.spawn(int(count))]
            self.groups.append(
                {
                    "k": int(n_loops),
                    "envs": envs,
                    "map": SharedMap.from_env(envs[0], served_rule),
                    "seeds": seeds,
                }
            )
        self.n_features = self.groups[0]["map"].n_features
        if any(g["map"].n_features != self.n_features for g in self.groups):
            raise ValueError("all cells must give the same number of per-loop features")
        n_total = sum(g["k"] * len(g["envs"]) for g in self.groups)
        obs_space = spaces.Box(-1.0, 1.0, (self.n_features,), dtype=np.float32)
        act_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        super().__init__(n_total, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self.episode_returns = []  # mean env reward per finished cell-episode (learning curve)

    def _observe_group(self, g: dict[str, Any]) -> np.ndarray:
        g["plan"] = g["map"].plan(np.stack(g["obs"]))
        return g["plan"].features.reshape(-1, self.n_features)

    def reset(self) -> np.ndarray:
        out = []
        for g in self.groups:
            g["obs"] = [env.reset(seed=s)[0] for env, s in zip(g["envs"], g["seeds"], strict=True)]
            g["ret"] = np.zeros(len(g["envs"]))
            out.append(self._observe_group(g))
        return np.concatenate(out)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(-1)

    def step_wait(self) -> Any:
        if self._actions is None:
            raise RuntimeError("step_async first")
        obs_out, rew_out, done_out, infos = [], [], [], []
        row = 0
        for g in self.groups:
            k, n = g["k"], len(g["envs"])
            a = np.clip(self._actions[row : row + n * k].reshape(n, k), -1.0, 1.0)
            row += n * k
            env_actions = g["map"].env_action(g["plan"], a)
            if self.credit == "difference":
                base = np.log(REWARD_EPSILON + g["map"].counterfactual_cost(g["plan"], a) / k)
            else:
                base = np.zeros((n, k))
            dones = np.zeros(n, dtype=bool)
            rewards = np.zeros((n, k))
            for i, env in enumerate(g["envs"]):
                obs, r, term, trunc, _ = env.step(env_actions[i])
                rewards[i] = base[i] - math.log(REWARD_EPSILON - float(r))
                g["ret"][i] += float(r)
                if term or trunc:
                    dones[i] = True
                    self.episode_returns.append(g["ret"][i] / env.unwrapped.cycle)
                    g["ret"][i] = 0.0
                    g.setdefault("terminal", {})[i] = obs
                    obs, _ = env.reset()
                g["obs"][i] = obs
            terminal = g.pop("terminal", {})
            term_feats = {i: g["map"].plan(o[None]).features[0] for i, o in terminal.items()}
            obs_out.append(self._observe_group(g))
            rew_out.append(rewards.reshape(-1))
            done_out.append(np.repeat(dones, k))
            for i in range(n):
                for j in range(k):
                    info: dict[str, Any] = {}
                    if dones[i]:
                        info = {
                            "terminal_observation": term_feats[i][j],
                            "TimeLimit.truncated": True,
                        }
                    infos.append(info)
        self._actions = None
        return (
            np.concatenate(obs_out),
            np.concatenate(rew_out).astype(np.float32),
            np.concatenate(done_out),
            infos,
        )

    def close(self) -> None:
        for g in self.groups:
            for env in g["envs"]:
                env.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [None] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        return None

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
        return [None] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: Any) -> list[int]:
        return vec_indices(indices, self.num_envs)

    def seed(self, seed: int | None = None) -> list[None]:
        return [None] * self.num_envs


# -- the agent -----------------------------------------------------------------------------
def _build_policy(n_features: int, net_arch: Sequence[int], log_std_init: float) -> Any:
    from stable_baselines3.common.policies import ActorCriticPolicy

    obs_space = spaces.Box(-1.0, 1.0, (n_features,), dtype=np.float32)
    act_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
    return ActorCriticPolicy(
        obs_space,
        act_space,
        lambda _: 0.0,
        net_arch={"pi": list(net_arch), "vf": list(net_arch)},
        activation_fn=torch.nn.Tanh,
        log_std_init=log_std_init,
    )


class SharedAgent:
    """The shared policy on one env: ``predict`` takes the raw env observation and returns
    the raw env action (SB3's signature). Rebuilds its :class:`SharedMap` for each env
    configuration it meets (:meth:`for_env`)."""

    def __init__(self, policy: Any, config: dict[str, Any], env: gym.Env | None = None) -> None:
        self.policy = policy
        self.config = config
        self.policy.set_training_mode(False)
        rule = str(config.get("served_rule", "drop"))
        self.map: SharedMap | None = SharedMap.from_env(env, rule) if env is not None else None
        want = int(config.get("n_features", -1))
        if self.map is not None and self.map.n_features != want:
            raise ValueError(
                f"this env gives {self.map.n_features} features per loop, the policy was trained "
                f"on {want} (an observation block was added or removed: same CSI and cost "
                "settings as in training are needed)"
            )

    def for_env(self, env: gym.Env) -> SharedAgent:
        return SharedAgent(self.policy, self.config, env)

    def logits(self, features: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Policy outputs ``(..., )`` for per-loop features ``(..., n_features)``."""
        x = torch.as_tensor(np.asarray(features, dtype=np.float32).reshape(-1, features.shape[-1]))
        with torch.no_grad():
            a = self.policy._predict(x, deterministic=deterministic)
        out = np.clip(a.numpy().reshape(features.shape[:-1]), -1.0, 1.0)
        return out

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        if self.map is None:
            raise ValueError("bind the agent to an env first: agent.for_env(env)")
        obs = np.asarray(observation, dtype=np.float32)
        single = obs.ndim == 1
        splan = self.map.plan(obs)
        action = self.map.env_action(splan, self.logits(splan.features, deterministic))
        return (action[0] if single else action), state


def save_shared_agent(folder: str | Path, policy: Any, config: dict[str, Any]) -> Path:
    """``policy.safetensors`` + ``shared_policy.json`` (no pickle anywhere)."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    save_file(state, str(folder / "policy.safetensors"))
    (folder / "policy.safetensors").chmod(0o644)  # safetensors writes 0600; ship readable
    (folder / "shared_policy.json").write_text(
        json.dumps({**config, "format": FORMAT}, indent=2) + "\n"
    )
    return folder


def load_shared_agent(folder: str | Path, env: gym.Env | None = None) -> SharedAgent:
    """The agent saved by :func:`save_shared_agent` (weights via safetensors, no code run)."""
    from safetensors.torch import load_file

    folder = Path(folder)
    cfg_path, w_path = folder / "shared_policy.json", folder / "policy.safetensors"
    if not cfg_path.is_file() or not w_path.is_file():
        raise ValueError(
            f"{folder} is not a shared-policy agent (shared_policy.json, policy.safetensors)"
        )
    config = json.loads(cfg_path.read_text())
    if config.get("format") != FORMAT:
        raise ValueError(f"{cfg_path}: format {config.get('format')!r}, expected {FORMAT!r}")
    policy = _build_policy(
        int(config["n_features"]), config["net_arch"], float(config["log_std_init"])
    )
    policy.load_state_dict(load_file(str(w_path)))
    return SharedAgent(policy, config, env)


# -- training ------------------------------------------------------------------------------
def train_shared(
    out: str | Path,
    *,
    timesteps: int,
    seed: int = 0,
    cells: Sequence[tuple[int, int]] = DEFAULT_CELLS,
    n_steps: int = 64,
    batch_size: int = 512,
    n_epochs: int = 10,
    learning_rate: float = 3e-4,
    net_arch: Sequence[int] = (64, 64),
    log_std_init: float = -1.5,
    credit: str = "difference",
    served_rule: str = "drop",
    command: str = "",
) -> dict[str, Any]:
    """Train the shared policy with PPO (gamma = 0) and save it to ``out``; returns config."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    if timesteps < 1:
        raise ValueError(f"timesteps must be >= 1, got {timesteps}")
    torch.manual_seed(seed)
    venv = SharedLoopVecEnv(cells, seed=seed, credit=credit, served_rule=served_rule)
    curve: list[tuple[int, float]] = []

    class Curve(BaseCallback):
        def _on_rollout_end(self) -> None:
            rets = venv.episode_returns
            if rets:
                curve.append((int(self.num_timesteps), float(np.mean(rets))))
                rets.clear()

        def _on_step(self) -> bool:
            return True

    def schedule(progress: float) -> float:
        return learning_rate * progress  # linear decay to 0

    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=n_steps,
        batch_size=batch_size,
        n_epochs=n_epochs,
        learning_rate=schedule,
        gamma=0.0,
        gae_lambda=0.0,
        clip_range=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs={
            "net_arch": {"pi": list(net_arch), "vf": list(net_arch)},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": log_std_init,
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=int(timesteps), callback=Curve())
    wall = time.perf_counter() - t0
    config = {
        "algo": "ppo",
        "n_features": venv.n_features,
        "net_arch": list(net_arch),
        "log_std_init": log_std_init,
        "policy_features": list(POLICY_FEATURES),
        "served_rule": served_rule,
        "cells": [list(c) for c in cells],
        "scenario": "default",
        "seed": seed,
        "timesteps": int(model.num_timesteps),
        "n_envs_loops": venv.num_envs,
        "hyperparameters": {
            "n_steps": n_steps,
            "batch_size": batch_size,
            "n_epochs": n_epochs,
            "learning_rate": f"lin_{learning_rate}",
            "gamma": 0.0,
            "gae_lambda": 0.0,
            "reward": f"-log({REWARD_EPSILON} + sum_k excess_k / K), shared by the cell's loops",
            "credit": credit,
        },
        "train_wall_s": round(wall, 1),
        "torch_threads": torch.get_num_threads(),
        "command": command,
        "learning_curve": curve,
    }
    save_shared_agent(out, model.policy, config)
    venv.close()
    return config


@dataclass(frozen=True)
class CliArgs:
    """Train the parameter-shared PPO scheduler (``python -m agents.shared``; parsed by
    tyro, one flag per field, its docstring the help)."""

    out: str
    """output folder of the shared agent"""
    timesteps: int = 1_000_000
    """training loop-steps"""
    seed: int = 0
    """seed of the model and the cells"""
    cells: str = "2:8,4:8,8:8"
    """K:count pairs of default cells"""
    torch_threads: int = 1
    """torch CPU threads"""
    credit: str = "difference"
    """credit assignment: one of CREDITS"""
    served_rule: str = "drop"
    """served-set rule: one of SERVED_RULES"""


def main(argv: Sequence[str] | None = None) -> None:
    import sys

    import tyro

    args = tyro.cli(
        CliArgs,
        args=None if argv is None else list(argv),
        prog="python -m agents.shared",
        description="Train the parameter-shared PPO scheduler.",
    )
    for flag, value, choices in (
        ("--credit", args.credit, CREDITS),
        ("--served-rule", args.served_rule, SERVED_RULES),
    ):
        if value not in choices:
            print(
                f"python -m agents.shared: error: {flag} must be one of {list(choices)}, got "
                f"{value!r}",
                file=sys.stderr,
            )
            raise SystemExit(2)
    torch.set_num_threads(args.torch_threads)
    try:
        cells = tuple(tuple(int(x) for x in c.split(":")) for c in args.cells.split(","))
    except ValueError as err:
        raise ValueError(f"--cells must look like 2:2,4:2 (K:count), got {args.cells!r}") from err
    cmd = " ".join([".venv/bin/python -m agents.shared", *(argv or sys.argv[1:])])
    cfg = train_shared(args.out, timesteps=args.timesteps, seed=args.seed, cells=cells, command=cmd)
    print(f"saved {args.out}: {cfg['timesteps']} loop-steps in {cfg['train_wall_s']} s")


if __name__ == "__main__":
    main()
