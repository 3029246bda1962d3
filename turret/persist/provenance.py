"""Provenance of a run: the code version, the libraries and the CPU behind a result.

Recorded in every ``config.json`` and checkpoint (``code_version()``), because the same
seed gives different returns under, e.g., mujoco 4.0.1 and 4.1.0 (``constraints.txt``
pins the tested versions), and on CPUs whose matrix kernels round differently: the
demo's jumpstart is 453.7 with PyTorch's AVX2 kernels and 412.8 with
``ATEN_CPU_CAPABILITY=default`` on the same machine (README, "How far numbers move").
"""

from __future__ import annotations

import functools
import platform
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


def cpu_info() -> dict[str, str | None]:
    """``{"machine", "model", "torch_capability"}``: the CPU architecture, its model name
    (from ``/proc/cpuinfo`` on Linux, else ``platform.processor()``) and the SIMD level
    whose kernels PyTorch dispatches to (``AVX2``, ``AVX512``, ...; set by the CPU or by
    ``ATEN_CPU_CAPABILITY``). Runs that differ here may differ in the last bits of every
    matrix product, and a training curve of one seed drifts from there."""
    import torch

    model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "machine": platform.machine() or None,
        "model": model or platform.processor() or None,
        "torch_capability": torch.backends.cpu.get_cpu_capability(),
    }


@functools.cache
def code_version() -> dict[str, Any]:
    """``{"turret": version, "git_commit": sha or None, "git_dirty": bool or None,
    "libraries": library_versions(), "cpu": cpu_info()}``."""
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
        "cpu": cpu_info(),
    }
