"""One training per run directory: ``RunLock`` refuses a second one and outlives no process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from turret.algos.ppo import train
from turret.errors import ConfigError
from turret.persist.config import PPOConfig, RunConfig
from turret.persist.run_dir import RunLock


def _cfg(run_dir, **kw) -> RunConfig:
    args = dict(env="Hopper", method="ppo", total_timesteps=2 * 128, num_envs=2, seed=1)
    ppo = PPOConfig(steps_per_update=128, num_minibatches=2)
    return RunConfig(run_dir=run_dir, ppo=ppo, **{**args, **kw})


class _KilledError(Exception):
    pass


def test_a_second_training_in_a_locked_run_is_refused_and_nothing_changes(tmp_path):
    run = tmp_path / "run"

    def die(row):
        if row["update"] == 2:
            raise _KilledError

    with pytest.raises(_KilledError):
        train(_cfg(run, total_timesteps=4 * 128, checkpoint_every=1), callback=die)
    assert not (run / ".lock").exists()  # released on the way out, even by an exception
    before = (run / "metrics.csv").read_bytes()
    held = RunLock(run).acquire()  # as if another process were training here
    resume = _cfg(run, total_timesteps=4 * 128, checkpoint_every=1, resume=True)
    try:
        with pytest.raises(ConfigError, match=f"in use by another training.*{os.getpid()}"):
            train(resume)
        assert (run / "metrics.csv").read_bytes() == before
    finally:
        held.release()
    train(resume)  # free again: it continues
    assert len((run / "metrics.csv").read_text().splitlines()) == 1 + 4
    assert not (run / ".lock").exists()  # a clean finish leaves no lock


def test_the_lock_of_a_killed_process_is_stale(tmp_path):
    holder = (
        "import sys, time; from turret.persist.run_dir import RunLock; "
        "lock = RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", holder, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "held"
        info = json.loads((tmp_path / ".lock").read_text())
        assert info["pid"] == proc.pid
        with pytest.raises(ConfigError, match=f'"pid": {proc.pid}'):
            RunLock(tmp_path).acquire()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert (tmp_path / ".lock").exists()  # left behind by the killed process ...
    deadline = time.monotonic() + 10
    lock = None
    while lock is None and time.monotonic() < deadline:
        try:
            lock = RunLock(tmp_path).acquire()  # ... and taken over
        except ConfigError:
            time.sleep(0.05)
    assert lock is not None
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    lock.release()
    assert not (tmp_path / ".lock").exists()


def test_a_grid_worker_waits_for_a_run_whose_holder_is_finishing(tmp_path):
    import threading
    import time

    from turret.experiments.runner import wait_for_lock
    from turret.persist.run_dir import RunLock

    assert wait_for_lock(tmp_path, timeout=0.0)  # nobody holds it
    lock = RunLock(tmp_path).acquire()
    start = time.monotonic()
    assert not wait_for_lock(tmp_path, timeout=0.3, poll=0.05)  # still held: gives up
    assert time.monotonic() - start >= 0.3
    threading.Timer(0.4, lock.release).start()  # the holder finishes its checkpoint
    assert wait_for_lock(tmp_path, timeout=10.0, poll=0.05)
    assert RunLock.holder(tmp_path) is None
