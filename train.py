"""Train a stable-baselines3 scheduler on sc3env and watch its gap to the optimum.

``python train.py --algo ppo --scenario default --timesteps 1000000 --seed 0 --out runs``

Every env kwarg is reachable (``--env key=value``, repeated; values parsed as YAML), and
every hyperparameter (``--hyper key=value``; dotted keys reach nested dicts, e.g.
``--hyper policy_kwargs.log_std_init=-2``) on top of ``agents/hyperparams.yaml``. A run
folder ``OUT/<run_name>`` (``env__exp__seed__time``, CleanRL style) receives:

* the agent in a format that loads without unpickling (:func:`agents.save_agent`:
  ``policy.safetensors``, ``agent.json`` with the normalization statistics,
  ``training_state.pt``, ``manifest.json`` with the files' hashes; SB3's ``model.zip`` for
  ``trusted=True`` only) and ``config.json`` (args, resolved env kwargs and
  hyperparameters, seeds, command line, package versions, timings, final results, and
  ``status``: ``complete`` or ``interrupted``): a folder :func:`agents.load_agent` (and
  ``evaluate.py compare --agents``) reads;
* ``best/`` (the best agent on the held-out evaluation seeds), ``checkpoints/ckpt_*``
  (both published by a folder rename; resumable with ``--resume``), ``tb/`` (TensorBoard,
  in the env's reward units: ``docs/training.md``), ``evals.csv``, ``results.json`` (strict
  JSON) and ``learning_curve.png`` (the gap to ``JointOptimal`` vs timesteps, the schemes'
  gaps as horizontal lines).

Evaluation runs the deterministic policy on fixed held-out seeds (disjoint from the training
envs' seeds ``seed .. seed + n_envs - 1``) and reports the summed excess cost and its gap to
``JointOptimal`` on the same channel traces; the schemes' costs are computed once. At the
end, the final and best agents are also scored on separate *test* seeds (never used for
selection): that is the number to quote.

``--train-env key=value`` (repeated) sets env kwargs of the training envs only, over
``--env``: a training distribution wider than the target (``--train-env
shadowing_std_db=11`` shows shadows of 15 dB or more about three times as often). The
evaluation, test and scheme envs and the agent's recorded ``env_kwargs`` stay the
target's; the overrides go to ``config.json`` as ``train_env_kwargs``. The spaces and a
structured policy's map must not change (refused otherwise).

``--timesteps`` is the run's total: ``--resume CKPT --timesteps N`` continues a checkpoint's
count (and its VecNormalize statistics, optimizer states, eval history and, if saved, SAC
replay buffer) up to ``N``, from the safe files only (``--trusted-resume`` for an old
pickle-based checkpoint), using the checkpoint's algorithm, env kwargs and hyperparameters
(an ``--algo``, ``--scenario``, ``--cost-mode``, ``--seed`` or ``--env`` that differs from
them is refused); ``--hyper``
overrides on resume change them for the rest of the run (a fine-tuning stage: e.g.
``--hyper reward_transform=none --hyper learning_rate=lin_1e-4``; a new training reward
restarts the reward-scale statistics; ``policy_kwargs`` and ``structure`` cannot change).

``--structure requirement`` (the default for PPO in stationary mode, from the hyperparameter
file) trains through :mod:`agents.structured`: each loop first gets the bandwidth it needs
to beat its penalty, computed from the observed gains, and the policy splits the rest; it is
recorded in ``config.json`` and restored by :func:`agents.load_agent`. It needs per-loop CPUs
and closed-form times: other setups stop before any scoring, saying to use ``none``.

``--tune-seeds 0 1 2`` and/or ``--tune-grid KEY=v1,v2 ...`` run one such run per seed and
grid point as Ray Tune trials (``ray.tune.Tuner``, a grid search; ``--ray-address HOST:PORT``
of a cluster; none: a local Ray), in ``OUT/<run_name>/trials/`` (Tune's own experiment in
``OUT/<run_name>/ray_tune/``), and report the best trial by its held-out gap to
``JointOptimal`` (``tune.json``, ``tune.md``): :mod:`evaluation.tune`, ``docs/ray.md``.

Errors in the arguments or the configuration print one line naming the flag, file or field
and exit with status 2 (no run folder is left); ``--debug`` shows the traceback. Ctrl-C or
SIGTERM: training stops after the current step, a checkpoint and the run's model are saved
labelled ``interrupted``, the workers are closed, exit status 130.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import re
import shlex
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro
import yaml

from sc3env.provenance import git_commit, package_versions

ENV_SHORT = "MultiLoop-v0"

KeyValues = Annotated[
    tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="KEY=VALUE")
]
"""A repeatable ``--flag KEY=VALUE`` (one pair per flag)."""


@dataclass(frozen=True)
class Args:
    """Command-line arguments of ``train.py``: one flag per field (``--field-name``), its
    docstring the help (parsed by tyro through :func:`evaluation.cli.parse`)."""

    algo: str = "ppo"
    """stable-baselines3 algorithm: ppo, sac, td3 or a2c"""
    scenario: str = "default"
    """scenario preset or TOML/YAML path (the env's ``scenario``)"""
    cost_mode: str = "stationary"
    """``stationary`` (the paper's bound) or ``dynamic`` (entropy-power recursion)"""
    env: KeyValues = ()
    """extra env kwargs ``key=value`` (repeatable; YAML values), e.g. ``--env n_loops=8``"""
    train_env: KeyValues = ()
    """env kwargs of the training envs only, over ``--env`` (repeatable): a training
    distribution wider than the target env, e.g. ``--train-env shadowing_std_db=11`` shows
    deep shadows more often. The evaluation, test and scheme envs, the agent's recorded env
    (``env_kwargs``) and its deployment keep ``--env``'s; the observation and action spaces
    (and a structured policy's map) must not change, and ``scenario``/``cost_mode`` cannot
    be set here"""
    hyper: KeyValues = ()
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
    vec_env: str = "batched"
    """``batched`` (the envs stepped as one batch in process: the fastest, the same training
    as the others), ``subproc`` (one worker process per env) or ``dummy`` (one by one)"""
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
    """checkpoint (or run) folder to continue from (safe format: nothing is unpickled)"""
    trusted_resume: bool = False
    """resume from an old pickle-based checkpoint (SB3 ``model.zip``, ``vecnormalize.pkl``):
    unpickling runs code from the files, so only for checkpoints you made yourself"""
    progress_bar: bool = True
    """show a progress bar"""
    tensorboard: bool = True
    """write TensorBoard logs to RUN/tb"""
    verbose: int = 1
    """0: quiet; 1: one line per evaluation"""
    debug: bool = False
    """show the traceback of a configuration or argument error (default: one line, exit 2)"""
    tune_seeds: tuple[int, ...] = ()
    """run one trial per seed (and grid point) as Ray Tune trials (``evaluation/tune.py``,
    ``docs/ray.md``): ``OUT/<run_name>/trials/<trial>/`` plus ``tune.json``/``tune.md``,
    the best trial by its held-out gap to JointOptimal"""
    tune_grid: tuple[str, ...] = ()
    """hyperparameter grid of the trials, ``KEY=v1,v2`` each (``--tune-grid
    learning_rate=1e-4,3e-4 gamma=0,0.5``): one trial per grid point and seed"""
    tune_cpus: int = 1
    """CPUs Ray reserves for each trial"""
    ray_address: str = ""
    """Ray head node ``HOST:PORT`` that runs the trials (empty: a local Ray of this machine)"""


# -- the command line, from the dataclass (tyro: evaluation.cli.parse) ---------------------
PROG = "train.py"
DESCRIPTION = (__doc__ or "").split("\n\n")[0]


def explicit_flags(argv: list[str]) -> set[str]:
    """The :class:`Args` fields given on the command line (whatever their value: the
    ``--resume`` checks refuse a given flag that differs from the checkpoint's)."""
    from evaluation.cli import given_fields

    return given_fields(Args, argv)


def check_run_name(name: str) -> None:
    """A run name is one folder name inside ``--out``: no separators, no ``..``."""
    if not name:
        return
    if name in (".", "..") or "/" in name or "\\" in name or os.sep in name or "\0" in name:
        raise ValueError(
            f"--run-name must be a single folder name inside --out, got {name!r} "
            "(use --out to choose where runs go)"
        )


def parse_args(argv: list[str] | None = None) -> Args:
    """:class:`Args` from the command line, checked (:func:`validate`). A parse error prints
    one line and exits 2 (``SystemExit``); a bad value raises ``ValueError`` naming the
    flag."""
    from evaluation.cli import parse

    args = parse(Args, argv, prog=PROG, description=DESCRIPTION)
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
    """Every argument checked before any work (``ValueError`` naming the flag)."""
    from agents.factory import ALGOS
    from baselines.schemes import SCHEMES

    if args.algo not in ALGOS:
        raise ValueError(f"--algo must be one of {sorted(ALGOS)}, got {args.algo!r}")
    if args.vec_env not in ("batched", "subproc", "dummy"):
        raise ValueError(f"--vec-env must be batched, subproc or dummy, got {args.vec_env!r}")
    for flag in ("timesteps", "eval_freq", "checkpoint_freq", "eval_steps", "n_envs"):
        if getattr(args, flag) < 0:
            name = "--" + flag.replace("_", "-")
            raise ValueError(f"{name} must be >= 0, got {getattr(args, flag)}")
    if args.keep_checkpoints < 1:
        raise ValueError(
            f"--keep-checkpoints must be >= 1 (0 would delete every checkpoint, the one written "
            f"on interrupt too), got {args.keep_checkpoints}"
        )
    if args.torch_threads < 1:
        raise ValueError(f"--torch-threads must be >= 1, got {args.torch_threads}")
    if not args.eval_seeds:
        raise ValueError("--eval-seeds must name at least one seed")
    if not args.test_seeds:
        raise ValueError("--test-seeds must name at least one seed (the final score)")
    if "JointOptimal" not in args.baselines:
        raise ValueError("--baselines must include JointOptimal (the gap's reference)")
    unknown = [b for b in args.baselines if b not in SCHEMES]
    if unknown:
        raise ValueError(f"--baselines: unknown scheme(s) {unknown}; known: {sorted(SCHEMES)}")
    check_run_name(args.run_name)
    parse_pairs(args.env, "env")
    parse_pairs(args.hyper, "hyper")
    from agents.structured import STRUCTURES

    if args.structure and args.structure not in STRUCTURES:
        raise ValueError(f"--structure must be one of {STRUCTURES}, got {args.structure!r}")
    if not (args.tune_seeds or args.tune_grid) and (args.ray_address or args.tune_cpus != 1):
        raise ValueError("--ray-address and --tune-cpus apply to --tune-seeds/--tune-grid only")


# -- the run -------------------------------------------------------------------------------
def _resume_folder(path: str) -> Path:
    """A checkpoint folder, a file in it (``model.zip``, ``manifest.json``, ...), or a run
    folder (its newest checkpoint, else its final model)."""
    folder = Path(path)
    if folder.is_file():  # that very agent
        return folder.parent
    ckpts = sorted((folder / "checkpoints").glob("ckpt_*"))
    if ckpts:
        return ckpts[-1]
    if (folder / "config.json").exists():
        return folder
    raise FileNotFoundError(f"--resume: no checkpoint or saved agent in {path}")


class ConfigError(ValueError):
    """A configuration or argument error: one line, exit status 2 (``--debug``: traceback)."""


class _Stop:
    """SIGINT/SIGTERM: while training, stop after the current step (the callback returns
    False, so no worker is cut off mid-message); in any other phase, or on a second signal,
    ``KeyboardInterrupt``."""

    def __init__(self) -> None:
        import threading

        self.training = False
        self.requested = False
        self.main_thread = threading.current_thread() is threading.main_thread()

    def __call__(self, signum: int, frame: Any) -> None:
        if self.training and not self.requested:
            self.requested = True
            print("[train.py] stopping after this step (again to abort now)", file=sys.stderr)
            return
        raise KeyboardInterrupt


def _json(value: Any) -> str:
    from evaluation.outputs import json_safe

    return json.dumps(json_safe(value), indent=2, allow_nan=False)


def _check_env(env_kwargs: dict[str, Any]) -> None:
    """Build the env once (cheap): a bad scenario or env kwarg fails before any scoring."""
    import gymnasium as gym

    import sc3env  # noqa: F401
    from sc3env import ENV_ID

    scenario = str(env_kwargs.get("scenario", ""))
    try:
        gym.make(ENV_ID, **env_kwargs).close()
    except (ValueError, TypeError, OSError) as exc:
        text = " ".join(str(exc).split())
        where = f"scenario {scenario}: " if Path(scenario).suffix and scenario not in text else ""
        raise ConfigError(f"{where}{text}") from exc


def _check_train_env(
    env_kwargs: dict[str, Any], train_env: dict[str, Any], hyper: dict[str, Any]
) -> None:
    """``--train-env`` may widen the training distribution, not change the task: the
    trained policy must act on the target env (same spaces, same requirement map)."""
    import gymnasium as gym

    from agents.structured import structure_map
    from sc3env import ENV_ID

    for key in ("scenario", "cost_mode"):
        if key in train_env:
            raise ConfigError(
                f"--train-env {key}: the training envs take the target's {key} "
                f"(set it with --{key.replace('_', '-')})"
            )
    merged = {**env_kwargs, **train_env}
    _check_env(merged)
    target, wide = gym.make(ENV_ID, **env_kwargs), gym.make(ENV_ID, **merged)
    try:
        for what in ("observation_space", "action_space"):
            if getattr(target, what) != getattr(wide, what):
                raise ConfigError(
                    f"--train-env {', '.join(sorted(train_env))}: changes the env's {what} "
                    "(the policy could not act on the target env; use --env)"
                )
    finally:
        target.close()
        wide.close()
    name, opts = hyper.get("structure"), hyper.get("structure_kwargs")
    target_map, wide_map = structure_map(name, env_kwargs, opts), structure_map(name, merged, opts)
    if target_map is not None and not target_map.same_configuration(wide_map):
        raise ConfigError(
            f"--train-env {', '.join(sorted(train_env))}: changes the requirement map's "
            "static configuration (the deployed agent would have another map; use --env)"
        )


def _check_structure(hyper: dict[str, Any], env_kwargs: dict[str, Any]) -> None:
    """A structure that cannot handle the setup fails now, saying what to use instead."""
    from agents.structured import structure_map

    name = hyper.get("structure")
    try:
        structure_map(name, env_kwargs, hyper.get("structure_kwargs"))
    except ValueError as exc:
        raise ConfigError(
            f"structure {name!r} cannot train on this setup: {exc}; use --structure none "
            "(the plain action map handles a shared CPU and time control)"
        ) from exc


def _different(given: Any, recorded: Any) -> bool:
    return json.dumps(given, sort_keys=True, default=str) != json.dumps(
        recorded, sort_keys=True, default=str
    )


def _check_resume_flags(args: Args, given: set[str], previous: dict[str, Any]) -> None:
    """``--resume`` continues the checkpoint's run: a flag that names another algorithm,
    env or seed would be ignored, so it is refused."""
    rec_env = dict(previous.get("env_kwargs", {}))
    checks = {
        "algo": (args.algo, previous.get("algo")),
        "scenario": (args.scenario, rec_env.get("scenario")),
        "cost_mode": (args.cost_mode, rec_env.get("cost_mode")),
        "seed": (args.seed, previous.get("seed")),
    }
    for flag, (value, recorded) in checks.items():
        if flag in given and _different(value, recorded):
            raise ConfigError(
                f"--resume continues the checkpoint's run, whose {flag} is {recorded!r}: "
                f"--{flag.replace('_', '-')} {value!r} would be ignored (drop it, or start a "
                "new run without --resume)"
            )
    if "env" in given:
        env = parse_pairs(args.env, "env")
        changed = [k for k, v in env.items() if _different(v, rec_env.get(k))]
        if changed:
            raise ConfigError(
                f"--resume keeps the checkpoint's env kwargs: --env {', '.join(changed)} "
                "differs from them (drop it, or start a new run)"
            )
    if "train_env" in given:
        train_env = parse_pairs(args.train_env, "train-env")
        if _different(train_env, dict(previous.get("train_env_kwargs") or {})):
            raise ConfigError(
                "--resume keeps the checkpoint's training envs: --train-env differs from its "
                "train_env_kwargs (drop it, or start a new run)"
            )
    if "hyperparams_file" in given:
        raise ConfigError(
            "--resume keeps the checkpoint's hyperparameters: use --hyper KEY=VALUE to change "
            "one, not --hyperparams-file"
        )


def main(argv: list[str] | None = None) -> int:
    """The CLI: configuration and argument errors print one line and return 2 (``--debug``:
    the traceback); Ctrl-C/SIGTERM return 130 after saving what was trained."""
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        try:
            args = parse_args(argv)
        except SystemExit as exc:  # --help (0) or a parse error, already printed (2)
            return exc.code if isinstance(exc.code, int) else 2
        if args.tune_seeds or args.tune_grid:  # trials on Ray: evaluation/tune.py
            from evaluation.tune import run_tune

            return run_tune(args, argv, explicit_flags(argv), parse_args)
        return run(args, argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print("train.py: interrupted before training started (nothing to save)", file=sys.stderr)
        return 130
    except (ValueError, OSError, KeyError) as exc:
        if debug:
            raise
        text = " ".join(str(exc).split()) or type(exc).__name__
        if isinstance(exc, KeyError):
            text = f"missing field {text}"
        print(f"train.py: error: {text}", file=sys.stderr)
        return 2


def run(args: Args, argv: list[str]) -> int:
    """One training run (see the module docstring); signals as :class:`_Stop` says."""
    stop = _Stop()
    handlers = {}
    if stop.main_thread:  # signals reach the main thread only
        handlers = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _run(args, argv, stop)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def _prune_failed(run_dir: Path) -> None:
    """A run that failed before saving anything leaves no folder behind."""
    import shutil

    keep = ("checkpoints", "best", "manifest.json")
    if run_dir.exists() and not any((run_dir / name).exists() for name in keep):
        shutil.rmtree(run_dir, ignore_errors=True)


@dataclass
class Setup:
    """What a run trains: resolved from the flags, or from the checkpoint on ``--resume``."""

    algo: str
    env_kwargs: dict[str, Any]
    hyper: dict[str, Any]
    seed: int
    n_envs: int
    reward_transform: str
    train_seeds: set[int]
    train_env: dict[str, Any] = dataclasses.field(default_factory=dict)
    """``--train-env``: the training envs' kwargs over ``env_kwargs`` (empty: the same)."""
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The ``--hyper`` overrides given on resume (empty for a new run)."""
    resume_from: Path | None = None
    previous: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The checkpoint's ``config.json`` (empty for a new run)."""
    record: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The checkpoint's agent record (safe resume only)."""


@dataclass
class RunState:
    """A run in progress: its folder, envs, model and callback, and what it reports."""

    args: Args
    setup: Setup
    run_name: str
    run_dir: Path
    command: str
    eval_steps: int | None
    cache: Path
    baselines: dict[str, float]
    baseline_s: float
    base_venv: Any
    venv: Any = None
    model: Any = None
    callback: Any = None
    history: list[dict[str, float]] = dataclasses.field(default_factory=list)
    start_timesteps: int = 0
    status: dict[str, Any] = dataclasses.field(default_factory=lambda: {"status": "running"})
    results: dict[str, Any] = dataclasses.field(default_factory=lambda: {"status": "running"})


def resolve_setup(args: Args, given: set[str]) -> Setup:
    """The algorithm, env kwargs, hyperparameters and seed of the run (the checkpoint's on
    ``--resume``, where a differing flag is refused), checked before any work: the env,
    the structure and the algorithm's kwargs must hold."""
    from agents.factory import apply_overrides, load_hyperparams, resolve_algo_kwargs
    from agents.loading import read_agent_record
    from agents.storage import AgentFormatError

    resume_from: Path | None = _resume_folder(args.resume) if args.resume else None
    previous: dict[str, Any] = {}
    record: dict[str, Any] = {}
    if resume_from is not None:
        if args.trusted_resume:
            previous = json.loads((resume_from / "config.json").read_text())
        else:
            try:
                record = read_agent_record(resume_from, resume=True)
            except AgentFormatError as exc:
                raise ConfigError(
                    f"--resume: {exc} (pass --trusted-resume only for a pickle-based "
                    "checkpoint you made yourself: loading it runs code from its files)"
                ) from None
            previous = record["config"]
        _check_resume_flags(args, given, previous)
        algo = str(previous["algo"])
        env_kwargs = dict(previous["env_kwargs"])
        train_env = dict(previous.get("train_env_kwargs") or {})
        overrides = parse_pairs(args.hyper, "hyper")
        if args.structure:
            overrides["structure"] = args.structure
        hyper = apply_overrides(dict(previous["hyperparams"]), overrides)
        before = previous["hyperparams"]
        for key in ("structure", "structure_kwargs", "policy_kwargs"):
            changed = any(k == key or k.startswith(key + ".") for k in overrides)
            if changed and hyper.get(key) != before.get(key):
                raise ConfigError(
                    f"--resume: {key} cannot change (the policy's spaces and layers depend on it)"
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
        train_env = parse_pairs(args.train_env, "train-env")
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
        raise ConfigError(
            "reward_transform is only valid in stationary mode (a bandit); use "
            "--hyper reward_transform=none"
        )
    train_seeds = set(range(seed, seed + n_envs))
    if train_seeds & set(args.eval_seeds) or train_seeds & set(args.test_seeds):
        raise ConfigError("evaluation/test seeds overlap the training envs' seeds")
    # Before any scoring: the env, the structure and the algorithm's kwargs must hold.
    _check_env(env_kwargs)
    _check_structure(hyper, env_kwargs)
    if train_env:
        _check_train_env(env_kwargs, train_env, hyper)
    resolve_algo_kwargs(hyper)
    return Setup(
        algo=algo,
        env_kwargs=env_kwargs,
        hyper=hyper,
        seed=seed,
        n_envs=n_envs,
        reward_transform=reward_transform,
        train_seeds=train_seeds,
        train_env=train_env,
        overrides=overrides,
        resume_from=resume_from,
        previous=previous,
        record=record,
    )


INHERITED_ON_RESUME = (
    "out",
    "baselines",
    "eval_seeds",
    "test_seeds",
    "eval_steps",
    "eval_freq",
    "checkpoint_freq",
)
"""What ``--resume`` keeps of the checkpoint's run unless the command line names it: where
the run is written and how it is scored (so a resumed run is scored like the run it
continues, not with the defaults)."""


def inherit_run_settings(args: Args, given: set[str], previous: dict[str, Any]) -> Args:
    """``args`` with the :data:`INHERITED_ON_RESUME` fields the command line did not name
    taken from the checkpoint's ``config.json`` (``previous``; a new run: unchanged)."""
    recorded = previous.get("args") if previous else None
    if not isinstance(recorded, dict):
        return args
    names = {f.name: f for f in dataclasses.fields(Args)}
    changes: dict[str, Any] = {}
    for name in INHERITED_ON_RESUME:
        if name in given or name not in recorded or name not in names:
            continue
        value = recorded[name]
        changes[name] = tuple(value) if isinstance(value, list) else value
    if not changes:
        return args
    new = dataclasses.replace(args, **changes)
    validate(new)
    return new


def prepare_run_folder(args: Args, setup: Setup, started: float) -> tuple[str, Path, bool]:
    """The run's name and folder ``OUT/<run_name>`` (created); whether it is new (a failed
    new run removes it again: :func:`_prune_failed`)."""
    env_kwargs = setup.env_kwargs
    exp = args.exp_name or f"{setup.algo}_{Path(str(env_kwargs['scenario'])).stem}_" + str(
        env_kwargs["cost_mode"]
    )
    run_name = args.run_name or f"{ENV_SHORT}__{exp}__{setup.seed}__{int(started)}"
    check_run_name(run_name)
    out = Path(args.out)
    run_dir = out / run_name
    if run_dir.resolve().parent != out.resolve():
        raise ConfigError(f"--run-name {run_name!r} would leave --out {args.out}")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_name, run_dir, created


def score_schemes_and_build_envs(
    args: Args, argv: list[str], setup: Setup, run_name: str, run_dir: Path
) -> RunState:
    """The schemes' costs on the held-out evaluation seeds (once, cached under ``OUT`` by
    content) and the training envs (``seed .. seed + n_envs - 1``)."""
    from agents.callbacks import REFERENCE, relative_gap, scheme_costs
    from agents.factory import make_vec_env

    eval_steps = args.eval_steps or None
    command = shlex.join([sys.executable, "train.py", *argv])
    env_kwargs = setup.env_kwargs

    # The schemes on the held-out seeds, once (cached under OUT, keyed by content).
    t_base = time.perf_counter()
    cache = Path(args.out) / ".scheme_cache"
    baselines = scheme_costs(args.baselines, env_kwargs, args.eval_seeds, eval_steps, cache)
    relative_gap(baselines[REFERENCE], baselines[REFERENCE])  # a reference that divides
    baseline_s = time.perf_counter() - t_base
    if args.verbose:
        text = ", ".join(f"{k} {v:.4g}" for k, v in baselines.items())
        print(f"[{run_name}] schemes on eval seeds: {text} ({baseline_s:.1f}s)", flush=True)

    base_venv = make_vec_env(
        {**env_kwargs, **setup.train_env},
        n_envs=setup.n_envs,
        seed=setup.seed,
        subprocess=args.vec_env == "subproc" and setup.n_envs > 1,
        batched=args.vec_env == "batched",
        normalize=None,
        reward_transform=setup.reward_transform,
        structure=setup.hyper.get("structure"),
        structure_kwargs=setup.hyper.get("structure_kwargs"),
    )
    return RunState(
        args=args,
        setup=setup,
        run_name=run_name,
        run_dir=run_dir,
        command=command,
        eval_steps=eval_steps,
        cache=cache,
        baselines=baselines,
        baseline_s=baseline_s,
        base_venv=base_venv,
    )


def build_model(state: RunState) -> None:
    """The model on the normalized envs: new, or restored from the checkpoint (the safe
    files, or SB3's pickles with ``--trusted-resume``) with its counters and eval history."""
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.callbacks import REPLAY_BUFFER, load_replay_buffer_npz, read_eval_csv
    from agents.factory import ALGOS, make_model, resolve_algo_kwargs
    from agents.loading import load_policy_weights, load_training_state
    from agents.storage import restore_normalization

    args, setup = state.args, state.setup
    algo, hyper, seed, resume_from = setup.algo, setup.hyper, setup.seed, setup.resume_from
    overrides, record = setup.overrides, setup.record
    venv = state.base_venv
    norm = dict(hyper.get("normalize") or {}) or None
    if norm is not None and "gamma" in hyper:
        # Reward scaling follows the algorithm's discount (gamma = 0: per-step rewards).
        norm.setdefault("gamma", float(hyper["gamma"]))
    history: list[dict[str, float]] = []
    start_timesteps = 0
    tb = str(state.run_dir / "tb") if args.tensorboard else None
    new_reward = "reward_transform" in overrides or "gamma" in overrides
    if resume_from is not None and args.trusted_resume:
        # The old pickle-based path (explicitly trusted): SB3's own loaders.
        if (resume_from / "vecnormalize.pkl").exists():
            venv = VecNormalize.load(str(resume_from / "vecnormalize.pkl"), venv)
            venv.training = True
        elif norm:
            venv = VecNormalize(venv, **norm)
        custom = {
            k: v
            for k, v in resolve_algo_kwargs(hyper).items()
            if k in overrides and k != "policy_kwargs"
        }
        model = ALGOS[algo].load(
            resume_from / "model.zip",
            env=venv,
            device=args.device,
            tensorboard_log=tb,
            custom_objects=custom or None,
        )
        if (resume_from / "replay_buffer.pkl").exists() and hasattr(model, "load_replay_buffer"):
            model.load_replay_buffer(resume_from / "replay_buffer.pkl")
    elif resume_from is not None:
        # The safe path: the model rebuilt from the recorded hyperparameters, then the
        # weights (safetensors), optimizer states (weights_only) and statistics (JSON).
        saved_norm = record.get("normalization")
        if saved_norm is not None:
            venv = restore_normalization(VecNormalize(venv, **(norm or {})), saved_norm)
            venv.training = True
        elif norm:
            venv = VecNormalize(venv, **norm)
        model = make_model(algo, venv, hyper, seed=seed, tensorboard_log=tb, device=args.device)
        load_policy_weights(model, resume_from)
        load_training_state(model, resume_from)
        counters = record.get("counters", {})
        model.num_timesteps = int(counters.get("num_timesteps", 0))
        model._n_updates = int(counters.get("n_updates", 0))
        if hasattr(model, "_episode_num"):
            model._episode_num = int(counters.get("episode_num", 0))
        buffer = getattr(model, "replay_buffer", None)
        if buffer is not None and (resume_from / REPLAY_BUFFER).exists():
            load_replay_buffer_npz(buffer, resume_from / REPLAY_BUFFER)
    else:
        if norm:
            venv = VecNormalize(venv, **norm)
        model = make_model(algo, venv, hyper, seed=seed, tensorboard_log=tb, device=args.device)
    if resume_from is not None:
        if new_reward and isinstance(venv, VecNormalize):
            # Another training reward: its scale is learnt afresh.
            venv.ret_rms = type(venv.ret_rms)(shape=())
            venv.gamma = float(hyper.get("gamma", venv.gamma))
        if (resume_from / "evals.csv").exists():
            history = read_eval_csv(resume_from / "evals.csv")
        start_timesteps = int(model.num_timesteps)
    state.venv, state.model = venv, model
    state.history, state.start_timesteps = history, start_timesteps


def run_config(state: RunState, **extra: Any) -> dict[str, Any]:
    """The run's ``config.json`` now (strict JSON: NaN/inf become null)."""
    from evaluation.outputs import json_safe
    from sc3env import ENV_ID

    args, setup = state.args, state.setup
    return json_safe(
        {
            "run_name": state.run_name,
            "algo": setup.algo,
            "env_id": ENV_ID,
            "env_kwargs": setup.env_kwargs,
            "train_env_kwargs": setup.train_env,
            "hyperparams": setup.hyper,
            "seed": setup.seed,
            "train_env_seeds": sorted(setup.train_seeds),
            "eval_seeds": list(args.eval_seeds),
            "test_seeds": list(args.test_seeds),
            "eval_steps": state.eval_steps,
            "args": dataclasses.asdict(args),
            "command": state.command,
            "cwd": os.getcwd(),
            "versions": package_versions(),
            "git_commit": git_commit(mark_dirty=True),
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
            "resumed_from": str(setup.resume_from) if setup.resume_from else None,
            "baselines_eval": state.baselines,
            "num_timesteps": int(state.model.num_timesteps),
            **setup.previous.get("lineage", {}),
            **state.status,
            **extra,
        }
    )


def make_callback(state: RunState, stop: _Stop) -> None:
    """The held-out evaluation and checkpointing callback of the run."""
    from agents.callbacks import HeldOutEval

    args = state.args
    state.callback = HeldOutEval(
        run_dir=state.run_dir,
        env_kwargs=state.setup.env_kwargs,
        seeds=args.eval_seeds,
        n_steps=state.eval_steps,
        baselines=state.baselines,
        config=lambda **extra: run_config(state, **extra),
        eval_freq=args.eval_freq or max(args.timesteps, 1),
        checkpoint_freq=args.checkpoint_freq,
        keep_checkpoints=args.keep_checkpoints,
        history=state.history,
        save_replay_buffer=args.save_replay_buffer,
        verbose=args.verbose,
        should_stop=lambda: stop.requested,
    )


def save_interrupted(state: RunState, stop: _Stop, phase: str) -> int:
    """Ctrl-C/SIGTERM in ``phase``: a checkpoint and the run's model labelled
    ``interrupted`` (not interrupted again while saving); exit status 130."""
    from agents.storage import atomic_write_text, save_agent

    model, results = state.model, state.results
    if stop.main_thread:
        # Saving is not interrupted again: the saved folders stay whole.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    state.status.update(status="interrupted", interrupted_in=phase)
    results.update(status="interrupted", interrupted_in=phase)
    results["timesteps_this_run"] = int(model.num_timesteps - state.start_timesteps)
    folder = state.callback.checkpoint()
    save_agent(state.run_dir, model, run_config(state, results=results), state.venv)
    atomic_write_text(state.run_dir / "results.json", _json(results))
    print(
        f"[{state.run_name}] interrupted ({phase}) at {model.num_timesteps} timesteps; "
        f"model (labelled interrupted) in {state.run_dir}, checkpoint {folder}",
        file=sys.stderr,
        flush=True,
    )
    return 130


def train(state: RunState, stop: _Stop) -> float | None:
    """``model.learn`` up to ``--timesteps`` in total; the training seconds, or None if a
    signal stopped it (then the caller saves the interrupted run)."""
    args = state.args
    remaining = max(0, args.timesteps - state.start_timesteps)
    t_train = time.perf_counter()
    stop.training = True
    try:
        state.model.learn(
            total_timesteps=remaining,
            callback=state.callback,
            progress_bar=args.progress_bar,
            reset_num_timesteps=state.setup.resume_from is None,
            tb_log_name="run",
        )
    except KeyboardInterrupt:
        stop.training = False
        return None
    stop.training = False
    if stop.requested:
        return None
    return time.perf_counter() - t_train


def score_on_test_seeds(state: RunState, train_s: float, started: float) -> None:
    """The last evaluation (if the final model has none yet), then the final and the best
    agents on the test seeds against the reference on the same traces: ``state.results``."""
    from agents.callbacks import (
        REFERENCE,
        current_agent,
        evaluate_policy_cost,
        relative_gap,
        scheme_costs,
    )
    from agents.loading import load_agent

    args, callback, model = state.args, state.callback, state.model
    env_kwargs = state.setup.env_kwargs
    if not callback.rows or callback.rows[-1]["timesteps"] < model.num_timesteps:
        callback.evaluate()
    final_eval = callback.rows[-1]

    # Test seeds: the final and the best agent, plus the reference on the same traces.
    test_steps = state.eval_steps
    test_base = scheme_costs(args.baselines, env_kwargs, args.test_seeds, test_steps, state.cache)
    ref = test_base[REFERENCE]
    final_agent = current_agent(model, state.venv, run_config(state))
    final_test = evaluate_policy_cost(
        lambda env: final_agent, env_kwargs, args.test_seeds, test_steps
    ).cost
    state.results.update(
        {
            "status": "complete",
            "train_wall_s": round(train_s, 1),
            "total_wall_s": round(time.time() - started, 1),
            "baseline_eval_s": round(state.baseline_s, 1),
            "timesteps_this_run": int(model.num_timesteps - state.start_timesteps),
            "final_eval": final_eval,
            "test": {
                "schemes": test_base,
                "final_cost": final_test,
                "final_gap": relative_gap(final_test, ref),
            },
        }
    )
    if (state.run_dir / "best" / "manifest.json").exists():
        best = load_agent(state.run_dir / "best")
        best_test = evaluate_policy_cost(lambda env: best, env_kwargs, args.test_seeds, test_steps)
        state.results["test"]["best_cost"] = best_test.cost
        state.results["test"]["best_gap"] = relative_gap(best_test.cost, ref)


def write_results(state: RunState, train_s: float) -> None:
    """The complete run: the agent and ``config.json``, ``learning_curve.png`` and
    ``results.json``; one summary line if verbose."""
    from agents.callbacks import REFERENCE, plot_learning_curve
    from agents.storage import atomic_write_text, save_agent

    results, model, run_dir = state.results, state.model, state.run_dir
    state.status["status"] = "complete"
    save_agent(run_dir, model, run_config(state, results=results), state.venv)
    plot_learning_curve(
        state.callback.rows, state.baselines, run_dir / "learning_curve.png", title=state.run_name
    )
    atomic_write_text(run_dir / "results.json", _json(results))
    if state.args.verbose:
        t = results["test"]
        ref = t["schemes"][REFERENCE]
        print(
            f"[{state.run_name}] {model.num_timesteps} timesteps, train {train_s:.0f}s; test "
            f"seeds: final {t['final_cost']:.4f} (gap {100 * t['final_gap']:+.2f}%), "
            f"{REFERENCE} {ref:.4f}; saved to {run_dir}",
            flush=True,
        )


def _run(args: Args, argv: list[str], stop: _Stop) -> int:
    """The run's steps: resolve the setup, prepare the run folder, score the schemes and
    build the envs, build the model, train, score on the test seeds, write the results (a
    failed new run leaves no folder; an interrupted one is saved labelled so)."""
    import torch

    given = explicit_flags(argv)
    torch.set_num_threads(max(1, args.torch_threads))
    started = time.time()
    setup = resolve_setup(args, given)
    args = inherit_run_settings(args, given, setup.previous)
    run_name, run_dir, created = prepare_run_folder(args, setup, started)
    try:
        state = score_schemes_and_build_envs(args, argv, setup, run_name, run_dir)
    except BaseException:
        if created:
            _prune_failed(run_dir)
        raise
    try:
        build_model(state)
        make_callback(state, stop)
        train_s = train(state, stop)
        if train_s is None:
            return save_interrupted(state, stop, "training")
        try:
            score_on_test_seeds(state, train_s, started)
        except KeyboardInterrupt:
            return save_interrupted(state, stop, "test phase")
        write_results(state, train_s)
        return 0
    except BaseException:
        if created:
            _prune_failed(run_dir)
        raise
    finally:
        state.base_venv.close()


if __name__ == "__main__":
    raise SystemExit(main())
