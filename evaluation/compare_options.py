"""The options of ``evaluate.py compare``: the validated :class:`Args` the driver runs and the
typed command line :class:`CliArgs` (parsed by tyro) that builds them.

Every flag is a field whose docstring is its help; :meth:`CliArgs.to_args` checks the
values (``ValueError`` naming the flag) and :func:`parse_args` turns a bad command line into
one line and exit 2. The driver is :mod:`evaluation.compare`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from evaluation.cli import seed_range
from evaluation.results import ReportSpec, Sweep, parse_value

__all__ = ["DEFAULT_MPC", "DEFAULT_SCHEMES", "REFERENCE", "Args", "CliArgs", "parse_args"]

DEFAULT_SCHEMES = ("JointOptimal", "PerLoopOptimal", "SumRate", "EqualShare", "Static5G")
REFERENCE = "JointOptimal"
DEFAULT_MPC = (2,)
"""MPC horizons added in the dynamic mode when ``--mpc`` is not given (and the clairvoyant
bound is on): ``MPC-H2`` (about 3x a JointOptimal run; ``MPC-H5`` costs about 7x, ask for it
with ``--mpc 2 5``)."""

Backend = Literal["local", "ray"]


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Args:
    """Options of ``evaluate.py compare``."""

    out: Path = Path("results/compare")
    """Output directory (created)."""
    scenarios: tuple[str, ...] = ("default",)
    """Scenario presets or TOML/YAML files."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Episode seeds: one channel trace each, shared by every policy."""
    schemes: tuple[str, ...] = DEFAULT_SCHEMES
    agents: tuple[Path, ...] = ()
    """Agent folders (or their ``model.zip``)."""
    sweep: Sweep | None = None
    overrides: tuple[tuple[str, Any], ...] = ()
    """Fixed env kwargs for every run (``--set KEY=VALUE``)."""
    cost_mode: str | None = None
    """``stationary`` / ``dynamic`` for every run (None: the scenario's)."""
    steps: int | None = None
    """Cycles per episode (None: the scenario's horizon)."""
    reference: str = REFERENCE
    """Policy the gaps are measured against."""
    workers: int | None = None
    """Parallel jobs (None: the number of CPUs; 1: in-process)."""
    backend: Backend = "local"
    ray_address: str | None = None
    """``ray.init(address=...)``; None starts a local Ray instance."""
    progress: bool = True
    plots: bool = True
    clairvoyant: bool | None = None
    """Dynamic mode: run ``Clairvoyant`` on every trace and report its certified lower bound
    and each policy's share of the room between the myopic optimum and it. None (default):
    on for every dynamic-mode value the sequential schemes support; True: required (an
    error where none is supported); False: off."""
    mpc: tuple[int, ...] | None = None
    """Dynamic mode: MPC horizons to add as ``MPC-H<h>`` rows (perfect lookahead). None
    (default): :data:`DEFAULT_MPC` where the clairvoyant bound is on; ``()``: none."""

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ValueError("give at least one scenario")
        if not self.seeds:
            raise ValueError("give at least one seed")
        bad = [s for s in self.seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
        if bad:
            raise ValueError(f"seeds must be integers >= 0, got {bad}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"repeated seeds in {self.seeds}")
        if not self.schemes and not self.agents:
            raise ValueError("give at least one scheme or agent")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', got {self.backend!r}")
        from sc3env.scenario import COST_MODES

        if self.cost_mode is not None and self.cost_mode not in COST_MODES:
            raise ValueError(
                f"cost_mode must be one of {sorted(COST_MODES)}, got {self.cost_mode!r}"
            )
        keys = [k for k, _ in self.overrides]
        if len(set(keys)) != len(keys):
            raise ValueError(f"--set gives a key twice: {keys}")
        if self.sweep is not None and self.sweep.param in keys:
            raise ValueError(f"--sweep {self.sweep.param} and --set {self.sweep.param} clash")
        if self.sweep is not None and not self.sweep.values:
            raise ValueError(f"--sweep {self.sweep.param}: give at least one value")
        if self.cost_mode is not None and (
            "cost_mode" in keys or (self.sweep is not None and self.sweep.param == "cost_mode")
        ):
            raise ValueError("give the cost mode once: --cost-mode or --set/--sweep cost_mode")
        for key, value in self.overrides:
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"--set {key}={value!r}: must be finite")
        from baselines.schemes import SCHEMES

        unknown = [s for s in self.schemes if s not in SCHEMES]
        if unknown:
            raise ValueError(f"unknown scheme(s) {unknown}; choose from {sorted(SCHEMES)}")
        bad_h = [
            h for h in self.mpc or () if isinstance(h, bool) or not isinstance(h, int) or h < 1
        ]
        if bad_h:
            raise ValueError(f"--mpc horizons must be integers >= 1, got {bad_h}")
        if self.mpc is not None and len(set(self.mpc)) != len(self.mpc):
            raise ValueError(f"--mpc: repeated horizons in {self.mpc}")

    def report_spec(self) -> ReportSpec:
        """What the report needs of these options."""
        return ReportSpec(
            out=Path(self.out),
            scenarios=tuple(self.scenarios),
            seeds=tuple(self.seeds),
            reference=self.reference,
            sweep=self.sweep,
            plots=self.plots,
        )

    @property
    def n_workers(self) -> int:
        return self.workers if self.workers is not None else (os.cpu_count() or 1)


_SEEDS = tyro.conf.create_mutex_group(required=False, title="seeds (one of)")


@dataclass(frozen=True)
class CliArgs:
    """The command line of ``evaluate.py compare`` (one flag per field, its docstring the
    help): :meth:`to_args` turns it into the :class:`Args` that :func:`run` takes."""

    out: Path = Args.out
    """output directory (created)"""
    scenario: Annotated[tuple[str, ...], tyro.conf.arg(metavar="NAME [NAME ...]")] = Args.scenarios
    """scenario presets or TOML/YAML files"""
    seeds: Annotated[
        tuple[int, ...] | None,
        _SEEDS,
        tyro.conf.arg(metavar="S [S ...]", help_behavior_hint="(default: 0 1 2 3 4)"),
    ] = None
    """episode seeds, one channel trace each, shared by every policy"""
    n_seeds: Annotated[int | None, _SEEDS, tyro.conf.arg(metavar="N", help_behavior_hint="")] = None
    """seeds seed0 .. seed0 + N - 1"""
    seed0: int = 0
    """first seed with --n-seeds"""
    schemes: Annotated[tuple[str, ...], tyro.conf.arg(metavar="[NAME ...]")] = DEFAULT_SCHEMES
    """scheme names"""
    agents: Annotated[tuple[Path, ...], tyro.conf.arg(metavar="[FOLDER ...]")] = ()
    """agent folders or their model.zip"""
    sweep: Annotated[
        str | None, tyro.conf.arg(metavar="PARAM=v1,v2,...", help_behavior_hint="")
    ] = None
    """one swept env kwarg, e.g. bandwidth_hz=1e5,2e5"""
    overrides: Annotated[
        tuple[str, ...],
        tyro.conf.UseAppendAction,
        tyro.conf.arg(name="set", metavar="KEY=VALUE"),
    ] = ()
    """fixed env kwarg for every run"""
    cost_mode: Annotated[
        str | None, tyro.conf.arg(metavar="MODE", help_behavior_hint="(default: the scenario's)")
    ] = None
    """cost model of every run: stationary, dynamic or simulated (quantized plants)"""
    steps: Annotated[
        int | None, tyro.conf.arg(metavar="N", help_behavior_hint="(default: the horizon)")
    ] = None
    """cycles per episode"""
    reference: str = REFERENCE
    """policy the gaps are measured against"""
    workers: Annotated[
        int | None, tyro.conf.arg(metavar="N", help_behavior_hint="(default: the CPUs)")
    ] = None
    """parallel jobs (1: in-process)"""
    backend: Backend = "local"
    """where the jobs run: local processes or a Ray cluster"""
    ray_address: Annotated[
        str | None, tyro.conf.arg(metavar="HOST:PORT", help_behavior_hint="(default: local)")
    ] = None
    """Ray cluster address (a local Ray instance if not given)"""
    progress: bool = True
    """show a progress bar"""
    plots: bool = True
    """write the PNGs"""
    clairvoyant: Annotated[
        bool | None,
        tyro.conf.DisallowNone,
        tyro.conf.arg(help_behavior_hint="(default: on in dynamic mode)"),
    ] = None
    """dynamic mode: the Clairvoyant schedule, its certified lower bound and each policy's
    share of the room between myopic and the bound"""
    mpc: Annotated[
        tuple[int, ...] | None,
        tyro.conf.arg(metavar="[H ...]", help_behavior_hint="(default: 2 with the bound)"),
    ] = None
    """dynamic mode: MPC horizons (perfect lookahead) to add as MPC-H<H> rows (--mpc alone:
    none)"""

    def to_args(self) -> Args:
        """The checked :class:`Args` (``ValueError`` naming the flag)."""
        from sc3env.scenario import COST_MODES

        if self.n_seeds is not None:
            seeds = tuple(seed_range(self.n_seeds, self.seed0))
        elif self.seeds is not None:
            if not self.seeds:
                raise ValueError("argument --seeds: expected at least one argument")
            seeds = self.seeds
        else:
            seeds = Args.seeds
        if self.cost_mode is not None and self.cost_mode not in COST_MODES:
            raise ValueError(
                f"argument --cost-mode: invalid choice: {self.cost_mode!r} "
                f"(choose from {', '.join(sorted(COST_MODES))})"
            )
        return Args(
            out=self.out,
            scenarios=self.scenario,
            seeds=seeds,
            schemes=self.schemes,
            agents=self.agents,
            sweep=None if self.sweep is None else Sweep.parse(self.sweep),
            overrides=tuple(_key_value(text) for text in self.overrides),
            cost_mode=self.cost_mode,
            steps=self.steps,
            reference=self.reference,
            workers=self.workers,
            backend=self.backend,
            ray_address=self.ray_address,
            progress=self.progress,
            plots=self.plots,
            clairvoyant=self.clairvoyant,
            mpc=self.mpc,
        )


def _key_value(text: str) -> tuple[str, Any]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"argument --set: want KEY=VALUE, got {text!r}")
    return name.strip(), parse_value(value)


PROG = "evaluate.py compare"
DESCRIPTION = "Run schemes and trained agents on identical channel traces and report."


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """:class:`Args` from the command line (:class:`CliArgs`); a bad argument prints one
    line and exits 2."""
    from evaluation.cli import fail, parse

    cli = parse(CliArgs, argv, prog=PROG, description=DESCRIPTION)
    try:
        return cli.to_args()
    except ValueError as exc:
        fail(PROG, exc)
