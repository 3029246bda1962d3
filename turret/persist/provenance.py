"""Provenance of a run: the code version and the versions of the libraries behind a result.

Recorded in every ``config.json`` and checkpoint (``code_version()``), because the same
seed gives different returns under, e.g., mujoco 4.0.1 and 4.1.0 (``constraints.txt``
pins the tested versions).
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path
from typing import Any

#: Libraries whose versions change results for the same seed (physics, numerics).
RECORDED_LIBRARIES = ("mujoco", "gymnasium", "numpy", "torch")


def library_versions() -> dict[str, str | None]:
    """``{name: installed version or None}`` of ``RECORDED_LIBRARIES``.

    The same seed gives different returns under mujoco 4.0.1 and 4.1.0, so every run and
    checkpoint records these next to the code version (``constraints.txt`` pins them).
    """
    from importlib import metadata

    versions = {}
    for name in RECORDED_LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


@functools.cache
def code_version() -> dict[str, Any]:
    """``{"turret": version, "git_commit": sha or None, "git_dirty": bool or None,
    "libraries": library_versions()}``."""
    import turret

    root = Path(turret.__file__).resolve().parent.parent
    commit = dirty = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
        dirty = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "turret": turret.__version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "libraries": library_versions(),
    }
