"""Summary metrics of learning curves, rliable-style: small functions over arrays.

A *curve* is a run's ``(global_step [U], episodic_return [U])`` from its ``metrics.csv``
(rows with no finished episode are NaN and skipped). Metrics are per run; aggregation over
seeds is the mean with a percentile-bootstrap confidence interval.
"""

from __future__ import annotations

import csv
import json
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from turret.errors import CheckpointError

RETURN_KEY = "charts/episodic_return"
#: The periodic evaluation's mean return over whole episodes (``--eval-every``).
EVAL_KEY = "eval/return"


def read_curve(run_dir: str | Path, key: str = RETURN_KEY) -> tuple[np.ndarray, np.ndarray]:
    """``(steps [U], values [U])`` of a run's ``metrics.csv``, NaN rows dropped."""
    path = Path(run_dir) / "metrics.csv"
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    steps = np.array([float(r["global_step"]) for r in rows])
    values = np.array([float(r[key]) if r.get(key) not in (None, "") else np.nan for r in rows])
    keep = np.isfinite(values)
    return steps[keep], values[keep]


def early_stop_fraction(run_dir: str | Path) -> float:
    """Fraction of a run's updates whose PPO epochs stopped early (``--ppo.target-kl``):
    ``losses/epochs`` below the run's ``update_epochs``. NaN if the run logs no epochs."""
    path = Path(run_dir)
    epochs = json.loads((path / "config.json").read_text())["run"]["ppo"].get("update_epochs", 10)
    _, done = read_curve(path, "losses/epochs")  # empty when the run logs no epochs
    return float(np.mean(done < epochs)) if len(done) else float("nan")


#: ``metrics.csv`` columns of a multi-robot run: ``robots/{robot}/episodic_return``.
ROBOT_RETURN = re.compile(r"robots/(.+)/episodic_return")


def robot_final_returns(run_dir: str | Path) -> dict[str, float]:
    """``{robot: final return}`` of each robot of a multi-robot run (``final_return`` of its
    training episodes); empty for a run of one robot."""
    path = Path(run_dir) / "metrics.csv"
    with path.open(newline="") as f:
        header = next(csv.reader(f), [])
    robots = [m.group(1) for m in map(ROBOT_RETURN.fullmatch, header) if m]
    return {r: final_return(*read_curve(run_dir, f"robots/{r}/episodic_return")) for r in robots}


#: ``metrics.csv`` columns of a transfer's source weights: ``transfer/omega_{i}_{robot}``.
OMEGA_PREFIX = "transfer/omega_"
OMEGA_ENTROPY_KEY = "transfer/omega_entropy"


def omega_first_half(run_dir: str | Path) -> tuple[np.ndarray, float] | None:
    """A transfer run's mean omega per source ``[S]`` and omega's mean entropy (nats) over the
    updates in the first half of its budget where the sources were weighed (p < 1, or the
    distillation on); None for a run that logs no omega or never weighed its sources."""
    try:
        t = training_omega(run_dir)
    except CheckpointError:
        return None
    half = json.loads((Path(run_dir) / "config.json").read_text())["run"]["total_timesteps"] / 2
    weighed = (t.steps <= half) & np.isfinite(t.omega).all(1)
    if not weighed.any():
        return None
    return t.omega[weighed].mean(0), float(np.nanmean(t.entropy[weighed]))


class TrainingOmega(NamedTuple):
    """Each update's mean omega over its rollout (``metrics.csv``)."""

    steps: np.ndarray
    """``[U]`` environment steps."""
    omega: np.ndarray
    """``[U, S]``; NaN rows where the sources were not weighed (p = 1, distillation off)."""
    entropy: np.ndarray
    """``[U]`` omega's mean entropy over the rollout (nats; ``log S`` is uniform)."""
    beta: np.ndarray | None
    """``[U]`` the distillation's weight (``--kickstart``), or None."""


