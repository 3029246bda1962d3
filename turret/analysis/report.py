"""``turret report DIR``: a Markdown report with figures of every run below a directory.

Runs are found by their ``config.json``; a run's task is its target robot, its label the
run directory's name without ``__sSEED`` (the grid's layout ``OUT/TARGET/LABEL__sSEED``;
elsewhere the method name). A grid's ``experiment.json`` adds the spec's order of methods
and its from-scratch reference.

Per task and label, over seeds (rliable, Agarwal et al. 2021):

* jumpstart (the initial policy's mean return over whole episodes where the run measured
  it, ``--jumpstart-episodes``; else the mean return over the first 5% of steps), AUC
  (mean return over training), final return (last 10%): interquartile mean (IQM) with a
  stratified-bootstrap 95% CI;
* time to threshold: median steps until the run's return (a 5-update moving average)
  first reaches the threshold, by default the from-scratch reference's mean final return;
* transfer ratio: ``(AUC - AUC_scratch) / |AUC_scratch|`` of the IQMs (Taylor & Stone's
  area ratio; the absolute value keeps its sign meaningful for negative returns).

With several tasks, an aggregate IQM of the final return, min-max normalised per task
over all its runs, is bootstrapped over runs within tasks. Runs still training (their
directory's lock is held) or stopped before their budget are listed and marked; they
enter the statistics with the steps they have.

``--include DIR`` adds the runs of other directories (a reference that a stage did not
train again, e.g. another grid's from-scratch runs), and ``--budget STEPS`` cuts every
curve at that many steps (``metrics.truncate``), so that runs trained for different
budgets are compared at the same one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from turret.analysis.metrics import (
    area_under_curve,
    early_stop_fraction,
    final_return,
    omega_first_half,
    read_curve,
    robot_final_returns,
    run_jumpstart,
    truncate,
)
from turret.persist.checkpoint import atomic_write_json

REPS = 2000
"""Bootstrap replications of every interval."""


@dataclasses.dataclass(frozen=True)
class RunInfo:
    path: Path
    task: str
    label: str
    seed: int
    status: str
    """``finished``, ``running`` (lock held) or ``stopped`` (before its budget)."""
    steps: float
    total_steps: int


def discover(root: str | Path) -> list[RunInfo]:
    """Every run directory below ``root`` (any depth), in path order."""
    from turret.persist.run_dir import RunLock

    runs = []
    for config_path in sorted(Path(root).rglob("config.json")):
        path = config_path.parent
        if not (path / "metrics.csv").is_file():
            continue
        cfg = json.loads(config_path.read_text())
        run = cfg.get("run", {})
        ppo = run.get("ppo", {})
        per_update = ppo.get("steps_per_update", 2048)
        total = -(-run.get("total_timesteps", 0) // per_update) * per_update
        match = re.fullmatch(r"(.+)__s(\d+)", path.name)
        label = match.group(1) if match else cfg.get("method", path.name)
        seed = int(match.group(2)) if match else int(run.get("seed", 0))
        steps, _ = read_curve(path)
        done = (
            json.loads((path / "model.json").read_text()).get("global_step", 0)
            if (path / "model.json").is_file()
            else 0
        )
        if RunLock.holder(path) is not None:
            status = "running"
        elif done >= total:
            status = "finished"
        else:
            status = "stopped"
        last = float(steps[-1]) if len(steps) else 0.0
        runs.append(RunInfo(path, run.get("env", "?"), label, seed, status, last, total))
    return runs


def iqm_ci(scores: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """``(IQM, CI low, CI high)`` of ``scores [R]`` or ``[R, T]`` by rliable's stratified
    bootstrap (percentile, 95%). NaN scores are dropped (1-D only)."""
    from rliable import library as rly
    from rliable import metrics

    logging.getLogger("absl").setLevel(logging.WARNING)  # rliable logs every estimate at INFO
    scores = np.asarray(scores, dtype=float)
    if scores.ndim == 1:
        scores = scores[np.isfinite(scores)][:, None]
    if scores.shape[0] == 0:
        return float("nan"), float("nan"), float("nan")
    point = float(metrics.aggregate_iqm(scores))
    if scores.shape[0] == 1:
        return point, point, point
    # rliable's stratified bootstrap draws its indices from numpy's global RNG (its
    # random_state argument no longer reaches them under arch 7), so seed that, and put
    # the caller's state back afterwards.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        _, interval = rly.get_interval_estimates(
            {"x": scores}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=REPS
        )
    finally:
        np.random.set_state(saved)
    return point, float(interval["x"][0, 0]), float(interval["x"][1, 0])


def time_to_threshold(
    steps: np.ndarray, values: np.ndarray, threshold: float, window: int = 5
) -> float:
    """First step at which the ``window``-point moving average reaches ``threshold``
    (``inf`` if it never does)."""
    if len(values) == 0:
        return float("inf")
    w = min(window, len(values))
    smooth = np.convolve(values, np.ones(w) / w, mode="valid")
    hit = np.nonzero(smooth >= threshold)[0]
    return float(steps[hit[0] + w - 1]) if len(hit) else float("inf")


def _mean_finite(values: list[float]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def task_table(
    runs: list[RunInfo], scratch: str | None, threshold: float | None, budget: float | None = None
) -> tuple[list[dict[str, Any]], float | None]:
    """One row of statistics per label of one task, every curve cut at ``budget`` steps
    (all of it when None); returns ``(rows, threshold used)``. A row's ``at_start`` counts
    its runs whose initial policy already scores the threshold: their time to it measures
    nothing, and the report flags them."""
    labels = list(dict.fromkeys(r.label for r in runs))
    paths = {lb: [r.path for r in runs if r.label == lb] for lb in labels}
    curves = {lb: [truncate(*read_curve(p), budget) for p in ps] for lb, ps in paths.items()}
    per_run = {
        lb: {
            "jumpstart": np.array(
                [run_jumpstart(p, s, v) for p, (s, v) in zip(paths[lb], cs, strict=True)]
            ),
            "auc": np.array([area_under_curve(s, v) for s, v in cs]),
            "final": np.array([final_return(s, v) for s, v in cs]),
        }
        for lb, cs in curves.items()
    }
    if threshold is None and scratch in per_run:
        threshold = float(np.nanmean(per_run[scratch]["final"]))
    rows = []
    for lb in labels:
        mine = [r for r in runs if r.label == lb]
        row: dict[str, Any] = {
            "label": lb,
            "runs": len(mine),
            "finished": sum(r.status == "finished" for r in mine),
            "running": sum(r.status == "running" for r in mine),
            "steps": min(min(r.steps, budget or r.steps) for r in mine),
            "early_stops": _mean_finite([early_stop_fraction(p) for p in paths[lb]]),
            **_omega_row([omega_first_half(p) for p in paths[lb]]),
        }
        for metric, vals in per_run[lb].items():
            row[metric] = iqm_ci(vals)
            row[f"{metric}_runs"] = vals
        per_robot = [robot_final_returns(p) for p in paths[lb]]
        if per_robot and per_robot[0]:  # one policy of several robots: each robot's final
            row["robots"] = {
                name: iqm_ci(np.array([f.get(name, np.nan) for f in per_robot]))
                for name in per_robot[0]
            }
        if threshold is not None:
            times = np.array([time_to_threshold(s, v, threshold) for s, v in curves[lb]])
            row["time_to_threshold"] = float(np.median(times))
            row["reached"] = int(np.isfinite(times).sum())
            row["at_start"] = int((per_run[lb]["jumpstart"] >= threshold).sum())
        if scratch in per_run and lb != scratch:
            ref = iqm_ci(per_run[scratch]["auc"])[0]
            row["transfer_ratio"] = (row["auc"][0] - ref) / abs(ref) if ref else float("nan")
        rows.append(row)
    return rows, threshold


def _omega_row(per_run: list[tuple[np.ndarray, float] | None]) -> dict[str, Any]:
    """``omega`` (the mean over runs of each source's mean weight in the first half of
    training) and ``omega_entropy`` (likewise, nats), where the runs weighed their sources."""
    found = [x for x in per_run if x is not None]
    if not found or len({len(w) for w, _ in found}) != 1:
        return {}
    return {
        "omega": np.mean([w for w, _ in found], axis=0),
        "omega_entropy": float(np.mean([h for _, h in found])),
    }


def _omega_cell(row: dict[str, Any]) -> str:
    if "omega" not in row:
        return "-"
    weights = " / ".join(f"{w:.2f}" for w in row["omega"])
    return f"{weights} (H {row['omega_entropy']:.2f} of {np.log(len(row['omega'])):.2f})"


def aggregate_final(
    tables: Mapping[str, list[dict[str, Any]]],
) -> dict[str, tuple[float, float, float]]:
    """IQM and CI over tasks of each label's final return, min-max normalised per task
    over all of that task's runs (labels present in every task; runs cut to the fewest)."""
    labels = [lb["label"] for lb in next(iter(tables.values()))]
    labels = [lb for lb in labels if all(any(r["label"] == lb for r in t) for t in tables.values())]
    columns: dict[str, list[np.ndarray]] = {lb: [] for lb in labels}
    for rows in tables.values():
        every = np.concatenate([r["final_runs"] for r in rows])
        lo, hi = np.nanmin(every), np.nanmax(every)
        for r in rows:
            if r["label"] in columns:
                columns[r["label"]].append((r["final_runs"] - lo) / ((hi - lo) or 1.0))
    out = {}
    for lb, cols in columns.items():
        n = min(len(c) for c in cols)
        out[lb] = iqm_ci(np.stack([c[:n] for c in cols], axis=1))
    return out


