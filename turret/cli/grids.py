"""``turret experiment`` and ``turret report``: grids of runs and their statistics."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from turret.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """``turret experiment NAME --scale smoke|local|paper [--backend local|ray]``."""

    name: tyro.conf.Positional[str]
    """A shipped experiment (turret/experiments/specs/NAME.toml, docs/experiments.md) or the
    path of a spec .toml."""
    scale: Literal["smoke", "local", "paper"] = "smoke"
    """smoke: minutes (CI-sized); local: fits this machine (hours to days); paper: the
    paper's protocol (5 seeds x 10M steps; a cluster)."""
    backend: Literal["local", "ray"] = "local"
    """local: a pool of worker processes on this machine; ray: Ray tasks (a local Ray
    instance, or the cluster at --ray-address)."""
    ray_address: str | None = None
    """Address of a running Ray cluster (`ray start --head` prints it; "auto" finds a local
    one). Default: start a Ray instance on this machine."""
    out: Path | None = None
    """Grid directory (default: runs/experiments/NAME/SCALE). Runs already there are
    resumed or skipped."""
    workers: int | None = None
    """Runs trained at a time (default: one per CPU core; with --ray-address: as many as
    the cluster schedules)."""
    device: Literal["cpu", "cuda", "auto"] | None = None
    """Where every run's networks train (see `turret train --help`); default: the spec's
    (cpu)."""
    tasks: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Run only this target robot of the spec (repeat the flag for several; default: all)."""
    methods: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Run only this method label of the spec (repeat the flag for several; default: all):
    a part of a grid now, the rest later into the same --out."""
    seeds: Annotated[tuple[int, ...], tyro.conf.UseAppendAction] = ()
    """Run only this seed (repeat the flag for several; default: the scale's). A seed the
    scale does not list adds runs with that seed, configured as its others."""
    dry_run: bool = False
    """List the planned runs and their state (new, partial, finished) without training."""


def select(
    runs: list, methods: tuple[str, ...], seeds: tuple[int, ...], tasks: tuple[str, ...] = ()
) -> list:
    """The planned runs of the given method labels, seeds and target robots (all where a
    tuple is empty).

    Raises:
        ConfigError: a label, seed or robot the plan does not have (the message lists
            them); ``experiment_command`` plans the asked seeds first, so there only labels
            and robots can be unknown.
    """
    for flag, asked, known in (
        ("--methods", methods, list(dict.fromkeys(r.label for r in runs))),
        ("--seeds", seeds, sorted({r.seed for r in runs})),
        ("--tasks", tasks, list(dict.fromkeys(r.task for r in runs))),
    ):
        unknown = [a for a in asked if a not in known]
        if unknown:
            raise ConfigError(
                f"{flag}: {unknown} not in this experiment at this scale; it has "
                f"{', '.join(map(str, known))}"
            )
    return [
        r
        for r in runs
        if (not methods or r.label in methods)
        and (not seeds or r.seed in seeds)
        and (not tasks or r.task in tasks)
    ]


def experiment_options(argv: list[str] | None = None) -> type:
    """The options of ``turret experiment``; ``NAME``'s help lists the shipped specs."""
    from turret.cli.options import Flag, field_help, options
    from turret.experiments.spec import list_specs

    shipped = field_help(ExperimentConfig)["name"] + " Shipped: " + ", ".join(list_specs()) + "."
    return options(ExperimentConfig, {"name": Flag(help=shipped)})


