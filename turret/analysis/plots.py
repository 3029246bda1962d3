"""Plots: learning curves (mean and 95% interval over seeds), interval estimates and omega."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import FuncFormatter

from turret.analysis.metrics import (
    EVAL_KEY,
    RETURN_KEY,
    TrainingOmega,
    mean_ci,
    on_grid,
    read_curve,
    smooth,
    truncate,
    with_start,
)


def _wrap(title: str) -> str:
    """``title`` broken into lines that fit the 7-inch figures (long zoo names overflowed)."""
    return "\n".join(textwrap.wrap(title, 70))


def _save(fig: plt.Figure, out: str | Path, layout: bool = True) -> Path:
    if layout:
        fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def steps_label(x: float, _pos: object = None) -> str:
    """An env-step tick: 0, 20k, 1.5M."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:.3g}M"
    return f"{x / 1e3:.3g}k" if abs(x) >= 1e3 else f"{x:.0f}"


def _runs_on_grid(
    dirs: Sequence[str | Path],
    points: int,
    until_step: float | None,
    window: int,
    key: str = RETURN_KEY,
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(grid [P], values [R, P])``: each run's ``key`` curve, its measured start at step 0,
    cut at ``until_step``, smoothed over ``window`` updates; None when no run has a point."""
    curves = []
    for d in dirs:
        steps, values = truncate(*read_curve(d, key), until_step)
        if len(steps):
            steps, values = with_start(d, steps, smooth(values, window))
            curves.append((steps, values))
    if not curves:
        return None
    grid = np.linspace(min(s[0] for s, _ in curves), max(s[-1] for s, _ in curves), points)
    return grid, on_grid(curves, grid)


def _draw(ax: plt.Axes, grid: np.ndarray, values: np.ndarray, label: str, **style) -> None:
    mean, lo, hi = mean_ci(values)
    (line,) = ax.plot(grid, mean, label=f"{label} (n={len(values)})", **style)
    if len(values) > 1:
        ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.18, lw=0)


def _caption(window: int) -> str:
    text = "mean over seeds, band: 95% t-interval; step 0: the initial policy's measured return"
    return text + (f"; smoothed over {window} updates" if window > 1 else "")


def plot_learning_curves(
    groups: Mapping[str, Sequence[str | Path]],
    out: str | Path,
    title: str = "",
    points: int = 200,
    until_step: float | None = None,
    window: int = 1,
    key: str = RETURN_KEY,
) -> Path:
    """One line per group (method): the mean over its runs with a 95% t-interval band,
    against env steps, each run starting at its measured initial return where it has one.

    Args:
        groups: ``{label: [run_dir, ...]}``.
        out: PNG path.
        title: Figure title.
        points: Resolution of the common step grid.
        until_step: Plot each run only up to this step (default: to its end).
        window: Moving average over this many updates (1: none; the caption says so).
        key: The ``metrics.csv`` column: the training return, or ``eval/return`` (the
            periodic evaluation over whole episodes, ``--eval-every``).
    """
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for label, dirs in groups.items():
        drawn = _runs_on_grid(dirs, points, until_step, window, key)
        if drawn is not None:
            _draw(ax, *drawn, label)
    ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
    ax.set_xlabel("environment steps\n" + _caption(window), fontsize=9)
    ax.set_ylabel("evaluation return" if key == EVAL_KEY else "episodic return (training)")
    ax.set_title(_wrap(title))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out)


def plot_omega(
    omega: np.ndarray,
    names: Sequence[str],
    out: str | Path,
    title: str,
    training: TrainingOmega | None = None,
) -> Path:
    """``omega [T, S]`` of one episode: which source the target listens to, step by step;
    with ``training``, a second panel of each update's mean omega over training (and the
    distillation's weight, where the run has one)."""
    panels = 1 if training is None else 2
    fig, axes = plt.subplots(1, panels, figsize=(7 * panels, 3.6), dpi=120, squeeze=False)
    ax = axes[0, 0]
    steps = np.arange(len(omega))
    ax.stackplot(steps, omega.T, labels=list(names), alpha=0.85)
    ax.set_xlim(0, max(len(omega) - 1, 1))
    ax.set_ylim(0, 1)
    ax.set_xlabel("time step of the episode")
    ax.set_ylabel("omega (source weight)")
    ax.set_title(_wrap(title))
    ax.legend(loc="upper right", fontsize=8)
    if training is not None:
        _draw_training_omega(axes[0, 1], training, names)
    return _save(fig, out)


def _draw_training_omega(ax, training: TrainingOmega, names: Sequence[str]) -> None:
    on = np.isfinite(training.omega).all(1)
    steps, omega = training.steps[on], training.omega[on]
    if len(steps):
        ax.stackplot(steps, omega.T, labels=list(names), alpha=0.85)
    ax.set_xlim(0, max(float(training.steps[-1]), 1.0))
    ax.set_ylim(0, 1)
    ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
    ax.set_xlabel("environment steps (blank: the sources are no longer weighed)")
    ax.set_ylabel("mean omega of the update's rollout")
    ax.set_title("over training")
    if training.beta is not None:
        twin = ax.twinx()
        twin.plot(training.steps, training.beta, color="black", linestyle="--", label="beta")
        twin.set_ylabel("distillation weight beta (dashed)")
        twin.set_ylim(0, max(float(np.nanmax(training.beta)), 1e-9) * 1.05)


def _styles(labels: Sequence[str]) -> dict[str, dict[str, object]]:
    """One colour per label, with a second line style past ten (tab10 repeats)."""
    colors = plt.get_cmap("tab10").colors
    dashes = ("-", "--", ":")
    return {
        lb: {"color": colors[i % 10], "linestyle": dashes[(i // 10) % 3]}
        for i, lb in enumerate(labels)
    }


def plot_task_curves(
    tasks: Mapping[str, Mapping[str, Sequence[str | Path]]],
    out: str | Path,
    points: int = 200,
    until_step: float | None = None,
    window: int = 1,
    title: str = "",
) -> Path:
    """The paper's Fig. 3 layout: one panel per task (three to a row), one line per method
    (mean over its runs, 95% t-interval band), one legend for all below the panels.

    Args:
        tasks: ``{task: {label: [run_dir]}}``.
        out: PNG path.
        points: Resolution of each panel's step grid.
        until_step: Cut every curve here (all of it when None).
        window: Moving average over this many updates (1: none; the caption says so).
        title: Figure title.
    """
    n = len(tasks)
    cols = min(3, n)
    rows = -(-n // cols)
    labels = list(dict.fromkeys(lb for groups in tasks.values() for lb in groups))
    styles = _styles(labels)
    fig, axes = plt.subplots(
        rows, cols, figsize=(4.4 * cols, 3.3 * rows + 0.5 + 0.22 * -(-len(labels) // 4)),
        dpi=120, squeeze=False,
    )  # fmt: skip
    for ax, (task, groups) in zip(axes.flat, tasks.items(), strict=False):  # n <= panels
        for label, dirs in groups.items():
            drawn = _runs_on_grid(dirs, points, until_step, window)
            if drawn is not None:
                _draw(ax, *drawn, label, **styles[label])
        ax.set_title(task, fontsize=10)
        ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel("episodic return")
    handles = [plt.Line2D([], [], lw=2, **styles[lb]) for lb in labels]
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8,
               frameon=False)  # fmt: skip
    fig.suptitle(_wrap(title) if title else "", fontsize=11)
    fig.tight_layout(rect=(0, 0.06 + 0.03 * -(-len(labels) // 4), 1, 1))
    fig.text(0.01, 0.005, "x: environment steps; " + _caption(window), fontsize=7, color="0.35")
    return _save(fig, out, layout=False)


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
