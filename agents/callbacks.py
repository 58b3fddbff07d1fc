"""Held-out evaluation while training: the agent's summed excess cost and its gap to
:class:`~baselines.schemes.JointOptimal` on fixed seeds, TensorBoard scalars, a CSV history,
a learning-curve PNG and atomic checkpoints.

Every policy runs on ``reset(seed=s)`` for the same seeds ``s`` (common random numbers: the
channel trace depends on the seed only), so the gap is paired. The schemes' costs on those
seeds are computed once per run (and cached on disk, keyed by content: the env kwargs, the
resolved scenario, seeds, steps and code version).

TensorBoard units: ``eval/env_reward_per_cycle`` and ``rollout/env_reward_per_cycle`` are the
env's reward, ``-sum_k excess_k / K`` per cycle; ``eval/summed_excess_cost`` is
``sum_k excess_k`` (mean over cycles and seeds: ``-K`` times the former); SB3's own
``rollout/ep_rew_mean`` is an episode's sum of the env's reward (horizon times per cycle).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import shutil
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from agents.loading import TrainedAgent
from agents.storage import save_agent, save_agent_atomic
from sc3env.files import atomic_dir, atomic_write_bytes, atomic_write_text
from sc3env.rollout import run_episode

__all__ = [
    "EVAL_FIELDS",
    "REFERENCE",
    "REPLAY_BUFFER",
    "HeldOutEval",
    "evaluate_policy_cost",
    "load_replay_buffer_npz",
    "plot_learning_curve",
    "relative_gap",
    "save_checkpoint",
    "save_replay_buffer_npz",
    "scheme_cache_key",
    "scheme_costs",
]

REFERENCE = "JointOptimal"
"""The scheme the gap is measured against."""
EVAL_FIELDS = (
    "timesteps",
    "wall_s",
    "summed_excess_cost",
    "reference_cost",
    "gap",
    "unstable_fraction",
    "mean_reward",
)


@dataclass(frozen=True)
class CostSummary:
    """Mean over the seeds of the per-episode summed excess cost (and per seed)."""

    cost: float
    per_seed: tuple[float, ...]
    unstable_fraction: float
    mean_reward: float


def evaluate_policy_cost(
    make_policy: Callable[[Any], Any],
    env_kwargs: dict[str, Any],
    seeds: Sequence[int],
    n_steps: int | None,
) -> CostSummary:
    """Run ``make_policy`` deterministically on each seed (:func:`run_episode`)."""
    results = [run_episode(make_policy, env_kwargs, int(s), n_steps=n_steps) for s in seeds]
    per_seed = tuple(r.summed_excess_cost for r in results)
    return CostSummary(
        cost=float(np.mean(per_seed)),
        per_seed=per_seed,
        unstable_fraction=float(np.mean([r.unstable_fraction for r in results])),
        mean_reward=float(np.mean([r.reward.mean() for r in results])),
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return repr(value)


def _source_digest(root: Path) -> str:
    """SHA-256 over the code that determines a scheme's cost (the model, the schemes and the
    rollout): an edit to any of them invalidates the cache."""
    h = hashlib.sha256()
    files = [*sorted((root / "sc3env").rglob("*.py")), *sorted((root / "baselines").rglob("*.py"))]
    for path in files:
        if path.exists():
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def scheme_cache_key(
    name: str, env_kwargs: dict[str, Any], seeds: Sequence[int], n_steps: int | None
) -> str:
    """What determines a scheme's cost, as canonical JSON: the scheme, the env kwargs, the
    *resolved* scenario (every loop's values, so an edited scenario file gives a new key),
    the seeds, the steps and the code and numeric-library versions."""
    import gymnasium as gym

    import sc3env  # noqa: F401  (registers the env)
    from sc3env import ENV_ID
    from sc3env.provenance import package_versions

    env = gym.make(ENV_ID, **env_kwargs)
    try:
        scenario = dataclasses.asdict(env.unwrapped.scenario)
    finally:
        env.close()
    versions = package_versions()
    return json.dumps(
        {
            "scheme": name,
            "env": env_kwargs,
            "scenario": scenario,
            "seeds": [int(s) for s in seeds],
            "steps": n_steps,
            "code": _source_digest(Path(__file__).resolve().parents[1]),
            "versions": {k: versions.get(k) for k in ("numpy", "scipy", "cvxpy", "gymnasium")},
        },
        sort_keys=True,
        default=_jsonable,
    )


def _read_cached_cost(path: Path, key: str) -> float | None:
    """The cached cost, or ``None`` (with a warning) if the file is corrupt, is for another
    key, or holds a cost that is not a positive finite number (a reference must divide)."""
    try:
        data = json.loads(path.read_text())
        cost = float(data["cost"])
        same = data["key"] == key
    except (OSError, ValueError, KeyError, TypeError) as exc:
        warnings.warn(f"{path}: unreadable scheme-cost cache ({exc}); recomputing", stacklevel=3)
        return None
    if not same:
        warnings.warn(f"{path}: cache entry for another setup; recomputing", stacklevel=3)
        return None
    if not (np.isfinite(cost) and cost > 0):
        warnings.warn(f"{path}: cached cost {cost!r} is not > 0; recomputing", stacklevel=3)
        return None
    return cost


def scheme_costs(
    names: Sequence[str],
    env_kwargs: dict[str, Any],
    seeds: Sequence[int],
    n_steps: int | None,
    cache_dir: str | Path | None = None,
) -> dict[str, float]:
    """Each scheme's mean summed excess cost on ``seeds`` (built with its ``env_options``
    on top of ``env_kwargs``: same seeds, same channel traces). Cached in ``cache_dir``,
    keyed by content (:func:`scheme_cache_key`); a bad cache file is recomputed."""
    from baselines.schemes import SCHEMES

    out: dict[str, float] = {}
    for name in names:
        cls = SCHEMES[name]
        kwargs = {**env_kwargs, **cls.env_options}
        path = None
        key = ""
        if cache_dir is not None:
            key = scheme_cache_key(name, kwargs, seeds, n_steps)
            digest = hashlib.sha256(key.encode()).hexdigest()[:20]
            path = Path(cache_dir) / f"{name}-{digest}.json"
            if path.exists():
                cached = _read_cached_cost(path, key)
                if cached is not None:
                    out[name] = cached
                    continue
        cost = evaluate_policy_cost(cls, kwargs, seeds, n_steps).cost
        out[name] = cost
        if path is not None and np.isfinite(cost) and cost > 0:
            atomic_write_text(path, json.dumps({"key": key, "cost": cost}))
    return out


def relative_gap(cost: float, reference: float) -> float:
    """``(cost - reference) / reference``; a reference that is not a positive finite number
    gives no gap (``ValueError``), never a division by zero or a NaN."""
    if not (np.isfinite(reference) and reference > 0):
        raise ValueError(
            f"{REFERENCE}'s excess cost is {reference!r}: a relative gap needs a positive "
            "reference (is the cell so wide that no loop pays any excess?)"
        )
    return (float(cost) - reference) / reference


def save_checkpoint(
    folder: str | Path,
    model: Any,
    config: dict[str, Any],
    venv: VecEnv,
    *,
    extra_files: dict[str, str] | None = None,
    replay_buffer: bool = False,
) -> Path:
    """A complete checkpoint (the agent in the safe format, ``extra_files`` texts,
    optionally the replay buffer as ``replay_buffer.npz``), published at once by a folder
    rename."""

    def fill(tmp: Path) -> None:
        save_agent(tmp, model, config, venv)
        for name, text in (extra_files or {}).items():
            (tmp / name).write_text(text)
        if replay_buffer and getattr(model, "replay_buffer", None) is not None:
            save_replay_buffer_npz(model.replay_buffer, tmp / REPLAY_BUFFER)

    return atomic_dir(Path(folder), fill)


REPLAY_BUFFER = "replay_buffer.npz"
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def save_replay_buffer_npz(buffer: Any, path: str | Path) -> None:
    """An SB3 ``ReplayBuffer``'s arrays and position as ``.npz`` (no pickle)."""
    arrays = {
        k: np.asarray(getattr(buffer, k))
        for k in _BUFFER_ARRAYS
        if getattr(buffer, k, None) is not None
    }
    arrays["pos_full"] = np.asarray([int(buffer.pos), int(bool(buffer.full))], dtype=np.int64)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def load_replay_buffer_npz(buffer: Any, path: str | Path) -> None:
    """Fill ``buffer`` (same shapes) from :func:`save_replay_buffer_npz` (pickle refused)."""
    with np.load(path, allow_pickle=False) as data:
        for key in _BUFFER_ARRAYS:
            if key in data.files:
                target = getattr(buffer, key)
                if target.shape != data[key].shape:
                    raise ValueError(
                        f"{path}: {key} has shape {data[key].shape}, the buffer {target.shape}"
                    )
                target[...] = data[key]
        pos, full = (int(v) for v in data["pos_full"])
    buffer.pos = pos
    buffer.full = bool(full)


