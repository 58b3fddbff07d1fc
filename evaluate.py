"""Evaluation entry point: ``python evaluate.py <subcommand> [options]``.

Subcommands (each module is imported only when its subcommand runs):

* ``paper``   reproduce the paper's Figs. 2-4 and its quoted numbers
  (:mod:`evaluation.paper`; ``python evaluate.py paper --out DIR``);
* ``bound``   :mod:`evaluation.bound`;
* ``compare`` :mod:`evaluation.compare`;
* ``csi``     the value-of-CSI study (:mod:`evaluation.csi_study`);
* ``sequential`` dynamic mode: myopic vs MPC vs the clairvoyant bound
  (:mod:`evaluation.sequential`);
* ``shared-policy`` the parameter-shared policy at any K (:mod:`evaluation.shared_policy`).

Each subcommand declares its options once, as a typed dataclass whose field docstrings are
the help, parsed by tyro through :func:`evaluation.cli.parse` (``python evaluate.py
<subcommand> --help``).

Errors: a configuration or argument error (a bad scenario file, loop field, option or agent
folder) prints one line naming the file, the loop and the field, and exits 2; ``--debug``
(anywhere on the line) shows the traceback instead. Ctrl-C exits 130.
"""

from __future__ import annotations

import importlib
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Subcommand:
    """One subcommand: the module whose ``main(argv) -> int`` runs it."""

    name: str
    module: str
    help: str


SUBCOMMANDS: dict[str, Subcommand] = {
    s.name: s
    for s in (
        Subcommand("paper", "evaluation.paper", "reproduce the paper's Figs. 2-4 and numbers"),
        Subcommand("bound", "evaluation.bound", "control-cost bound checks"),
        Subcommand("compare", "evaluation.compare", "compare allocators"),
        Subcommand("csi", "evaluation.csi_study", "value of CSI: cost vs CSI delay and speed"),
        Subcommand("sequential", "evaluation.sequential", "planning: myopic, MPC, clairvoyant"),
        Subcommand("shared-policy", "evaluation.shared_policy", "one shared policy for any K"),
    )
}


@dataclass(frozen=True)
class Args:
    """The top-level command line: a subcommand and the options passed on to it."""

    command: str
    argv: tuple[str, ...]
    debug: bool = False


def _usage() -> str:
    lines = ["usage: python evaluate.py <subcommand> [options]", "", "subcommands:"]
    lines += [f"  {s.name:<14} {s.help}" for s in SUBCOMMANDS.values()]
    lines.append("\n'python evaluate.py <subcommand> --help' lists a subcommand's options.")
    return "\n".join(lines)


def parse_args(argv: Sequence[str]) -> Args:
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    if argv and argv[0] in ("-h", "--help"):
        print(_usage())
        raise SystemExit(0)
    if not argv or argv[0] not in SUBCOMMANDS:
        what = f"unknown subcommand {argv[0]!r}" if argv else "no subcommand given"
        print(f"{_usage()}\n\nevaluate.py: error: {what}", file=sys.stderr)
        raise SystemExit(2)
    return Args(command=argv[0], argv=tuple(argv[1:]), debug=debug)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    sub = SUBCOMMANDS[args.command]
    try:
        module = importlib.import_module(sub.module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and sub.module.startswith(exc.name):
            print(
                f"error: subcommand {sub.name!r} needs module {sub.module!r}, which is not "
                "available in this checkout",
                file=sys.stderr,
            )
            return 2
        raise
    from evaluation.cli import EXIT_INTERRUPTED, report_error

    if not args.debug:  # warnings as one line each, without the source line
        warnings.formatwarning = lambda msg, cat, *_a, **_k: f"{cat.__name__}: {msg}\n"
    try:
        return int(module.main(list(args.argv)) or 0)
    except (ValueError, OSError) as exc:  # configuration and argument errors
        if args.debug:
            raise
        return report_error(f"evaluate.py {sub.name}", exc)
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"evaluate.py {sub.name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
