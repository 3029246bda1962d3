"""The run directory: config, metrics, TensorBoard events, checkpoints, and resume.

Layout (the same for every method, so one plotting path serves all)::

    RUN/config.json                  full config + code version
    RUN/metrics.csv                  one row per update (CleanRL metric keys)
    RUN/tb/                          TensorBoard events, the same scalars
    RUN/model.{safetensors,json}     latest policy, for ``turret eval`` / ``load_policy``
    RUN/checkpoints/update_NNNNNN.{safetensors,json}   full training state
    RUN/checkpoints/latest.json      name of the newest complete training checkpoint
    RUN/.lock                        held while a process trains here (``RunLock``)

A training checkpoint is written under a new name and only then named in ``latest.json``
(atomically), after which older ones are deleted; a crash at any point leaves the last
good checkpoint in place. On resume, ``metrics.csv`` rows after the checkpoint are dropped
and TensorBoard events after it are purged, so the finished run's files equal those of an
uninterrupted run.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import socket
import time
from pathlib import Path
from typing import Any

from turret.errors import CheckpointError, ConfigError
from turret.persist.checkpoint import atomic_write_bytes, atomic_write_json, checkpoint_paths

log = logging.getLogger(__name__)


def config_differences(saved: Any, given: Any, prefix: str = "", defaults: Any = None) -> list[str]:
    """Human-readable ``key: saved vs given`` lines for every leaf that differs.

    A key that ``saved`` lacks (a config written before the field existed) counts as its
    value in ``defaults`` (same nesting as ``given``), so old runs stay resumable.
    """
    if isinstance(saved, dict) and isinstance(given, dict):
        defaults = defaults if isinstance(defaults, dict) else {}
        saved = {**{k: v for k, v in defaults.items() if k in given}, **saved}
        lines = []
        for key in sorted(set(saved) | set(given)):
            name = f"{prefix}.{key}" if prefix else key
            if key not in saved or key not in given:
                lines.append(
                    f"{name}: {saved.get(key, '(absent)')!r} (saved) vs {given.get(key, '(absent)')!r} (given)"
                )
            else:
                lines += config_differences(saved[key], given[key], name, defaults.get(key))
        return lines
    return [] if saved == given else [f"{prefix}: {saved!r} (saved) vs {given!r} (given)"]


def check_same_config(
    config_path: Path,
    compare: dict[str, Any],
    defaults: dict[str, Any] | None,
    what: str,
    advice: str,
) -> None:
    """Raises ``ConfigError`` (``what``, the differing keys, ``advice``) unless the saved
    ``config.json``'s ``compare`` part equals ``compare`` (see ``config_differences``).

    Raises:
        CheckpointError: ``config_path`` is not valid JSON.
    """
    try:
        saved = json.loads(Path(config_path).read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{config_path} is not valid JSON ({e})") from e
    diffs = config_differences(saved.get("compare"), compare, defaults=defaults)
    if diffs:
        raise ConfigError(f"{what}:\n  " + "\n  ".join(diffs) + f"\n{advice}")


class RunLock:
    """An exclusive lock on a run directory while one process trains in it.

    Two trainings in one directory (a second shell's ``--resume``, a retried cluster task)
    would both append to ``metrics.csv`` and overwrite each other's checkpoints. The lock
    is ``flock`` on ``RUN/.lock``: the kernel releases it when its process ends, however it
    ends, so a lock file left by a killed process is stale by construction and the next
    ``acquire`` takes it over. The file names its holder (pid, host, start time) for the
    error message; a clean ``release`` deletes it.
    """

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / ".lock"
        self._file = None

    def acquire(self) -> RunLock:
        """Takes the lock; returns self.

        Raises:
            ConfigError: another live process holds it (the message names the holder).
        """
        try:
            import fcntl
        except ImportError:  # not POSIX (Windows): no advisory locks; say so once
            log.warning(
                "cannot lock %s on this platform; run one training per directory", self.path
            )
            return self
        f = open(self.path, "a+")  # noqa: SIM115 (held until release)
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise ConfigError(
                f"{self.path.parent} is in use by another training ({holder}); wait for it to "
                "finish or stop it, or train in another --run-dir"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(
            json.dumps(
                {
                    "pid": os.getpid(),
                    "host": socket.gethostname(),
                    "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                }
            )
        )
        f.flush()
        self._file = f
        return self

    @staticmethod
    def holder(run_dir: str | Path) -> dict[str, Any] | None:
        """Who trains in ``run_dir`` now (``{"pid", "host", "since"}``), or None when no
        live process holds its lock (no lock file, or a stale one)."""
        path = Path(run_dir) / ".lock"
        try:
            import fcntl

            f = open(path)  # noqa: SIM115 (closed below)
        except (ImportError, OSError):
            return None
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            text = f.read().strip()
            try:
                return json.loads(text)
            except json.JSONDecodeError:
                return {"holder": text or "unknown"}
        finally:
            f.close()  # also drops the shared lock taken above, if it was taken
        return None

    def release(self) -> None:
        """Deletes the lock file and releases the lock (idempotent)."""
        if self._file is None:
            return
        self.path.unlink(missing_ok=True)
        self._file.close()  # closing the descriptor drops the flock
        self._file = None


class RunDir:
    """Paths and files of one run directory (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.config_path = self.path / "config.json"
        self.metrics_path = self.path / "metrics.csv"
        self.tb_dir = self.path / "tb"
        self.checkpoint_dir = self.path / "checkpoints"
        self.model_stem = self.path / "model"

    @classmethod
    def prepare(
        cls,
        path: str | Path,
        config: dict[str, Any],
        *,
        resume: bool,
        compare: dict[str, Any],
        defaults: dict[str, Any] | None = None,
    ) -> RunDir:
        """Creates a fresh run directory or checks one to resume; writes nothing on error.

        Args:
            path: The run directory.
            config: The full config to write to ``config.json`` for a fresh run.
            resume: Continue an existing run instead of starting one.
            compare: The result-relevant part of the config; on resume it must equal the
                same part of the saved ``config.json`` (key ``"compare"``).
            defaults: ``compare`` of the default config: what a key missing from an older
                saved config stands for.

        Raises:
            ConfigError: fresh start in a non-empty directory, or resume with a different
                config or in a directory without a run.
        """
        run = cls(path)
        if resume:
            if not run.config_path.is_file():
                raise ConfigError(
                    f"--resume: {run.path} holds no run (no config.json); drop --resume to start one"
                )
            check_same_config(
                run.config_path, compare, defaults,
                f"--resume: the config differs from {run.config_path}",
                "Pass the same options as the original run, or use a new --run-dir.",
            )  # fmt: skip
            return run
        if run.path.exists() and (not run.path.is_dir() or any(run.path.iterdir())):
            raise ConfigError(
                f"run directory {run.path} already exists and is not empty; pass --resume to "
                "continue that run, or choose a new --run-dir"
            )
        run.path.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run.config_path, {**config, "compare": compare})
        return run

    def lock(self) -> RunLock:
        """The acquired ``RunLock`` of this directory (``ConfigError`` if another holds it)."""
        return RunLock(self.path).acquire()

    # ------------------------------------------------------------------ checkpoints

    def remove_temp_files(self) -> None:
        """Deletes half-written files of a killed run (they were never renamed into place)."""
        for leftover in [*self.path.glob(".*.tmp*"), *self.checkpoint_dir.glob(".*.tmp*")]:
            leftover.unlink()

    def latest_checkpoint(self) -> Path | None:
        """Stem of the newest complete training checkpoint, or None if there is none."""
        pointer = self.checkpoint_dir / "latest.json"
        if not pointer.is_file():
            return None
        try:
            name = json.loads(pointer.read_text())["name"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise CheckpointError(f"{pointer} is corrupt ({e}); delete it to start over") from e
        return self.checkpoint_dir / name

    def commit_checkpoint(self, stem: Path, keep: int = 1) -> None:
        """Names ``stem`` in ``latest.json`` and deletes all but the ``keep`` newest."""
        atomic_write_json(self.checkpoint_dir / "latest.json", {"name": stem.name})
        stems = sorted(p.with_suffix("") for p in self.checkpoint_dir.glob("update_*.json"))
        for old in stems[:-keep]:
            if old.name != stem.name:
                for f in checkpoint_paths(old):
                    f.unlink(missing_ok=True)

    def checkpoint_stem(self, update: int) -> Path:
        self.checkpoint_dir.mkdir(exist_ok=True)
        return self.checkpoint_dir / f"update_{update:06d}"

    # ------------------------------------------------------------------ metrics

    def open_metrics(
        self, resume_update: int, resume_step: int, resuming: bool, tensorboard: bool = True
    ) -> MetricsLogger:
        """Metric writers; when resuming, rows and events after the checkpoint are dropped."""
        return MetricsLogger(self, resume_update, resume_step if resuming else None, tensorboard)


def _format(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


class MetricsLogger:
    """Appends one row per update to ``metrics.csv`` and the same scalars to TensorBoard."""

    def __init__(self, run: RunDir, resume_update: int, purge_after: int | None, tensorboard: bool):
        self.path = run.metrics_path
        self.columns: list[str] | None = None
        self._warned: set[str] = set()
        if self.path.exists():
            self._truncate(resume_update)
        self._file = open(self.path, "a", newline="")  # noqa: SIM115 (closed in close())
        self._writer = csv.writer(self._file)
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if purge_after is None else purge_after + 1  # events at steps > checkpoint
            self._tb = SummaryWriter(str(run.tb_dir), purge_step=purge)

    def _truncate(self, resume_update: int) -> None:
        with open(self.path, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            return
        header, body = rows[0], rows[1:]
        col = header.index("update") if "update" in header else None
        keep = [
            r
            for r in body
            if col is not None and len(r) == len(header) and int(r[col]) <= resume_update
        ]
        if resume_update == 0:
            keep = []
        buffer = io.StringIO()
        csv.writer(buffer).writerows([header, *keep] if keep else [])
        atomic_write_bytes(self.path, buffer.getvalue().encode())
        self.columns = header if keep else None

    def log(self, metrics: dict[str, Any]) -> None:
        """Writes one row; the first row fixes the CSV columns."""
        if self.columns is None:
            self.columns = list(metrics)
            self._writer.writerow(self.columns)
        # A run resumed from an older version may log metrics its CSV header lacks: say so
        # once per metric, not on every update.
        extra = set(metrics) - set(self.columns) - self._warned
        if extra:
            log.warning(
                "metrics %s are not in the CSV header and are only sent to TensorBoard",
                sorted(extra),
            )
            self._warned |= extra
        self._writer.writerow([_format(metrics.get(c, "")) for c in self.columns])
        self._file.flush()
        if self._tb is not None:
            step = int(metrics["global_step"])
            for key, value in metrics.items():
                numeric = isinstance(value, (int, float)) and not math.isnan(value)
                if key not in ("global_step", "update") and numeric:
                    self._tb.add_scalar(key, value, step)

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()
