"""Runs a planned grid (``turret.experiments.spec.plan``) on local cores or a Ray cluster.

Every run is one ``turret.algos.ppo.train`` call in its own process, in its own run
directory, so the grid inherits what a single run guarantees: atomic checkpoints, exact
resume, one training per directory (``RunLock``). The grid adds only bookkeeping:

* before anything starts, each planned run is classified from its directory: ``new``,
  ``partial`` (resumed from its last checkpoint) or ``finished`` (skipped); a directory
  whose saved config differs from the plan stops the grid with the differences listed;
* the local backend is a pool of spawned worker processes (one per core by default, one
  run per process); the Ray backend submits the same ``execute`` function as Ray tasks of
  one CPU each, retried if their worker dies (the retry resumes from the checkpoint);
* progress is read from the run directories (the last ``metrics.csv`` row of each), so
  one view covers the whole grid whichever process or node trains a run.

A grid killed at any point continues where it stopped when the same command is rerun.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Literal

from turret.errors import CheckpointError, ConfigError
from turret.experiments.controls import make_controls
from turret.experiments.spec import ExperimentSpec, PlannedRun
from turret.persist.checkpoint import atomic_write_json
from turret.persist.provenance import code_version
from turret.persist.run_dir import RunLock

log = logging.getLogger(__name__)

State = Literal["new", "partial", "finished"]


@dataclasses.dataclass(frozen=True)
class GridProgress:
    """What the progress view shows, read from the run directories."""

    steps: int
    total_steps: int
    finished: int
    running: int
    failed: int
    runs: int


def run_state(run: PlannedRun) -> State:
    """Where ``run``'s directory stands.

    Raises:
        ConfigError: the directory holds a run with a different config.
        CheckpointError: its ``config.json`` or ``model.json`` is not valid JSON.
    """
    from turret.algos.run_setup import check_same_run

    path = Path(run.run.resolved_run_dir)
    if not (path / "config.json").is_file():
        return "new"
    check_same_run(
        run.run, run.model,
        f"{path} holds a run whose config differs from the experiment's",
        "Choose another --out, or move that run away.",
    )  # fmt: skip
    model_json = path / "model.json"
    if model_json.is_file():
        done = _read_json(model_json).get("update", 0)
        if done >= run.run.num_updates:
            return "finished"
    return "partial"


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON ({e}); move that run away") from e


def steps_done(run: PlannedRun) -> int:
    """Env steps in the run directory's ``metrics.csv`` (its last row), 0 if none."""
    path = Path(run.run.resolved_run_dir) / "metrics.csv"
    try:
        with path.open("rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            last = f.read().decode(errors="replace").strip().splitlines()[-1]
        return int(float(last.split(",", 1)[0]))
    except (OSError, IndexError, ValueError):
        return 0


#: How long a worker waits for a run directory that another live process still holds: a
#: grid restarted right after a stop finds the stopped worker still writing its checkpoint.
LOCK_WAIT_S = 120.0


def wait_for_lock(run_dir: str | Path, timeout: float = LOCK_WAIT_S, poll: float = 1.0) -> bool:
    """Waits until no live process holds ``run_dir``'s lock; True if free within ``timeout``
    (training then takes the lock; still held, it fails with the holder's name)."""
    deadline = time.monotonic() + timeout
    holder = RunLock.holder(run_dir)
    if holder is not None:
        log.info("%s is held by %s; waiting up to %.0f s", run_dir, holder, timeout)
    while holder is not None and time.monotonic() < deadline:
        time.sleep(poll)
        holder = RunLock.holder(run_dir)
    return holder is None


def execute(run: PlannedRun) -> dict[str, Any]:
    """Trains one planned run to its end (resuming or skipping as its directory says).

    The worker function of both backends: a module-level function of picklable data.
    Returns ``{"key", "status": finished|skipped|stopped, "final_return"}``.
    """
    from turret.algos.ppo import train

    wait_for_lock(run.run.resolved_run_dir)  # its state is read once its holder is done
    state = run_state(run)
    if state == "finished":
        return {"key": run.key, "status": "skipped"}
    path = Path(run.run.resolved_run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The worker's log goes beside the run directory (the parent owns the terminal; train
    # wants a fresh run directory empty).
    handler = logging.FileHandler(path.parent / f"log_{path.name}.txt")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        result = train(dataclasses.replace(run.run, resume=state == "partial"), run.model)
    finally:
        root.removeHandler(handler)
        handler.close()
    rows = [r["charts/episodic_return"] for r in result.metrics]
    return {
        "key": run.key,
        "status": "stopped" if result.stopped_by else "finished",
        "final_return": next((r for r in reversed(rows) if r == r), None),
    }


def write_manifest(spec: ExperimentSpec, scale: str, out: Path, runs: Sequence[PlannedRun]) -> Path:
    """``OUT/experiment.json``: the spec (verbatim), scale and code version of the grid;
    ``turret report`` reads it for labels, order and the from-scratch reference. Its
    ``runs`` keeps the keys an earlier call listed (extra seeds), then adds ``runs``'."""
    path = Path(out) / "experiment.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        earlier = json.loads(path.read_text()).get("runs", []) if path.is_file() else []
    except (OSError, ValueError, AttributeError):
        earlier = []  # a damaged manifest is rewritten whole
    keys = list(dict.fromkeys([*earlier, *(r.key for r in runs)]))
    atomic_write_json(
        path,
        {
            "experiment": spec.name,
            "about": spec.about,
            "scale": scale,
            "scratch": spec.scratch,
            "tasks": {t: list(s) for t, s in spec.tasks.items()},
            "methods": list(spec.methods),
            "runs": keys,
            "spec_file": spec.path.name,
            "spec": spec.path.read_text(),
            "code_version": code_version(),
        },
    )
    return path


def run_grid(
    runs: Sequence[PlannedRun],
    backend: Literal["local", "ray"] = "local",
    workers: int | None = None,
    ray_address: str | None = None,
    on_progress: Callable[[GridProgress], None] | None = None,
    poll_s: float = 2.0,
) -> list[dict[str, Any]]:
    """Trains every run that is not finished; returns one result dict per run.

    A run that fails (bad source, non-finite loss, ...) is reported with
    ``status="failed"`` and its ``error``; the others go on. A run stopped by a signal of
    its own (``status="stopped"``, its checkpoint written) starts nothing in its place: the
    runs in progress finish and the rest are reported ``"not started"``.

    Args:
        runs: The plan.
        backend: ``local`` (a process pool) or ``ray``.
        workers: Runs at a time (local: default one per core; ray without an address: the
            CPUs of the local Ray instance).
        ray_address: A running Ray cluster's address (``ray start --head`` prints it);
            ``None`` starts a local instance.
        on_progress: Called every ``poll_s`` seconds with the grid's progress.

    Raises:
        ConfigError: a run directory holds a different config (nothing has started).
        CheckpointError: a control's ``like`` policy is missing or not structured.
    """
    states = {r.key: run_state(r) for r in runs}  # every mismatch before any run starts
    results = [{"key": r.key, "status": "skipped"} for r in runs if states[r.key] == "finished"]
    queue = [r for r in runs if states[r.key] != "finished"]
    made = make_controls(c for r in queue for c in r.controls)  # the noise sources they read
    if made:
        log.info("made %d control(s): %s", len(made), ", ".join(map(str, made)))
    # A Ray cluster schedules every run at once; elsewhere at most ``workers`` are in
    # flight, so that a stopped run can keep the queued ones from starting.
    unbounded = backend == "ray" and ray_address is not None and workers is None
    workers = workers or os.cpu_count() or 1
    limit = len(queue) if unbounded else workers
    submit, poll, shutdown = (_ray_backend if backend == "ray" else _local_backend)(
        workers, ray_address
    )
    handles: dict[Any, PlannedRun] = {}
    done_keys = {r["key"] for r in results}
    failed = stopped = 0

    def fill() -> None:
        while queue and len(handles) < limit and not stopped:
            run = queue.pop(0)
            handles[submit(run)] = run

    def report() -> None:
        if on_progress is not None:
            steps = sum(
                r.total_steps if r.key in done_keys else min(steps_done(r), r.total_steps)
                for r in runs
            )
            on_progress(
                GridProgress(
                    steps, sum(r.total_steps for r in runs), len(done_keys) - failed - stopped,
                    len(handles), failed, len(runs),
                )
            )  # fmt: skip

    try:
        fill()
        report()
        while handles:
            for handle, outcome in poll(list(handles), poll_s):
                run = handles.pop(handle)
                if isinstance(outcome, BaseException):
                    failed += 1
                    outcome = {"key": run.key, "status": "failed", "error": _message(outcome)}
                    log.error("%s failed: %s", run.key, outcome["error"])
                elif outcome["status"] == "stopped":
                    # A run stopped on its own (its worker got SIGTERM or SIGINT) was
                    # stopped on purpose, e.g. to free its core: its place is not refilled.
                    stopped += 1
                    log.warning(
                        "%s was stopped: no further run of the grid starts; the runs in "
                        "progress go on to their end",
                        run.key,
                    )
                results.append(outcome)
                done_keys.add(run.key)
            fill()
            report()
    finally:
        shutdown()
    results += [{"key": r.key, "status": "not started"} for r in queue]
    order = {r.key: i for i, r in enumerate(runs)}
    return sorted(results, key=lambda r: order[r["key"]])


def _message(e: BaseException) -> str:
    cause = getattr(e, "cause", None)  # a Ray task's exception wraps the worker's
    return f"{type(cause or e).__name__}: {cause or e}".strip()


def _local_backend(workers: int, _address: str | None):
    # spawn, one run per process: each training gets a fresh interpreter (torch thread
    # settings, signal handlers and memory do not leak from one run into the next).
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1
    )

    def poll(futures: list, timeout: float):
        finished, _ = wait(futures, timeout=timeout, return_when=FIRST_COMPLETED)
        return [(f, f.exception() or f.result()) for f in finished]

    def shutdown() -> None:
        pool.shutdown(wait=True, cancel_futures=True)

    return (lambda run: pool.submit(execute, run)), poll, shutdown


def _ray_backend(workers: int, address: str | None):
    try:
        import ray
    except ImportError as e:
        raise ConfigError(
            "--backend ray needs Ray: pip install 'turret[experiments]' (or pip install ray)"
        ) from e
    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
    # max_retries: a task whose worker process dies (OOM, a killed node) runs again, and
    # execute() resumes it from its last checkpoint. Exceptions raised by train() are
    # results, not crashes: they are not retried.
    task = ray.remote(num_cpus=1, max_retries=3)(execute)

    def poll(refs: list, timeout: float):
        ready, _ = ray.wait(refs, num_returns=1, timeout=timeout)
        out = []
        for ref in ready:
            try:
                out.append((ref, ray.get(ref)))
            except Exception as e:
                out.append((ref, e))
        return out

    def shutdown() -> None:
        if started:
            ray.shutdown()

    return (lambda run: task.remote(run)), poll, shutdown
