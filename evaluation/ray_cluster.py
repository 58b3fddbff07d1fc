"""Connecting to Ray: the engine of ``evaluate.py compare --backend ray`` and of
``train.py --tune-seeds/--tune-grid`` past one machine (``docs/ray.md``).

* :func:`connected`: ``ray.init`` for the duration of a ``with`` block, then
  ``ray.shutdown`` (a connection that was already open is left as it was). Without an
  address it starts a private local Ray; with one (``--ray-address HOST:PORT`` of a head
  node started by ``ray start --head``) it joins that cluster and ships this checkout to the
  workers as the job's ``working_dir`` (git-ignored folders, ``results/`` and ``runs/``
  stay behind), so the other nodes need the same Python packages but not the code;
* :func:`pack_folder` / :func:`unpack_folder`: a folder as bytes through Ray's object store
  (agents sent to the workers, trial folders sent back to the driver's node), so a
  cluster's nodes need not share a filesystem.

Retries are Ray's own (``max_retries`` of the comparison's remote functions; for the
training trials, Ray Tune's ``FailureConfig(max_failures=...)``): a job whose worker dies (a
node lost, a process killed, out of memory) is run again; one that raises is not.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import socket
import tarfile
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

from evaluation.cli import UsageError, one_line

__all__ = [
    "RAY_EXCLUDES",
    "ROOT",
    "connected",
    "pack_folder",
    "require_ray",
    "unpack_folder",
]

ROOT = Path(__file__).resolve().parents[1]
"""This checkout: the ``working_dir`` shipped to a cluster's workers."""

RAY_EXCLUDES = [
    ".venv/",
    ".git/",
    "results/",
    "runs/",
    "*.egg-info/",
    "__pycache__/",
    ".pytest_cache/",
    ".ruff_cache/",
    ".hypothesis/",
]
"""Never shipped to the workers (Ray also skips what ``.gitignore`` lists)."""

_THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def require_ray(flag: str = "--backend ray") -> ModuleType:
    """``import ray``, or a one-line :class:`UsageError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UsageError(
            f"{flag} needs Ray: pip install -e '.[ray]' (or pip install ray)"
        ) from None
    return ray


def init_kwargs(address: str | None, num_cpus: int | None) -> dict[str, Any]:
    """The ``ray.init`` arguments: a private local Ray of ``num_cpus`` CPUs, or ``address``."""
    init: dict[str, Any] = {"ignore_reinit_error": True, "include_dashboard": False}
    if address is None:
        if num_cpus is not None:
            init["num_cpus"] = num_cpus
        # Local workers import this checkout as the driver does.
        path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
        init["runtime_env"] = {"env_vars": {"PYTHONPATH": path, **_THREADS}}
    else:
        init["address"] = address
        init["runtime_env"] = {
            "working_dir": str(ROOT),
            "excludes": list(RAY_EXCLUDES),
            "env_vars": dict(_THREADS),
        }
    return init


@contextlib.contextmanager
def connected(
    address: str | None, num_cpus: int | None = None, flag: str = "--ray-address"
) -> Iterator[ModuleType]:
    """Ray, initialized for the block (see the module docstring); a cluster that cannot be
    reached (wrong address, missing token) is a one-line :class:`UsageError`."""
    ray = require_ray("--backend ray" if flag == "--ray-address" else flag)
    if ray.is_initialized():
        yield ray
        return
    if address is not None:
        _probe(address, flag)
    try:
        ray.init(**init_kwargs(address, num_cpus))
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as err:
        where = f"{flag} {address}" if address is not None else "a local Ray"
        raise UsageError(f"{where}: cannot start or reach Ray: {one_line(err)}") from err
    try:
        yield ray
    finally:
        ray.shutdown()


def _probe(address: str, flag: str, timeout_s: float = 5.0) -> None:
    """A ``HOST:PORT`` where nothing listens fails now, not after Ray's minutes of retries."""
    host, sep, port = address.strip().rpartition(":")
    if not address.strip():
        raise UsageError(f"{flag}: give HOST:PORT of a Ray head node (or 'auto')")
    if address.strip() == "auto" or "://" in address:
        return  # Ray finds the local head node / a Ray Client address: Ray's own checks
    if not sep or not host or not port.isdigit():
        raise UsageError(f"{flag} {address}: want HOST:PORT of a Ray head node (or 'auto')")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as err:
        raise UsageError(
            f"{flag} {address}: no Ray head node answers there ({one_line(err)}); start one "
            "with `ray start --head --port=PORT` and pass the address it prints"
        ) from None


# -- folders through the object store ------------------------------------------------------
def pack_folder(folder: Path, top_level_only: bool = False) -> bytes:
    """``folder``'s files as an uncompressed tar (names relative to it, sorted)."""
    folder = Path(folder)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        paths = folder.iterdir() if top_level_only else folder.rglob("*")
        for path in sorted(paths):
            if path.is_file() and not path.is_symlink():
                tar.add(path, arcname=path.relative_to(folder).as_posix(), recursive=False)
    return buf.getvalue()


def unpack_folder(data: bytes, dest: Path) -> Path:
    """Write :func:`pack_folder`'s bytes into ``dest`` (created; members stay inside it)."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        tar.extractall(dest, filter="data")
    return dest


def materialized(data: bytes, name: str) -> Path:
    """:func:`pack_folder`'s bytes as a folder ``name`` in this node's temp dir, once per
    content (a worker that loads the same agent for many jobs writes it once)."""
    digest = hashlib.sha256(data).hexdigest()[:20]
    base = Path(tempfile.gettempdir()) / "sc3env-ray"
    dest = base / digest / name
    if not (dest.parent / ".complete").exists():
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{digest}-", dir=base))
        unpack_folder(data, tmp / name)
        (tmp / ".complete").write_text("")
        try:
            tmp.rename(dest.parent)
        except OSError:  # another worker published it first
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    return dest
