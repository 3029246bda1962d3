"""Plots: learning curves (mean and std over seeds) and omega over an episode."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers
import matplotlib.pyplot as plt
import numpy as np

from turret.analysis.metrics import on_grid, read_curve, truncate


def _wrap(title: str) -> str:
    """``title`` broken into lines that fit the 7-inch figures (long zoo names overflowed)."""
    return "\n".join(textwrap.wrap(title, 70))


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
    ax.set_title(_wrap(title))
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
    ax.set_title(_wrap(title))
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, out)


def plot_task_curves(
    tasks: Mapping[str, Mapping[str, Sequence[str | Path]]],
    out: str | Path,
    points: int = 200,
    until_step: float | None = None,
) -> Path:
    """The paper's Fig. 3 layout: one panel per task, one line per method (mean over its
    runs, shaded +- std), against env steps, each curve cut at ``until_step`` (all of it
    when None). ``tasks``: ``{task: {label: [run_dir]}}``."""
    n = len(tasks)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.8), dpi=120, squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    labels = list(dict.fromkeys(lb for groups in tasks.values() for lb in groups))
    for ax, (task, groups) in zip(axes[0], tasks.items(), strict=True):
        for label, dirs in groups.items():
            cut = (truncate(*read_curve(d), until_step) for d in dirs)
            curves = [c for c in cut if len(c[0])]
            if not curves:
                continue
            grid = np.linspace(min(s[0] for s, _ in curves), max(s[-1] for s, _ in curves), points)
            values = on_grid(curves, grid)
            with np.errstate(all="ignore"):
                mean, std = np.nanmean(values, 0), np.nanstd(values, 0)
            color = colors[labels.index(label) % len(colors)]
            ax.plot(grid, mean, color=color, label=f"{label} (n={len(curves)})")
            ax.fill_between(grid, mean - std, mean + std, color=color, alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("episodic return")
    return _save(fig, out)


def plot_intervals(
    tasks: Mapping[str, Mapping[str, Mapping[str, tuple[float, float, float]]]], out: str | Path
) -> Path:
    """IQM and 95% CI of each method, one row of panels per task and one panel per metric.
    ``tasks``: ``{task: {label: {metric: (iqm, low, high)}}}``."""
    metrics = list(dict.fromkeys(m for g in tasks.values() for v in g.values() for m in v))
    rows = len(tasks)
    height = max(1.8, 0.45 * max(len(g) for g in tasks.values()) + 1.0)
    fig, axes = plt.subplots(
        rows, len(metrics), figsize=(3.6 * len(metrics), height * rows), dpi=120, squeeze=False
    )
    for r, (task, groups) in enumerate(tasks.items()):
        labels = list(groups)
        for c, metric in enumerate(metrics):
            ax = axes[r][c]
            for i, label in enumerate(labels):
                mid, lo, hi = groups[label].get(metric, (np.nan,) * 3)
                ax.plot([lo, hi], [i, i], lw=6, alpha=0.5, solid_capstyle="butt")
                ax.plot([mid], [i], "k|", ms=12)
            ax.set_yticks(range(len(labels)), labels if c == 0 else [""] * len(labels))
            ax.set_ylim(-0.7, len(labels) - 0.3)
            ax.set_title(f"{task}: {metric} (IQM)", fontsize=9)
            ax.grid(axis="x", alpha=0.3)
    return _save(fig, out)
