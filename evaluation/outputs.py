"""Reports written as a unit: build every file in a staging folder, then swap it into place.

A report is several files (tables, ``summary.md``, PNGs) that must agree with each other.
Writing them one by one into the output folder means a kill half-way leaves new results
beside an old summary, and a rerun with fewer outputs (``--no-plots``) leaves stale PNGs.
:func:`staged` instead writes into ``.NAME.partial-PID-*`` beside the output folder (same
file system) and, when everything is written, puts it in place with one atomic
``renameat2(RENAME_EXCHANGE)`` (Linux; two renames elsewhere), then deletes the old folder.

An output folder that holds files the report did not write (``owned`` says which names are
its) is never swapped away: those files stay, the report's own files are replaced one by
one (``os.replace``) and stale ones of its kinds removed.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["staged", "swap_into_place"]

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2``); False where unsupported."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _clean_stale_stages(out: Path) -> None:
    """Remove staging folders of earlier runs that were killed (their process is gone)."""
    for p in out.parent.glob(f".{out.name}.partial-*"):
        pid = p.name.rsplit(".partial-", 1)[-1].split("-", 1)[0]
        if p.is_dir() and pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)


def swap_into_place(stage: Path, out: Path, owned: Callable[[str], bool]) -> None:
    """Make ``stage``'s content the content of ``out`` (see the module docstring)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if not out.exists():
        os.rename(stage, out)
        return
    foreign = [p.name for p in out.iterdir() if not owned(p.name)]
    if foreign:
        for p in out.iterdir():  # stale report files of ours go; other files stay
            if owned(p.name) and not (stage / p.name).exists():
                p.unlink() if not p.is_dir() else shutil.rmtree(p)
        for p in stage.iterdir():
            os.replace(p, out / p.name)
        stage.rmdir()
        return
    if _exchange(stage, out):
        shutil.rmtree(stage)  # now the old folder
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{os.getpid()}-", dir=out.parent))
    os.rename(out, old / out.name)
    os.rename(stage, out)
    shutil.rmtree(old)


@contextlib.contextmanager
def staged(out: Path, owned: Callable[[str], bool]) -> Iterator[Path]:
    """``with staged(out, owned) as tmp:`` write into ``tmp``; on a clean exit ``tmp``
    replaces ``out`` (see :func:`swap_into_place`); on an exception it is deleted and ``out``
    is left as it was."""
    out = Path(os.path.abspath(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    _clean_stale_stages(out)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-", dir=out.parent))
    try:
        yield stage
        swap_into_place(stage, out, owned)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def json_safe(value: Any) -> Any:
    """``value`` as plain JSON data: NaN and infinities become ``None`` (bare ``NaN`` is not
    JSON), numpy scalars and arrays Python numbers and lists, tuples lists, dict keys
    strings, anything else its ``str``."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer | np.bool_):
        return value.item()
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, dict):
        return {str(k): json_safe(x) for k, x in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(x) for x in value]
    if isinstance(value, str | int | bool) or value is None:
        return value
    return str(value)
