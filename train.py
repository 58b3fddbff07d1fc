"""Train a stable-baselines3 scheduler on sc3env and watch its gap to the optimum.

``python train.py --algo ppo --scenario default --timesteps 1000000 --seed 0 --out runs``

Every env kwarg is reachable (``--env key=value``, repeated; values parsed as YAML), and
every hyperparameter (``--hyper key=value``; dotted keys reach nested dicts, e.g.
``--hyper policy_kwargs.log_std_init=-2``) on top of ``agents/hyperparams.yaml``. A run
folder ``OUT/<run_name>`` (``env__exp__seed__time``, CleanRL style) receives:

* ``model.zip``, ``vecnormalize.pkl``, ``config.json`` (args, resolved env kwargs and
  hyperparameters, seeds, command line, package versions, timings, final results): a
  folder :func:`agents.load_agent` (and ``evaluate.py compare --agents``) reads;
* ``best/`` (the best agent on the held-out evaluation seeds), ``checkpoints/ckpt_*``
  (atomic, resumable with ``--resume``), ``tb/`` (TensorBoard), ``evals.csv`` and
  ``learning_curve.png`` (the gap to ``JointOptimal`` vs timesteps, the schemes' gaps as
  horizontal lines).

Evaluation runs the deterministic policy on fixed held-out seeds (disjoint from the training
envs' seeds ``seed .. seed + n_envs - 1``) and reports the summed excess cost and its gap to
``JointOptimal`` on the same channel traces; the schemes' costs are computed once. At the
end, the final and best agents are also scored on separate *test* seeds (never used for
selection): that is the number to quote.

``--timesteps`` is the run's total: ``--resume CKPT --timesteps N`` continues a checkpoint's
count (and its VecNormalize statistics, eval history and, if saved, SAC replay buffer) up
to ``N``, using the checkpoint's algorithm, env kwargs and hyperparameters; ``--hyper``
overrides on resume change them for the rest of the run (a fine-tuning stage: e.g.
``--hyper reward_transform=none --hyper learning_rate=lin_1e-4``; a new training reward
restarts the reward-scale statistics; ``policy_kwargs`` and ``structure`` cannot change).

``--structure requirement`` (the default for PPO in stationary mode, from the hyperparameter
file) trains through :mod:`agents.structured`: each loop first gets the bandwidth it needs
to beat its penalty, computed from the observed gains, and the policy splits the rest; it is
recorded in ``config.json`` and restored by :func:`agents.load_agent`.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import platform
import re
import shlex
import signal
import sys
import time
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sc3env.provenance import package_versions

ENV_SHORT = "MultiLoop-v0"


@dataclass(frozen=True)
class Args:
    """Command-line arguments of ``train.py`` (argparse is generated from these fields)."""

    algo: str = "ppo"
    """stable-baselines3 algorithm: ppo, sac, td3 or a2c"""
    scenario: str = "default"
    """scenario preset or TOML/YAML path (the env's ``scenario``)"""
    cost_mode: str = "stationary"
    """``stationary`` (the paper's bound) or ``dynamic`` (entropy-power recursion)"""
    env: tuple[str, ...] = ()
    """extra env kwargs ``key=value`` (repeatable; YAML values), e.g. ``--env n_loops=8``"""
    hyper: tuple[str, ...] = ()
    """hyperparameter overrides ``key=value`` (repeatable; YAML values; dotted = nested)"""
    hyperparams_file: str = ""
    """hyperparameter YAML (empty: ``agents/hyperparams.yaml``)"""
    structure: str = ""
    """action structure: ``none`` or ``requirement`` (per-loop bandwidth floors from the
    observed gains, ``agents/structured.py``); empty: the hyperparameter file's
    ``structure`` (the same as ``--hyper structure=...``)"""
    timesteps: int = 100_000
    """total environment steps of the run (with --resume: the total including the
    checkpoint's)"""
    seed: int = 0
    """seed of the model and of the training envs (env i: ``seed + i``)"""
    out: str = "runs"
    """parent folder of the run folder"""
    run_name: str = ""
    """run folder name (empty: ``MultiLoop-v0__<exp>__<seed>__<unix time>``)"""
    exp_name: str = ""
    """experiment name in the run name (empty: ``<algo>_<scenario>_<cost_mode>``)"""
    n_envs: int = 0
    """parallel training envs (0: the hyperparameter file's ``n_envs``)"""
    vec_env: str = "subproc"
    """``subproc`` (worker processes, to use several cores) or ``dummy`` (in process)"""
    torch_threads: int = 1
    """torch CPU threads of the learner"""
    device: str = "cpu"
    """torch device"""
    eval_freq: int = 20_000
    """evaluate every this many timesteps (0: only at start and end)"""
    eval_seeds: tuple[int, ...] = tuple(range(1_000_000, 1_000_005))
    """held-out seeds of the periodic evaluation (reset(seed=s) per episode)"""
    test_seeds: tuple[int, ...] = tuple(range(2_000_000, 2_000_010))
    """held-out seeds of the final score, never used to select a model"""
    eval_steps: int = 200
    """cycles per evaluation episode (0: the scenario's horizon)"""
    baselines: tuple[str, ...] = ("JointOptimal", "PerLoopOptimal", "SumRate", "Static5G")
    """schemes scored on the evaluation seeds (JointOptimal is required: the reference)"""
    checkpoint_freq: int = 100_000
    """write a checkpoint every this many timesteps (0: none)"""
    keep_checkpoints: int = 2
    """how many checkpoints to keep"""
    save_replay_buffer: bool = False
    """also checkpoint an off-policy algorithm's replay buffer (large)"""
    resume: str = ""
    """checkpoint (or run) folder to continue from"""
    progress_bar: bool = True
    """show a progress bar"""
    tensorboard: bool = True
    """write TensorBoard logs to RUN/tb"""
    verbose: int = 1
    """0: quiet; 1: one line per evaluation"""


# -- argparse from the dataclass -----------------------------------------------------------
def _field_docs() -> dict[str, str]:
    """The docstring under each field of :class:`Args` (read from the source)."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(Args))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        doc = getattr(nxt, "value", None) if isinstance(nxt, ast.Expr) else None
        named = isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
        if named and isinstance(doc, ast.Constant):
            docs[node.target.id] = " ".join(str(doc.value).split())  # type: ignore[union-attr]
    return docs


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=(__doc__ or "").split("\n\n")[0],
    )
    hints = typing.get_type_hints(Args)
    docs = _field_docs()
    for f in dataclasses.fields(Args):
        hint = hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        kw: dict[str, Any] = {"help": docs.get(f.name, ""), "dest": f.name}
        if hint is bool:
            kw["action"] = argparse.BooleanOptionalAction
            kw["default"] = f.default
        elif typing.get_origin(hint) is tuple:
            item = typing.get_args(hint)[0]
            if f.name in ("env", "hyper"):
                kw.update(action="append", type=item, default=None, metavar="KEY=VALUE")
            else:
                kw.update(nargs="*", type=item, default=None)
            kw["help"] += f" (default: {' '.join(map(str, f.default)) or 'none'})"
            parser.add_argument(flag, **kw)
            continue
        else:
            if isinstance(hint, types.UnionType):
                hint = next(t for t in typing.get_args(hint) if t is not type(None))
            kw.update(type=hint, default=f.default)
        kw["help"] += f" (default: {f.default!r})" if hint is not bool else ""
        parser.add_argument(flag, **kw)
    return parser


def parse_args(argv: list[str] | None = None) -> Args:
    ns = vars(build_parser().parse_args(argv))
    values = {}
    for f in dataclasses.fields(Args):
        value = ns[f.name]
        if isinstance(f.default, tuple):
            value = f.default if value is None else tuple(value)
        values[f.name] = value
    args = Args(**values)
    validate(args)
    return args


def parse_pairs(pairs: tuple[str, ...], what: str) -> dict[str, Any]:
    """``("a=1", "b=[2, 3]")`` -> ``{"a": 1, "b": [2, 3]}`` (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--{what} expects KEY=VALUE, got {pair!r}")
        out[key.strip()] = _yaml_value(text)
    return out


_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _yaml_value(text: str) -> Any:
    """A YAML scalar or collection; ``5e-4`` is a float (YAML 1.1 would read a string)."""
    if not text.strip():
        return None
    value = yaml.safe_load(text)
    if isinstance(value, str) and _FLOAT.match(value.strip()):
        return float(value)
    return value


def validate(args: Args) -> None:
    from agents.factory import ALGOS

    if args.algo not in ALGOS:
        raise ValueError(f"--algo must be one of {sorted(ALGOS)}, got {args.algo!r}")
    if args.vec_env not in ("subproc", "dummy"):
        raise ValueError(f"--vec-env must be subproc or dummy, got {args.vec_env!r}")
    if args.timesteps < 0 or args.eval_freq < 0 or args.checkpoint_freq < 0:
        raise ValueError("--timesteps, --eval-freq and --checkpoint-freq must be >= 0")
    if not args.eval_seeds:
        raise ValueError("--eval-seeds must name at least one seed")
    if "JointOptimal" not in args.baselines:
        raise ValueError("--baselines must include JointOptimal (the gap's reference)")
    parse_pairs(args.env, "env")
    parse_pairs(args.hyper, "hyper")
    from agents.structured import STRUCTURES

    if args.structure and args.structure not in STRUCTURES:
        raise ValueError(f"--structure must be one of {STRUCTURES}, got {args.structure!r}")


# -- the run -------------------------------------------------------------------------------
def git_commit() -> str:
    import subprocess

    try:
        root = Path(__file__).resolve().parent
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        )
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except OSError:
        return "unknown"


def _resume_folder(path: str) -> Path:
    """A checkpoint folder, a ``model.zip`` (its folder), or a run folder (its newest
    checkpoint, else its final model)."""
    folder = Path(path)
    if folder.name == "model.zip":  # that very model
        return folder.parent
    ckpts = sorted((folder / "checkpoints").glob("ckpt_*"))
    if ckpts:
        return ckpts[-1]
    if (folder / "model.zip").exists():
        return folder
    raise FileNotFoundError(f"--resume: no model.zip or checkpoints in {path}")


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.callbacks import (
        REFERENCE,
        HeldOutEval,
        current_agent,
        evaluate_policy_cost,
        plot_learning_curve,
        read_eval_csv,
        scheme_costs,
    )
    from agents.factory import (
        ALGOS,
        ENV_ID,
        apply_overrides,
        atomic_write_text,
        load_hyperparams,
        make_model,
        make_vec_env,
        resolve_algo_kwargs,
        save_agent,
    )

    torch.set_num_threads(max(1, args.torch_threads))
    started = time.time()

    resume_from: Path | None = _resume_folder(args.resume) if args.resume else None
    previous: dict[str, Any] = {}
    if resume_from is not None:
        previous = json.loads((resume_from / "config.json").read_text())
        algo = str(previous["algo"])
        env_kwargs = dict(previous["env_kwargs"])
        overrides = parse_pairs(args.hyper, "hyper")
        if args.structure:
            overrides["structure"] = args.structure
        hyper = apply_overrides(dict(previous["hyperparams"]), overrides)
        before = previous["hyperparams"]
        for key in ("structure", "structure_kwargs"):
            if key in overrides and hyper.get(key) != before.get(key):
                raise ValueError(
                    f"--resume: {key} cannot change (the policy's spaces depend on it)"
                )
        seed = int(previous["seed"])
    else:
        overrides = {}
        algo = args.algo
        env_kwargs = {
            "scenario": args.scenario,
            "cost_mode": args.cost_mode,
            **parse_pairs(args.env, "env"),
        }
        hyper = load_hyperparams(
            algo,
            scenario=str(env_kwargs["scenario"]),
            cost_mode=str(env_kwargs["cost_mode"]),
            **({"path": args.hyperparams_file} if args.hyperparams_file else {}),
        )
        hyper = apply_overrides(hyper, parse_pairs(args.hyper, "hyper"))
        if args.structure:
            hyper["structure"] = args.structure
        seed = args.seed
    if hyper.get("structure", "none") not in ("none", None, ""):
        from agents.structured import resolve_structure_kwargs

        # Resolved into config.json: the agent keeps its map if the defaults change.
        hyper["structure_kwargs"] = resolve_structure_kwargs(hyper.get("structure_kwargs"))
    n_envs = args.n_envs or int(hyper.get("n_envs", 1))
    hyper["n_envs"] = n_envs
    reward_transform = str(hyper.get("reward_transform", "none"))
    if reward_transform != "none" and env_kwargs.get("cost_mode") != "stationary":
        raise ValueError("reward_transform is only valid in stationary mode (a bandit)")
    train_seeds = set(range(seed, seed + n_envs))
    if train_seeds & set(args.eval_seeds) or train_seeds & set(args.test_seeds):
        raise ValueError("evaluation/test seeds overlap the training envs' seeds")

    exp = args.exp_name or f"{algo}_{Path(str(env_kwargs['scenario'])).stem}_" + str(
        env_kwargs["cost_mode"]
    )
    run_name = args.run_name or f"{ENV_SHORT}__{exp}__{seed}__{int(started)}"
    run_dir = Path(args.out) / run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    eval_steps = args.eval_steps or None
    command = shlex.join([sys.executable, "train.py", *(sys.argv[1:] if argv is None else argv)])

    # The schemes on the held-out seeds, once (cached on disk under OUT).
    t_base = time.perf_counter()
    cache = Path(args.out) / ".scheme_cache"
    baselines = scheme_costs(args.baselines, env_kwargs, args.eval_seeds, eval_steps, cache)
    baseline_s = time.perf_counter() - t_base
    if args.verbose:
        text = ", ".join(f"{k} {v:.4g}" for k, v in baselines.items())
        print(f"[{run_name}] schemes on eval seeds: {text} ({baseline_s:.1f}s)", flush=True)

    venv = make_vec_env(
        env_kwargs,
        n_envs=n_envs,
        seed=seed,
        subprocess=args.vec_env == "subproc" and n_envs > 1,
        normalize=None,
        reward_transform=reward_transform,
        structure=hyper.get("structure"),
        structure_kwargs=hyper.get("structure_kwargs"),
    )
    norm = dict(hyper.get("normalize") or {}) or None
    if norm is not None and "gamma" in hyper:
        # Reward scaling follows the algorithm's discount (gamma = 0: per-step rewards).
        norm.setdefault("gamma", float(hyper["gamma"]))
    history: list[dict[str, float]] = []
    start_timesteps = 0
    if resume_from is not None:
        if (resume_from / "vecnormalize.pkl").exists():
            venv = VecNormalize.load(str(resume_from / "vecnormalize.pkl"), venv)
            venv.training = True
            if "reward_transform" in overrides or "gamma" in overrides:
                # Another training reward: its scale is learnt afresh.
                venv.ret_rms = type(venv.ret_rms)(shape=())
                venv.gamma = float(hyper.get("gamma", venv.gamma))
        elif norm:
            venv = VecNormalize(venv, **norm)
        # --hyper on resume: the algorithm's own values replace the checkpoint's.
        custom = {
            k: v
            for k, v in resolve_algo_kwargs(hyper).items()
            if k in overrides and k != "policy_kwargs"
        }
        model = ALGOS[algo].load(
            resume_from / "model.zip",
            env=venv,
            device=args.device,
            tensorboard_log=str(run_dir / "tb") if args.tensorboard else None,
            custom_objects=custom or None,
        )
        if (resume_from / "replay_buffer.pkl").exists() and hasattr(model, "load_replay_buffer"):
            model.load_replay_buffer(resume_from / "replay_buffer.pkl")
        if (resume_from / "evals.csv").exists():
            history = read_eval_csv(resume_from / "evals.csv")
        start_timesteps = int(model.num_timesteps)
    else:
        if norm:
            venv = VecNormalize(venv, **norm)
        model = make_model(
            algo,
            venv,
            hyper,
            seed=seed,
            tensorboard_log=str(run_dir / "tb") if args.tensorboard else None,
            device=args.device,
        )

    def config(**extra: Any) -> dict[str, Any]:
        return {
            "run_name": run_name,
            "algo": algo,
            "env_id": ENV_ID,
            "env_kwargs": env_kwargs,
            "hyperparams": hyper,
            "seed": seed,
            "train_env_seeds": sorted(train_seeds),
            "eval_seeds": list(args.eval_seeds),
            "test_seeds": list(args.test_seeds),
            "eval_steps": eval_steps,
            "args": dataclasses.asdict(args),
            "command": command,
            "cwd": os.getcwd(),
            "versions": package_versions(),
            "git_commit": git_commit(),
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
            "resumed_from": str(resume_from) if resume_from else None,
            "baselines_eval": baselines,
            "num_timesteps": int(model.num_timesteps),
            **previous.get("lineage", {}),
            **extra,
        }

    callback = HeldOutEval(
        run_dir=run_dir,
        env_kwargs=env_kwargs,
        seeds=args.eval_seeds,
        n_steps=eval_steps,
        baselines=baselines,
        config=config,
        eval_freq=args.eval_freq or max(args.timesteps, 1),
        checkpoint_freq=args.checkpoint_freq,
        keep_checkpoints=args.keep_checkpoints,
        history=history,
        save_replay_buffer=args.save_replay_buffer,
        verbose=args.verbose,
    )
    remaining = max(0, args.timesteps - start_timesteps)
    t_train = time.perf_counter()
    # SIGTERM ends the run like Ctrl-C: a checkpoint to resume from, workers closed.
    previous_handler = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        model.learn(
            total_timesteps=remaining,
            callback=callback,
            progress_bar=args.progress_bar,
            reset_num_timesteps=resume_from is None,
            tb_log_name="run",
        )
    except KeyboardInterrupt:
        folder = callback.checkpoint()
        print(f"[{run_name}] interrupted at {model.num_timesteps}; checkpoint {folder}")
        venv.close()
        return 130
    except BaseException:
        venv.close()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
    train_s = time.perf_counter() - t_train
    if not callback.rows or callback.rows[-1]["timesteps"] < model.num_timesteps:
        callback.evaluate()
    final_eval = callback.rows[-1]

    # Test seeds: the final and the best agent, plus the reference on the same traces.
    test_steps = eval_steps
    test_base = scheme_costs(args.baselines, env_kwargs, args.test_seeds, test_steps, cache)
    ref = test_base[REFERENCE]
    final_agent = current_agent(model, venv, config())
    final_test = evaluate_policy_cost(
        lambda env: final_agent, env_kwargs, args.test_seeds, test_steps
    ).cost
    results: dict[str, Any] = {
        "train_wall_s": round(train_s, 1),
        "total_wall_s": round(time.time() - started, 1),
        "baseline_eval_s": round(baseline_s, 1),
        "timesteps_this_run": int(model.num_timesteps - start_timesteps),
        "final_eval": final_eval,
        "test": {
            "schemes": test_base,
            "final_cost": final_test,
            "final_gap": (final_test - ref) / ref,
        },
    }
    if (run_dir / "best" / "model.zip").exists():
        from agents.factory import load_agent

        best = load_agent(run_dir / "best")
        best_test = evaluate_policy_cost(lambda env: best, env_kwargs, args.test_seeds, test_steps)
        results["test"]["best_cost"] = best_test.cost
        results["test"]["best_gap"] = (best_test.cost - ref) / ref
    save_agent(run_dir, model, config(results=results), venv)
    plot_learning_curve(callback.rows, baselines, run_dir / "learning_curve.png", title=run_name)
    atomic_write_text(run_dir / "results.json", json.dumps(results, indent=2, default=str))
    if args.verbose:
        t = results["test"]
        print(
            f"[{run_name}] {model.num_timesteps} timesteps, train {train_s:.0f}s; test seeds: "
            f"final {t['final_cost']:.4f} (gap {100 * t['final_gap']:+.2f}%), "
            f"{REFERENCE} {ref:.4f}; saved to {run_dir}",
            flush=True,
        )
    venv.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