def _fmt(x: tuple[float, float, float]) -> str:
    return f"{x[0]:.1f} [{x[1]:.1f}, {x[2]:.1f}]"


def _steps(x: float) -> str:
    return "never" if not np.isfinite(x) else f"{x / 1e3:,.0f}k"


@dataclasses.dataclass(frozen=True)
class Collected:
    """The runs a report covers, grouped by task, in the grid's order of methods."""

    root: Path
    runs: list[RunInfo]
    by_task: dict[str, list[RunInfo]]
    manifest: dict[str, Any]
    """The grid's ``experiment.json`` (empty outside a grid)."""
    scratch: str | None
    include: tuple[str | Path, ...]


def collect(
    root: str | Path,
    include: tuple[str | Path, ...] = (),
    scratch: str | None = None,
    methods: tuple[str, ...] = (),
) -> Collected:
    """Every run below ``root`` and the ``include`` directories, each once, ordered by the
    grid's methods; only the labels in ``methods`` when it names some.

    Raises:
        ConfigError: no run, a run found twice, an unknown ``scratch`` or ``methods`` label.
    """
    from turret.errors import ConfigError

    root = Path(root)
    runs = discover(root)
    if not runs:
        raise ConfigError(f"no run directories (config.json + metrics.csv) below {root}")
    for extra in include:
        found = discover(extra)
        if not found:
            raise ConfigError(f"--include {extra}: no run directories below it")
        runs += found
    runs = list({r.path.resolve(): r for r in runs}.values())  # a directory included twice
    seen: dict[tuple[str, str, int], Path] = {}
    for r in runs:
        other = seen.setdefault((r.task, r.label, r.seed), r.path)
        if other != r.path:
            raise ConfigError(
                f"{r.task} {r.label} seed {r.seed} is both {other} and {r.path}; include "
                "each run once (rename one run directory's label to keep both)"
            )
    unknown = sorted(set(methods) - {r.label for r in runs})
    if unknown:
        raise ConfigError(f"--methods {unknown}: no run has that label")
    if methods:
        runs = [r for r in runs if r.label in methods]
    manifest_path = root / "experiment.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    rank = {lb: i for i, lb in enumerate(manifest.get("methods", []))}
    runs.sort(key=lambda r: (rank.get(r.label, len(rank)), r.label, r.seed))
    if scratch is not None and not any(r.label == scratch for r in runs):
        raise ConfigError(f"--scratch {scratch!r}: no run has that label")
    tasks = list(dict.fromkeys(manifest.get("tasks", {}))) + sorted({r.task for r in runs})
    tasks = [t for t in dict.fromkeys(tasks) if any(r.task == t for r in runs)]
    by_task = {t: [r for r in runs if r.task == t] for t in tasks}
    scratch = scratch or manifest.get("scratch")  # a grid's may not have run yet
    return Collected(root, runs, by_task, manifest, scratch, tuple(include))