def experiment_command(cfg: ExperimentConfig) -> None:
    """Run one of the paper's experiment families as a grid of resumable runs."""
    from tqdm import tqdm

    from turret.experiments.runner import run_grid, run_state, write_manifest
    from turret.experiments.spec import load_spec, plan, seeds_beyond_scale

    spec = load_spec(cfg.name)
    out = cfg.out or Path("runs/experiments") / spec.name / cfg.scale
    planned = plan(spec, cfg.scale, out, cfg.device, extra_seeds=cfg.seeds)
    runs = select(planned, cfg.methods, cfg.seeds, cfg.tasks)
    extra = seeds_beyond_scale(spec, cfg.scale, cfg.seeds)
    if extra:
        print(f"seeds {', '.join(map(str, extra))}: beyond the scale's, added at its budget")
    if cfg.device is not None:
        from turret.algos.run_setup import resolve_device

        resolve_device(cfg.device)  # no GPU for --device cuda: say so before any run
    states = {r.key: run_state(r) for r in runs}
    counts = {s: sum(v == s for v in states.values()) for s in ("new", "partial", "finished")}
    steps = sum(r.total_steps for r in runs)
    print(
        f"{spec.name} ({cfg.scale}): {len(runs)} runs, {steps:,} env steps in all; "
        f"{counts['finished']} finished, {counts['partial']} to resume, {counts['new']} new; {out}"
    )
    if cfg.dry_run:
        for r in runs:
            print(f"  {states[r.key]:<8} {r.key}  ({r.run.method}, {r.total_steps:,} steps)")
        to_make = {c.path: c for r in runs if states[r.key] != "finished" for c in r.controls}
        for c in to_make.values():
            if not (Path(c.path) / "model.json").is_file():
                print(f"  control  {c.path}  (to make: an untrained copy of {c.like})")
        return
    # The whole grid, also when a part runs; an extra seed only with the runs asked of it.
    asked = {r.key for r in runs}
    listed = [r for r in planned if r.seed not in extra or r.key in asked]
    write_manifest(spec, cfg.scale, out, listed)
    bar = None

    def progress(g) -> None:
        nonlocal bar
        if bar is None:  # starts at the steps already trained, so its rate is this call's
            bar = tqdm(
                total=steps, initial=g.steps, unit="step", desc=spec.name, dynamic_ncols=True
            )
        bar.n = g.steps
        bar.set_postfix(
            done=f"{g.finished}/{g.runs}", running=g.running, failed=g.failed, refresh=False
        )
        bar.refresh()

    try:
        results = run_grid(runs, cfg.backend, cfg.workers, cfg.ray_address, progress)
    except KeyboardInterrupt:
        print("\nstopped; every run keeps its last checkpoint: rerun the same command to continue")
        sys.exit(130)
    finally:
        if bar is not None:
            bar.close()
    failed = [r for r in results if r["status"] == "failed"]
    stopped = [r for r in results if r["status"] == "stopped"]
    waiting = [r for r in results if r["status"] == "not started"]
    for r in failed:
        print(f"failed: {r['key']}: {r['error']}", file=sys.stderr)
    for r in stopped:
        print(f"stopped: {r['key']} (its checkpoint is kept)", file=sys.stderr)
    if waiting:
        print(f"not started after the stop: {len(waiting)} runs", file=sys.stderr)
    unfinished = len(failed) + len(stopped) + len(waiting)
    print(
        f"{len(results) - unfinished}/{len(runs)} runs finished; report: turret report --run {out}"
    )
    if unfinished:
        print("rerun the same command to retry or continue the others", file=sys.stderr)
        sys.exit(1)


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """``turret report --run DIR``."""

    run: Path
    """A grid directory of `turret experiment` (or any directory holding run directories)."""
    out: Path | None = None
    """Where report.md and its figures go (default: RUN/report)."""
    threshold: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """TASK=RETURN: the return whose time to reach is reported for TASK (default: the
    from-scratch method's mean final return); repeatable."""
    include: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction] = ()
    """Another directory whose runs join the report, e.g. another grid's from-scratch runs
    on the same robot; repeatable."""
    budget: int | None = None
    """Cut every learning curve at this many env steps, so runs trained for different
    budgets are compared at the same one (default: each run's whole curve)."""
    scratch: str | None = None
    """Label of the from-scratch reference for the transfer ratio and the default threshold
    (default: the grid's)."""
    methods: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Report only this method label (repeatable; default: every label found)."""
    smooth: int = 1
    """Plot the curves as moving averages over this many updates (1: none); the statistics
    are never smoothed, and the report's caption says what was."""


def report_command(cfg: ReportConfig) -> None:
    """Markdown report with IQM, bootstrap CIs and figures of a grid's runs."""
    from turret.analysis.report import write_report

    thresholds = {}
    for item in cfg.threshold:
        task, sep, value = item.partition("=")
        try:
            thresholds[task] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ConfigError(f"--threshold wants TASK=RETURN, e.g. Centipede-12=500, got {item!r}")
    path = write_report(
        cfg.run, cfg.out, thresholds, cfg.include, cfg.budget, cfg.scratch, cfg.methods, cfg.smooth
    )
    print(path.read_text())
    print(f"wrote {path}")
