"""Plots: learning curves (mean and std over seeds) and omega over an episode."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers
import matplotlib.pyplot as plt
import numpy as np

from turret.analysis.metrics import on_grid, read_curve, truncate


def _save(fig: plt.Figure, out: str | Path) -> Path:
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_learning_curves(
    groups: Mapping[str, Sequence[str | Path]],
    out: str | Path,
    title: str = "",
    points: int = 200,
    until_step: float | None = None,
) -> Path:
    """One line per group (method): mean over its runs, shaded +- std, against env steps.

    Args:
        groups: ``{label: [run_dir, ...]}``.
        out: PNG path.
        title: Figure title.
        points: Resolution of the common step grid.
        until_step: Plot each run only up to this step (default: to its end).
    """
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for label, dirs in groups.items():
        curves = [truncate(*read_curve(d), until_step) for d in dirs]
        curves = [c for c in curves if len(c[0])]
        if not curves:
            continue
        end = max(s[-1] for s, _ in curves)
        grid = np.linspace(min(s[0] for s, _ in curves), end, points)
        values = on_grid(curves, grid)
        with np.errstate(all="ignore"):
            mean, std = np.nanmean(values, 0), np.nanstd(values, 0)
        ax.plot(grid, mean, label=f"{label} (n={len(curves)})")
        ax.fill_between(grid, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, out)


def plot_omega(omega: np.ndarray, names: Sequence[str], out: str | Path, title: str) -> Path:
    """``omega [T, S]`` of one episode: which source the target listens to, step by step."""
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=120)
    steps = np.arange(len(omega))
    ax.stackplot(steps, omega.T, labels=list(names), alpha=0.85)
    ax.set_xlim(0, max(len(omega) - 1, 1))
    ax.set_ylim(0, 1)
    ax.set_xlabel("time step")
    ax.set_ylabel("omega (source weight)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, out)
