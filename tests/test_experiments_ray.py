"""The Ray backend: the same runs as the local pool, and a killed worker's run resumes."""

from __future__ import annotations

import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
import ray

from tests.test_experiments import _grid_metrics, _spec
from turret.experiments.runner import run_grid
from turret.experiments.spec import load_spec, plan
from turret.persist.run_dir import RunLock


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_the_smoke_scale_on_ray_equals_the_local_pool(tmp_path, local_ray):
    spec = load_spec("size-transfer")
    run_grid(plan(spec, "smoke", tmp_path / "local"), backend="local", workers=2)
    results = run_grid(plan(spec, "smoke", tmp_path / "ray"), backend="ray")
    assert {r["status"] for r in results} == {"finished"} and len(results) == 6
    assert _grid_metrics(tmp_path / "ray") == _grid_metrics(tmp_path / "local")


def test_a_ray_worker_killed_mid_run_resumes_from_its_checkpoint(tmp_path, local_ray):
    spec = load_spec(_spec(tmp_path, steps=30 * 64))
    run_grid(plan(spec, "smoke", tmp_path / "clean"), backend="local", workers=2)
    runs = plan(spec, "smoke", tmp_path / "ray")
    run_dir = runs[0].run.resolved_run_dir
    with ThreadPoolExecutor(1) as pool:
        grid = pool.submit(run_grid, runs, "ray", None, None, None, 0.2)
        killed = None
        deadline = time.monotonic() + 180
        while killed is None and time.monotonic() < deadline and not grid.done():
            metrics = run_dir / "metrics.csv"
            holder = RunLock.holder(run_dir)
            if holder and metrics.is_file() and len(metrics.read_text().splitlines()) >= 3:
                os.kill(holder["pid"], signal.SIGKILL)  # the Ray worker training this run
                killed = holder["pid"]
            time.sleep(0.02)
        results = grid.result(timeout=300)
    assert killed is not None, "the run finished before its worker could be killed"
    assert [r["status"] for r in results] == ["finished", "finished"]
    log = (run_dir.parent / f"log_{run_dir.name}.txt").read_text()
    assert "resumed" in log  # the retried task continued from the checkpoint
    assert _grid_metrics(tmp_path / "ray") == _grid_metrics(tmp_path / "clean")