def compute(
    c: Collected, thresholds: Mapping[str, float], budget: float | None
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, float | None]]:
    """``(tables, thresholds used)``: ``task_table`` of every task."""
    tables, used = {}, {}
    for t, rs in c.by_task.items():
        tables[t], used[t] = task_table(rs, c.scratch, thresholds.get(t), budget)
    return tables, used


def _number(x: float) -> float | None:
    """JSON's number for ``x``: None for NaN and infinity (never reached)."""
    return float(x) if np.isfinite(x) else None


def summary(
    tables: Mapping[str, list[dict[str, Any]]], used: Mapping[str, float | None]
) -> dict[str, Any]:
    """The tables as JSON data (``report/summary.json``): per task its threshold and, per
    label, each metric's ``[IQM, low, high]`` and per-run values."""
    out: dict[str, Any] = {}
    for task, rows in tables.items():
        labels: dict[str, Any] = {}
        for row in rows:
            entry = {k: row[k] for k in ("runs", "finished", "steps")}
            for m in ("jumpstart", "auc", "final"):
                entry[m] = [_number(x) for x in row[m]]
                entry[f"{m}_runs"] = [_number(x) for x in row[f"{m}_runs"]]
            for k in ("time_to_threshold", "reached", "at_start", "transfer_ratio", "early_stops"):
                if k in row:
                    entry[k] = _number(row[k])
            if "robots" in row:
                entry["robots_final"] = {
                    n: [_number(x) for x in v] for n, v in row["robots"].items()
                }
            if "omega" in row:
                entry["omega_first_half"] = [_number(w) for w in row["omega"]]
                entry["omega_entropy_first_half"] = _number(row["omega_entropy"])
            labels[row["label"]] = entry
        thr = used[task]
        out[task] = {"threshold": None if thr is None else _number(thr), "methods": labels}
    return out