def _csv_text(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=EVAL_FIELDS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def read_eval_csv(path: str | Path) -> list[dict[str, float]]:
    with open(path, newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def plot_learning_curve(
    rows: Sequence[dict[str, Any]],
    baselines: dict[str, float],
    path: str | Path,
    *,
    title: str = "",
    target_gap: float | None = 0.03,
) -> None:
    """Gap to the reference vs timesteps (symlog %), the schemes' gaps as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ref = baselines.get(REFERENCE)
    if rows:
        x = [r["timesteps"] for r in rows]
        y = [100.0 * r["gap"] for r in rows]
        ax.plot(x, y, "o-", color="black", ms=3, lw=1.5, label="agent (deterministic)")
    colors = iter(["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"])
    if ref:
        for name, cost in baselines.items():
            if name == REFERENCE:
                continue
            ax.axhline(
                100.0 * (cost - ref) / ref,
                ls="--",
                lw=1.2,
                color=next(colors),
                label=f"{name} ({cost:.3g})",
            )
        ax.axhline(0.0, color="gray", lw=0.8, label=f"{REFERENCE} ({ref:.3g})")
    if target_gap is not None:
        ax.axhline(100.0 * target_gap, color="tab:red", ls=":", lw=1.0, label="3% bar")
    ax.set_yscale("symlog", linthresh=1.0)
    lowest = min([100.0 * r["gap"] for r in rows], default=0.0)
    ax.set_ylim(bottom=min(-1.0, 1.5 * lowest))
    ax.set_xlabel("timesteps")
    ax.set_ylabel(f"excess-cost gap to {REFERENCE} (%)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    data = buf.getvalue()
    atomic_write_bytes(path, lambda tmp: Path(tmp).write_bytes(data))


class HeldOutEval(BaseCallback):
    """Every ``eval_freq`` timesteps: deterministic episodes on ``seeds``, the gap to the
    reference (``(cost - ref) / ref``), TensorBoard scalars (``eval/*``), ``evals.csv``,
    ``learning_curve.png`` and the best agent so far in ``run_dir/best``. Every
    ``checkpoint_freq`` timesteps: an atomic checkpoint in ``run_dir/checkpoints/``."""

    def __init__(
        self,
        *,
        run_dir: Path,
        env_kwargs: dict[str, Any],
        seeds: Sequence[int],
        n_steps: int | None,
        baselines: dict[str, float],
        config: Callable[[], dict[str, Any]],
        eval_freq: int,
        checkpoint_freq: int,
        keep_checkpoints: int = 2,
        history: Sequence[dict[str, float]] = (),
        save_replay_buffer: bool = False,
        verbose: int = 0,
        should_stop: Callable[[], bool] | None = None,
    ) -> None:
        super().__init__(verbose)
        self.run_dir = Path(run_dir)
        self.env_kwargs = dict(env_kwargs)
        self.seeds = tuple(int(s) for s in seeds)
        self.n_steps = n_steps
        self.baselines = dict(baselines)
        self.reference = float(baselines[REFERENCE])
        self.config = config
        self.eval_freq = int(eval_freq)
        self.checkpoint_freq = int(checkpoint_freq)
        self.keep_checkpoints = int(keep_checkpoints)
        self.rows: list[dict[str, float]] = list(history)
        self.save_replay_buffer = save_replay_buffer
        # Polled every step: True ends learn() cleanly (train.py's Ctrl-C handling).
        self.should_stop = should_stop
        self.best_cost = min((r["summed_excess_cost"] for r in self.rows), default=np.inf)
        self.t0 = time.perf_counter()
        self.wall_offset = float(self.rows[-1]["wall_s"]) if self.rows else 0.0
        self._next_eval = 0
        self._next_ckpt = 0

    # -- SB3 hooks ---------------------------------------------------------------------
    def _on_training_start(self) -> None:
        n = self.num_timesteps
        self._next_eval = n if not self.rows or self.rows[-1]["timesteps"] < n else n + 1
        self._next_ckpt = n + self.checkpoint_freq
        if self.eval_freq > 0 and self._next_eval == n:
            self.evaluate()

    def _on_rollout_end(self) -> None:
        # SB3's rollout/ep_rew_mean is an episode's sum (horizon x the per-cycle reward);
        # this is the same training episodes in the env's per-cycle unit.
        episodes = list(getattr(self.model, "ep_info_buffer", None) or [])
        if episodes:
            per_cycle = [float(ep["r"]) / max(float(ep["l"]), 1.0) for ep in episodes]
            self.logger.record("rollout/env_reward_per_cycle", float(np.mean(per_cycle)))

    def _on_step(self) -> bool:
        n = self.num_timesteps
        if self.eval_freq > 0 and n >= self._next_eval:
            self.evaluate()
        if self.checkpoint_freq > 0 and n >= self._next_ckpt:
            self.checkpoint()
            self._next_ckpt = (n // self.checkpoint_freq + 1) * self.checkpoint_freq
        return not (self.should_stop is not None and self.should_stop())

    # -- work --------------------------------------------------------------------------
    @property
    def wall_s(self) -> float:
        return self.wall_offset + time.perf_counter() - self.t0

    def agent(self) -> TrainedAgent:
        return current_agent(self.model, self.training_env, self.config())

    def evaluate(self) -> dict[str, float]:
        agent = self.agent()
        summary = evaluate_policy_cost(lambda env: agent, self.env_kwargs, self.seeds, self.n_steps)
        gap = relative_gap(summary.cost, self.reference)
        row = {
            "timesteps": float(self.num_timesteps),
            "wall_s": round(self.wall_s, 2),
            "summed_excess_cost": summary.cost,
            "reference_cost": self.reference,
            "gap": gap,
            "unstable_fraction": summary.unstable_fraction,
            "mean_reward": summary.mean_reward,
        }
        self.rows.append(row)
        self._next_eval = (self.num_timesteps // self.eval_freq + 1) * self.eval_freq
        self.logger.record("eval/summed_excess_cost", summary.cost)
        self.logger.record("eval/gap_to_joint_optimal", gap)
        self.logger.record("eval/unstable_fraction", summary.unstable_fraction)
        # The env's own reward unit: -sum_k excess_k / K per cycle (mean over cycles/seeds).
        self.logger.record("eval/env_reward_per_cycle", summary.mean_reward)
        self.logger.dump(self.num_timesteps)
        self.write_history()
        if summary.cost < self.best_cost:
            self.best_cost = summary.cost
            save_agent_atomic(self.run_dir / "best", self.model, self.config(), self.training_env)
        if self.verbose:
            print(
                f"[eval] t={self.num_timesteps} cost={summary.cost:.4f} "
                f"gap={100 * gap:+.2f}% ({self.wall_s:.0f}s)",
                flush=True,
            )
        return row

    def write_history(self) -> None:
        atomic_write_text(self.run_dir / "evals.csv", _csv_text(self.rows))
        plot_learning_curve(
            self.rows,
            self.baselines,
            self.run_dir / "learning_curve.png",
            title=str(self.config().get("run_name", "")),
        )

    def checkpoint(self) -> Path:
        name = f"ckpt_{self.num_timesteps:010d}"
        folder = save_checkpoint(
            self.run_dir / "checkpoints" / name,
            self.model,
            self.config(),
            self.training_env,
            extra_files={"evals.csv": _csv_text(self.rows)},
            replay_buffer=self.save_replay_buffer,
        )
        old = sorted((self.run_dir / "checkpoints").glob("ckpt_*"))
        for stale in old[: max(0, len(old) - self.keep_checkpoints)]:
            shutil.rmtree(stale, ignore_errors=True)
        return folder


def current_agent(model: Any, venv: VecEnv, config: dict[str, Any]) -> TrainedAgent:
    """The model as a :class:`TrainedAgent` with a snapshot of the current normalization."""
    import copy

    norm = venv if isinstance(venv, VecNormalize) else None
    return TrainedAgent(
        model=model,
        config=config,
        obs_rms=copy.deepcopy(norm.obs_rms) if norm is not None and norm.norm_obs else None,
        clip_obs=float(norm.clip_obs) if norm is not None else 10.0,
        epsilon=float(norm.epsilon) if norm is not None else 1e-8,
        name=str(config.get("run_name", "agent")),
    )