def training_omega(run: str | Path) -> TrainingOmega:
    """A transfer run's mean omega per update (``transfer/omega_{i}_{robot}`` of
    ``metrics.csv``, by source index) and its distillation weight
    (``transfer/kickstart_beta``) where it has one.

    Raises:
        CheckpointError: the run logs no omega (not a run of ``turret transfer``).
    """
    with (Path(run) / "metrics.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        fields = reader.fieldnames or []
    index = {k: k[len(OMEGA_PREFIX) :].split("_")[0] for k in fields if k.startswith(OMEGA_PREFIX)}
    keys = sorted((k for k, i in index.items() if i.isdigit()), key=lambda k: int(index[k]))
    if not keys:
        raise CheckpointError(f"{run}/metrics.csv has no omega: not a run of `turret transfer`")
    number = lambda r, k: float(r.get(k) or "nan")  # noqa: E731
    beta = np.array([number(r, "transfer/kickstart_beta") for r in rows])
    return TrainingOmega(
        np.array([float(r["global_step"]) for r in rows]),
        np.array([[number(r, k) for k in keys] for r in rows]).reshape(len(rows), len(keys)),
        np.array([number(r, OMEGA_ENTROPY_KEY) for r in rows]),
        beta if np.isfinite(beta).any() else None,
    )


def truncate(
    steps: np.ndarray, values: np.ndarray, until_step: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """The curve's points at or before ``until_step`` (all of it when ``None``): what the run
    would have logged had it been trained for ``until_step`` steps."""
    if until_step is None:
        return steps, values
    keep = steps <= until_step
    return steps[keep], values[keep]


def jumpstart(steps: np.ndarray, values: np.ndarray, fraction: float = 0.05) -> float:
    """Mean return over the first ``fraction`` of the run's steps (at least one point)."""
    if len(values) == 0:
        return float("nan")
    cutoff = steps[0] + fraction * (steps[-1] - steps[0])
    return float(values[steps <= max(cutoff, steps[0])].mean())


def run_jumpstart(run_dir: str | Path, steps: np.ndarray, values: np.ndarray) -> float:
    """A run's jumpstart: the mean return of its initial policy over whole episodes when
    it measured one (``RUN/jumpstart.json``, ``--jumpstart-episodes``), else
    :func:`jumpstart` of its curve. The first update's mean return counts only the episodes
    that finished inside it, mostly short (fallen) ones, so it understates a good start."""
    path = Path(run_dir) / "jumpstart.json"
    if path.is_file():
        return float(json.loads(path.read_text())["mean"])
    return jumpstart(steps, values)


def area_under_curve(
    steps: np.ndarray, values: np.ndarray, total_steps: float | None = None
) -> float:
    """Trapezoidal area under return-vs-steps, divided by the span: the mean return over
    training (comparable across budgets). ``total_steps`` fixes the span's end."""
    if len(values) == 0:
        return float("nan")
    if len(values) == 1:
        return float(values[0])
    s, v = truncate(steps, values, total_steps)
    area = float(np.sum((s[1:] - s[:-1]) * (v[1:] + v[:-1]) / 2.0))
    return area / float(s[-1] - s[0])


def final_return(steps: np.ndarray, values: np.ndarray, fraction: float = 0.1) -> float:
    """Mean return over the last ``fraction`` of the run's steps (at least one point)."""
    if len(values) == 0:
        return float("nan")
    cutoff = steps[-1] - fraction * (steps[-1] - steps[0])
    return float(values[steps >= min(cutoff, steps[-1])].mean())


def bootstrap_ci(
    values: np.ndarray, confidence: float = 0.95, reps: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean of ``values [R]``."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return float("nan"), float("nan")
    if len(values) == 1:
        return float(values[0]), float(values[0])
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(reps, len(values)))].mean(1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def mean_ci(values: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, ...]:
    """``(mean, low, high)`` over runs of ``values [R, G]``, column by column: Student's t
    interval of the mean (NaNs dropped per column; with one run low = high = mean). With 3
    seeds t is 4.30, where the normal interval would claim 1.96 and look twice as sure."""
    from scipy import stats

    values = np.asarray(values, dtype=float)
    n = np.isfinite(values).sum(0)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # columns of one run: no spread
        mean = np.nanmean(values, 0)
        sem = np.nanstd(values, 0, ddof=1) / np.sqrt(n)
        half = stats.t.ppf(0.5 + confidence / 2.0, np.maximum(n - 1, 1)) * sem
    half = np.where(n > 1, half, 0.0)
    return mean, mean - half, mean + half


def with_start(run_dir: str | Path, steps: np.ndarray, values: np.ndarray) -> tuple:
    """The curve with the initial policy's measured return as its point at step 0, where
    the run measured one (``RUN/jumpstart.json``): the first update's return counts only
    the episodes that ended inside it, mostly falls, and understates a good start."""
    path = Path(run_dir) / "jumpstart.json"
    if not path.is_file():
        return steps, values
    start = float(json.loads(path.read_text())["mean"])
    return np.concatenate([[0.0], steps]), np.concatenate([[start], values])


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` points (the first points average fewer)."""
    if window <= 1 or len(values) == 0:
        return values
    c = np.cumsum(np.insert(np.asarray(values, dtype=float), 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def on_grid(curves: list[tuple[np.ndarray, np.ndarray]], grid: np.ndarray) -> np.ndarray:
    """``[R, G]``: each run's curve linearly interpolated onto ``grid`` (NaN outside it)."""
    out = np.full((len(curves), len(grid)), np.nan)
    for r, (s, v) in enumerate(curves):
        if len(s):
            inside = (grid >= s[0]) & (grid <= s[-1])
            out[r, inside] = np.interp(grid[inside], s, v)
    return out


def summarize(
    run_dirs: list[str | Path],
    total_steps: float | None = None,
    until_step: float | None = None,
    key: str = RETURN_KEY,
) -> dict[str, float]:
    """Per-method summary over seeds: mean, std and 95% CI of jumpstart, AUC, final return.

    Args:
        run_dirs: The method's runs (one per seed).
        total_steps: End of the AUC's span only (jumpstart and final use the whole curve).
        until_step: Cut every curve here first (see :func:`truncate`), so that all three
            metrics compare runs of different lengths at one budget.
        key: The curve: the training return, or ``EVAL_KEY`` (the periodic evaluation,
            whose AUC starts at the measured initial return at step 0, :func:`with_start`).
    """
    curves = [truncate(*read_curve(d, key), until_step) for d in run_dirs]
    if key == EVAL_KEY:
        curves = [with_start(d, *c) for d, c in zip(run_dirs, curves, strict=True)]
    table: dict[str, float] = {"runs": float(len(curves))}
    for name, fn in (
        ("jumpstart", lambda d, s, v: run_jumpstart(d, s, v)),
        ("auc", lambda d, s, v: area_under_curve(s, v, total_steps)),
        ("final", lambda d, s, v: final_return(s, v)),
    ):
        vals = np.array([fn(d, s, v) for d, (s, v) in zip(run_dirs, curves, strict=True)])
        lo, hi = bootstrap_ci(vals)
        table[f"{name}_mean"] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
        table[f"{name}_std"] = float(np.nanstd(vals)) if np.isfinite(vals).any() else float("nan")
        table[f"{name}_ci_low"], table[f"{name}_ci_high"] = lo, hi
    table["steps"] = float(min((s[-1] for s, _ in curves if len(s)), default=0.0))
    return table
