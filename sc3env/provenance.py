"""What made a result: package versions and the git commit, recorded beside every output."""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["PACKAGES", "git_commit", "package_versions"]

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


def git_commit() -> str:
    """The repository's HEAD commit, or ``"unknown"`` outside a git checkout."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def package_versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    """Python and package versions (``"not installed"`` for absent optional ones)."""
    out = {"python": platform.python_version()}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
