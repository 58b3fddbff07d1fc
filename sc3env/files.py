"""Files written as a unit: one file through a temporary sibling and a rename, a folder of
files by building it in a staging folder and swapping it into place.

A report or a saved agent is several files that must agree with each other. Writing them
one by one into the output folder means a kill half-way leaves new results beside an old
summary, and a rerun with fewer outputs (``--no-plots``) leaves stale PNGs. :func:`staged`
instead writes into ``.NAME.partial-PID-*`` beside the output folder (same file system)
and, when everything is written, puts it in place with one atomic
``renameat2(RENAME_EXCHANGE)`` (Linux; two renames elsewhere), then deletes the old folder.

An output folder that holds files the writer did not write (``owned`` says which names are
its) is never swapped away: those files stay, the writer's own files are replaced one by
one (``os.replace``) and stale ones of its kinds removed.

The one owner of atomic writes: the reports (:mod:`evaluation.report`), the agent format
(:mod:`agents.storage`) and the training callbacks all write through here.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = ["atomic_dir", "atomic_write_bytes", "atomic_write_text", "staged", "swap_into_place"]

_UMASK = os.umask(0)
os.umask(_UMASK)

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
    os.chmod(stage, 0o777 & ~_UMASK)  # mkdtemp makes 0700; publish as mkdir would
    try:
        yield stage
        swap_into_place(stage, out, owned)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def atomic_write_bytes(path: str | Path, write: Callable[[str], Any]) -> None:
    """``write(tmp)`` fills a temporary file in ``path``'s folder, then it is renamed to
    ``path`` (atomic on POSIX): readers see the old file or the new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; publish as open() would
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, lambda tmp: Path(tmp).write_text(text))


def atomic_dir(target: str | Path, fill: Callable[[Path], Any]) -> Path:
    """``fill(tmp)`` builds a staging folder that then replaces ``target`` whole
    (:func:`staged`, every name owned): a kill leaves the previous folder or the new one."""
    target = Path(target)
    with staged(target, lambda _name: True) as tmp:
        fill(tmp)
    return target
