"""Command-line plumbing shared by ``train.py`` and the ``evaluate.py`` subcommands.

Every script declares its options once, as a frozen dataclass whose field docstrings are the
help text, and parses them with :func:`parse` (through `tyro <https://brentyi.github.io/tyro>`_):

* :func:`parse`: the dataclass from the command line; a bad argument is one line on stderr,
  ``prog: error: <what> (see --help)``, and exit 2 (``--help`` prints the full help, exit 0);
* :func:`fail`: the same one-line error for a check made after parsing, inside a parser;
* :func:`given_fields`: which fields the command line named (not left at their default);
* :class:`ArgumentParser`: plain argparse with the same one-line errors (kept for callers
  outside the scripts; the scripts use :func:`parse`);
* :class:`UsageError`: a configuration or argument error found after parsing (a
  ``ValueError``, so library callers catch it as one);
* :func:`one_line`, :func:`report_error`: how ``evaluate.py`` prints such an error (no
  traceback unless ``--debug``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import re
import sys
import typing
from collections.abc import Sequence
from typing import Any, NoReturn, TypeVar

__all__ = [
    "EXIT_INTERRUPTED",
    "EXIT_USAGE",
    "ArgumentParser",
    "UsageError",
    "fail",
    "given_fields",
    "one_line",
    "parse",
    "report_error",
]

EXIT_USAGE = 2
"""Exit status of a configuration or argument error (as argparse's)."""
EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT), also when a partial report was written."""

T = TypeVar("T")


class UsageError(ValueError):
    """A configuration or argument error: the message names the file, loop and field."""


class ArgumentParser(argparse.ArgumentParser):
    """An ``argparse.ArgumentParser`` whose errors are one line (and exit 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)} (see --help)\n")


def one_line(message: object) -> str:
    """A message on one line (whitespace runs, newlines included, become one space)."""
    return " ".join(str(message).split())


def fail(prog: str, message: object) -> NoReturn:
    """Print ``prog: error: <message> (see --help)`` on stderr and exit 2."""
    print(f"{prog}: error: {one_line(message)} (see --help)", file=sys.stderr, flush=True)
    raise SystemExit(EXIT_USAGE)


def report_error(prog: str, exc: BaseException) -> int:
    """Print ``prog: error: ...`` for a configuration error; returns the exit status."""
    text = one_line(exc) or type(exc).__name__
    print(f"{prog}: error: {text} (--debug shows the traceback)", file=sys.stderr)
    return EXIT_USAGE


def parse(
    cls: type[T],
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str | None = None,
    config: Sequence[Any] = (),
) -> T:
    """``cls`` (a dataclass) parsed from ``argv`` (None: ``sys.argv[1:]``) by ``tyro.cli``.

    The field docstrings are the help. A parse error prints one line (:func:`fail`) instead
    of tyro's box and exits 2; ``--help`` prints the help and exits 0; anything tyro writes
    to stderr on success (warnings) is passed on.
    """
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    kwargs = {"args": args, "prog": prog, "description": description, "config": tuple(config)}
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            value = tyro.cli(cls, **kwargs)
    except SystemExit as exc:
        if not exc.code:  # --help
            raise
        fail(prog, _error_text(lambda: tyro.cli(cls, **kwargs)) or one_line(err.getvalue()))
    if err.getvalue():
        sys.stderr.write(err.getvalue())
    return value


def seed_range(n_seeds: int, seed0: int) -> range:
    """The seeds ``seed0 .. seed0 + n_seeds - 1`` of ``--n-seeds``/``--seed0`` (``ValueError``
    naming the flag)."""
    if n_seeds < 1:
        raise ValueError(f"--n-seeds must be >= 1, got {n_seeds}")
    if seed0 < 0:
        raise ValueError(f"--seed0 must be >= 0, got {seed0}")
    return range(seed0, seed0 + n_seeds)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_BOX = str.maketrans("", "", "╭╮╰╯│┃")


def _error_text(call: typing.Callable[[], object]) -> str:
    """The meaningful part of tyro's error box, on one line: ``call`` is run again on a wide
    virtual terminal (no wrapped words) with stderr captured."""
    err = io.StringIO()
    wide = {"COLUMNS": "100000"}
    saved = {k: os.environ.get(k) for k in wide}
    os.environ.update(wide)
    try:
        with contextlib.redirect_stderr(err), contextlib.suppress(SystemExit):
            call()
    finally:
        for key, old in saved.items():
            if old is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = old
    lines = [_ANSI.sub("", ln).translate(_BOX).strip() for ln in err.getvalue().splitlines()]
    lines = [ln.strip("─").strip() if set(ln) <= {"─", " "} else ln for ln in lines]
    # Title line, then the message up to the first rule (an empty line after stripping).
    body: list[str] = []
    for line in lines[1:]:
        if not line:
            break
        body.append(line)
    text = " ".join(body)
    # "no type matching X|Y ...": keep the reason of the non-None candidates.
    reasons = [
        ln.removeprefix("- ").split(": ", 1)[-1]
        for ln in lines
        if ln.startswith("- <class") and "NoneType" not in ln
    ]
    if reasons and "no type matching" in text:
        text = text.split(": ", 1)[0] + ": " + "; ".join(reasons)
    return one_line(text)


def given_fields(cls: type, argv: Sequence[str]) -> set[str]:
    """The fields of the dataclass ``cls`` that ``argv`` names (by their tyro flags: the
    field's name or ``tyro.conf.arg(name=...)`` with ``-`` for ``_``, its aliases, and the
    ``--no-`` form of a flag), whatever value it gives them."""
    hints = typing.get_type_hints(cls, include_extras=True)
    flags: dict[str, str] = {}
    for f in dataclasses.fields(cls):
        names = [f.name]
        aliases: tuple[str, ...] = ()
        for meta in getattr(hints[f.name], "__metadata__", ()):
            if type(meta).__name__ == "_ArgConfig":
                names = [meta.name or f.name]
                aliases = tuple(meta.aliases or ())
        for name in names:
            flag = "--" + name.replace("_", "-")
            flags[flag] = f.name
            flags["--no-" + flag[2:]] = f.name
        for alias in aliases:
            flags[alias] = f.name
    given = set()
    for token in argv:
        if token == "--":
            break
        name = flags.get(token.split("=", 1)[0])
        if name is not None:
            given.add(name)
    return given