def _task_lines(task: str, rows: list[dict[str, Any]], thr: float | None, given: bool) -> list[str]:
    """A task's section: its threshold, the table, and the flag of rows starting above it."""
    lines = [f"## {task}", ""]
    if thr is not None:
        how = "given" if given else "scratch's mean final return"
        lines += [f"Threshold: {thr:.1f} ({how})", ""]
    lines += [
        "| method | runs (finished) | steps | jumpstart | AUC | final return | time to threshold | transfer ratio | updates stopped early | omega, first half (entropy) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for row in rows:
        state = f"{row['runs']} ({row['finished']})" + (
            f", {row['running']} running" if row["running"] else ""
        )
        ttt = "-"
        if "time_to_threshold" in row:
            ttt = f"{_steps(row['time_to_threshold'])} ({row['reached']}/{row['runs']})"
            if row["at_start"]:
                ttt += f", {row['at_start']} at start"
        ratio = f"{row['transfer_ratio']:+.2f}" if "transfer_ratio" in row else "-"
        early = f"{row['early_stops']:.0%}" if np.isfinite(row["early_stops"]) else "-"
        lines.append(
            f"| {row['label']} | {state} | {row['steps']:,.0f} | {_fmt(row['jumpstart'])} | "
            f"{_fmt(row['auc'])} | {_fmt(row['final'])} | {ttt} | {ratio} | {early} | "
            f"{_omega_cell(row)} |"
        )
    lines += _robot_lines(rows)
    low = [f"{r['label']} ({r['at_start']}/{r['runs']})" for r in rows if r.get("at_start")]
    if low:
        lines += [
            "",
            f"**Threshold below the start** of {', '.join(low)} runs: their initial policy "
            "already scores it, so their time to threshold measures nothing. Give "
            f"`--threshold {task}=RETURN` above their jumpstart to compare speeds.",
        ]
    return [*lines, ""]


def _robot_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The final return of each robot of the rows that trained one policy on several."""
    multi = [r for r in rows if "robots" in r]
    if not multi:
        return []
    names = list(dict.fromkeys(n for r in multi for n in r["robots"]))
    lines = [
        "", "Each robot of a set, final return of its training episodes, IQM [95% CI]:", "",
        "| method | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names),
    ]  # fmt: skip
    for r in multi:
        cells = [_fmt(r["robots"][n]) if n in r["robots"] else "-" for n in names]
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    return lines


def _results_table(tables: Mapping[str, list[dict[str, Any]]]) -> list[str]:
    """Methods x tasks, one table per metric (the results table of a grid of tasks)."""
    tasks = list(tables)
    labels = list(dict.fromkeys(r["label"] for rows in tables.values() for r in rows))
    cells = {(t, r["label"]): r for t, rows in tables.items() for r in rows}
    lines = ["## Results table", ""]
    for metric, name in (("jumpstart", "Jumpstart"), ("auc", "AUC"), ("final", "Final return")):
        lines += [f"{name}, IQM [95% CI]:", "", "| method | " + " | ".join(tasks) + " |"]
        lines.append("|---|" + "---:|" * len(tasks))
        for lb in labels:
            row = [_fmt(cells[t, lb][metric]) if (t, lb) in cells else "-" for t in tasks]
            lines.append(f"| {lb} | " + " | ".join(row) + " |")
        lines.append("")
    return lines


def render(
    c: Collected,
    tables: Mapping[str, list[dict[str, Any]]],
    used: Mapping[str, float | None],
    thresholds: Mapping[str, float],
    budget: float | None,
    figures: tuple[str, str],
    methods: tuple[str, ...] = (),
    window: int = 1,
) -> str:
    """``report.md``'s text: the command that made it, the method, the figures, the tables."""
    m = c.manifest
    lines = [f"# Report: {m.get('experiment', c.root.name)}" + (
        f" ({m['scale']} scale)" if "scale" in m else ""), ""]  # fmt: skip
    if m.get("about"):
        lines += [m["about"], ""]
    command = " ".join(
        [f"turret report --run {c.root}", *(f"--include {d}" for d in c.include)]
        + ([f"--budget {budget:.0f}"] if budget is not None else [])
        + ([f"--scratch {c.scratch}"] if c.scratch and c.scratch != m.get("scratch") else [])
        + [f"--threshold {t}={v:g}" for t, v in thresholds.items()]
        + [f"--methods {lb}" for lb in methods]
        + ([f"--smooth {window}"] if window > 1 else [])
    )
    lines += [
        f"Made by `{command}` from {len(c.runs)} runs"
        + (f", every curve cut at {budget:,.0f} steps" if budget is not None else "")
        + ". IQM over seeds with "
        f"stratified-bootstrap 95% CIs (rliable, {REPS} replications). Jumpstart: the "
        "initial policy's mean return over whole episodes (`jumpstart.json`) where a run "
        "measured it, else the mean return over the first 5% of steps; AUC: mean return "
        "over training; final: last 10%. Time to threshold: median steps until a run's "
        "5-update moving average reaches the threshold. Updates stopped early: the share of "
        "PPO updates whose epochs a target KL cut short. Transfer ratio: (AUC - AUC scratch) / |AUC scratch|"
        + (f", scratch = `{c.scratch}`." if c.scratch else " (no scratch reference).")
        + " Curves: mean over seeds with a 95% t-interval band, from each run's measured "
        "initial return at step 0" + (f", smoothed over {window} updates." if window > 1 else "."),
        "",
        f"![learning curves]({figures[0]})",
        "",
        f"![interval estimates]({figures[1]})",
        "",
    ]
    if len(tables) > 1:
        lines += _results_table(tables)
    for t, rows in tables.items():
        lines += _task_lines(t, rows, used[t], t in thresholds)
    if len(tables) > 1:
        agg = aggregate_final(tables)
        lines += [
            "## All tasks",
            "",
            "Final return, min-max normalised per task; IQM [95% CI].",
            "",
        ]
        lines += ["| method | normalised final return |", "|---|---:|"]
        lines += [f"| {lb} | {v[0]:.2f} [{v[1]:.2f}, {v[2]:.2f}] |" for lb, v in agg.items()]
        lines.append("")
    unfinished = [r for r in c.runs if r.status != "finished"]
    if unfinished:
        lines += ["## Runs not finished", "", "| run | status | steps |", "|---|---|---:|"]
        lines += [
            f"| {r.path.relative_to(c.root) if r.path.is_relative_to(c.root) else r.path} | "
            f"{r.status} | {r.steps:,.0f} / {r.total_steps:,} |"
            for r in unfinished
        ]
        lines.append("")
    return "\n".join(lines)


def write_report(
    root: str | Path,
    out: str | Path | None = None,
    thresholds: Mapping[str, float] | None = None,
    include: tuple[str | Path, ...] = (),
    budget: float | None = None,
    scratch: str | None = None,
    methods: tuple[str, ...] = (),
    window: int = 1,
) -> Path:
    """Writes ``OUT/report.md`` (default ``ROOT/report/``), ``summary.json``, the curves
    and the interval plots: ``collect``, ``compute``, then render.

    Args:
        root: The grid (its ``experiment.json`` orders the methods and names scratch).
        out: Output directory.
        thresholds: ``{task: return}`` for the time to threshold.
        include: More directories whose runs join the report (after the grid's methods).
        budget: Cut every curve at this many env steps.
        scratch: The from-scratch label (default: the grid's).
        methods: Report only these labels (default: every label found).
        window: Smooth the plotted curves over this many updates (the statistics never).

    Raises:
        ConfigError: no run below ``root``, a run found twice, a bad budget or window.
    """
    from turret.analysis.plots import plot_intervals, plot_task_curves
    from turret.errors import ConfigError

    if budget is not None and budget <= 0:
        raise ConfigError(f"--budget must be a positive number of steps, got {budget}")
    if window < 1:
        raise ConfigError(f"--smooth must be at least 1 update (1: none), got {window}")
    c = collect(root, include, scratch, methods)
    thresholds = dict(thresholds or {})
    tables, used = compute(c, thresholds, budget)
    out = Path(out) if out is not None else c.root / "report"
    out.mkdir(parents=True, exist_ok=True)
    groups = {
        t: {lb: [r.path for r in rs if r.label == lb] for lb in dict.fromkeys(r.label for r in rs)}
        for t, rs in c.by_task.items()
    }
    name = c.manifest.get("experiment", c.root.name)
    curves_png = plot_task_curves(
        groups, out / "curves.png", until_step=budget, window=window, title=name
    )
    intervals_png = plot_intervals(
        {
            t: {row["label"]: {"AUC": row["auc"], "final return": row["final"]} for row in rows}
            for t, rows in tables.items()
        },
        out / "intervals.png",
    )
    atomic_write_json(out / "summary.json", summary(tables, used))
    text = render(
        c, tables, used, thresholds, budget, (curves_png.name, intervals_png.name), methods, window
    )
    report = out / "report.md"
    report.write_text(text)
    return report
