"""Command-line plumbing shared by the ``evaluate.py`` subcommands.

* :class:`ArgumentParser`: argparse, but a bad argument is one line on stderr and exit 2
  (argparse prints the whole usage first);
* :class:`UsageError`: a configuration or argument error found after parsing (a
  ``ValueError``, so library callers catch it as one);
* :func:`one_line`: how ``evaluate.py`` prints such an error (no traceback unless
  ``--debug``).
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

__all__ = [
    "EXIT_INTERRUPTED",
    "EXIT_USAGE",
    "ArgumentParser",
    "UsageError",
    "one_line",
    "report_error",
]

EXIT_USAGE = 2
"""Exit status of a configuration or argument error (as argparse's)."""
EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT), also when a partial report was written."""


class UsageError(ValueError):
    """A configuration or argument error: the message names the file, loop and field."""


class ArgumentParser(argparse.ArgumentParser):
    """An ``argparse.ArgumentParser`` whose errors are one line (and exit 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)} (see --help)\n")


def one_line(message: object) -> str:
    """A message on one line (whitespace runs, newlines included, become one space)."""
    return " ".join(str(message).split())


def report_error(prog: str, exc: BaseException) -> int:
    """Print ``prog: error: ...`` for a configuration error; returns the exit status."""
    text = one_line(exc) or type(exc).__name__
    print(f"{prog}: error: {text} (--debug shows the traceback)", file=sys.stderr)
    return EXIT_USAGE
