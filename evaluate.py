"""Evaluation entry point: ``python evaluate.py <subcommand> [options]``.

Subcommands (each module is imported only when its subcommand runs):

* ``paper``   reproduce the paper's Figs. 2-4 and its quoted numbers
  (:mod:`evaluation.paper`; ``python evaluate.py paper --out DIR``);
* ``bound``   :mod:`evaluation.bound`;
* ``compare`` :mod:`evaluation.compare`.

Each subcommand parses its own options into its own typed ``Args`` dataclass
(``python evaluate.py <subcommand> --help``).
"""

from __future__ import annotations

import importlib
import sys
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
    )
}


@dataclass(frozen=True)
class Args:
    """The top-level command line: a subcommand and the options passed on to it."""

    command: str
    argv: tuple[str, ...]


def _usage() -> str:
    lines = ["usage: python evaluate.py <subcommand> [options]", "", "subcommands:"]
    lines += [f"  {s.name:<8} {s.help}" for s in SUBCOMMANDS.values()]
    lines.append("\n'python evaluate.py <subcommand> --help' lists a subcommand's options.")
    return "\n".join(lines)


def parse_args(argv: Sequence[str]) -> Args:
    if argv and argv[0] in ("-h", "--help"):
        print(_usage())
        raise SystemExit(0)
    if not argv:
        raise SystemExit(f"{_usage()}\n\nerror: no subcommand given")
    if argv[0] not in SUBCOMMANDS:
        raise SystemExit(f"{_usage()}\n\nerror: unknown subcommand {argv[0]!r}")
    return Args(command=argv[0], argv=tuple(argv[1:]))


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
    return int(module.main(list(args.argv)) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
