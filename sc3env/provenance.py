"""What made a result: package versions and the git commit, recorded beside every output."""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["PACKAGES", "git_commit", "git_state", "package_versions"]

PACKAGES = (
    "sc3env",
    "numpy",
    "scipy",
    "gymnasium",
    "stable-baselines3",
    "torch",
    "cvxpy",
    "clarabel",
    "matplotlib",
    "tqdm",
    "ray",
)


def git_state() -> dict[str, str | bool | None]:
    """``{"commit": HEAD, "dirty": tracked files changed}`` of the checkout this package runs
    from; both ``None`` outside a git checkout (or without git)."""
    root = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": head, "dirty": bool(dirty)}


def git_commit(*, mark_dirty: bool = False) -> str:
    """The HEAD commit (``"unknown"`` outside a git checkout); ``mark_dirty``: with
    ``"+dirty"`` appended when tracked files differ from it."""
    state = git_state()
    if state["commit"] is None:
        return "unknown"
    return str(state["commit"]) + ("+dirty" if mark_dirty and state["dirty"] else "")


def package_versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    """Python and package versions (``"not installed"`` for absent optional ones)."""
    out = {"python": platform.python_version()}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
