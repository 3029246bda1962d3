"""``turret report``: rliable's statistics on hand-checkable runs, and run states."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rliable import library as rly
from rliable import metrics as rly_metrics

from turret.analysis.report import (
    REPS,
    discover,
    iqm_ci,
    task_table,
    time_to_threshold,
    write_report,
)
from turret.errors import ConfigError
from turret.persist.run_dir import RunLock


def _fake_run(root: Path, task: str, label: str, seed: int, returns, total=None, per_update=100):
    """A run directory with ``returns`` logged at steps 100, 200, ... (no training)."""
    path = root / task / f"{label}__s{seed}"
    path.mkdir(parents=True)
    steps = per_update * np.arange(1, len(returns) + 1)
    total = total if total is not None else int(steps[-1])
    lines = ["global_step,update,charts/episodic_return"]
    lines += [f"{s},{i + 1},{r}" for i, (s, r) in enumerate(zip(steps, returns, strict=True))]
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")
    run = {
        "env": task,
        "seed": seed,
        "total_timesteps": total,
        "ppo": {"steps_per_update": per_update},
    }
    (path / "config.json").write_text(json.dumps({"run": run, "method": label}))
    (path / "model.json").write_text(json.dumps({"global_step": int(steps[-1])}))
    return path


def test_iqm_by_hand_and_as_rliable_computes_it():
    scores = np.array([1.0, 2, 3, 4, 5, 6, 7, 100])
    point, lo, hi = iqm_ci(scores)
    assert point == pytest.approx((3 + 4 + 5 + 6) / 4)  # the middle half; 100 is ignored
    fixed = np.random.default_rng(3).normal(size=(10, 1))
    np.random.seed(0)  # rliable's bootstrap draws from numpy's global RNG
    _, interval = rly.get_interval_estimates(
        {"m": fixed}, lambda x: np.array([rly_metrics.aggregate_iqm(x)]), reps=REPS
    )
    got = iqm_ci(fixed[:, 0], seed=0)
    assert iqm_ci(fixed[:, 0], seed=0) == got  # reproducible
    assert got[0] == pytest.approx(rly_metrics.aggregate_iqm(fixed))
    assert got[1:] == pytest.approx((interval["m"][0, 0], interval["m"][1, 0]))
    assert lo <= point <= hi
    assert iqm_ci(np.array([7.0])) == (7.0, 7.0, 7.0)


def test_time_to_threshold_uses_the_moving_average():
    steps = np.array([100.0, 200, 300, 400, 500, 600])
    values = np.array([0.0, 0, 10, 0, 10, 10])  # a lone 10 at 300 is not yet "reached"
    assert time_to_threshold(steps, values, 6.0, window=3) == 500.0  # mean(10, 0, 10)
    assert time_to_threshold(steps, values, 50.0, window=3) == float("inf")


def test_task_table_by_hand(tmp_path):
    for seed, level in enumerate([0.0, 10.0, 20.0, 100.0], start=1):
        _fake_run(tmp_path, "Centipede-8", "transfer", seed, [level] * 10)
    for seed in (1, 2):
        _fake_run(tmp_path, "Centipede-8", "scratch", seed, np.linspace(0, 9, 10))
    rows, threshold = task_table(discover(tmp_path), "scratch", None)
    table = {r["label"]: r for r in rows}
    # constant curves: jumpstart = AUC = final = the level; IQM of 0, 10, 20, 100 = 15
    for metric in ("jumpstart", "auc", "final"):
        assert table["transfer"][metric][0] == pytest.approx(15.0)
    # scratch 0..9: AUC = 4.5, final = last 10% of the span (steps >= 910): 9
    assert table["scratch"]["auc"][0] == pytest.approx(4.5)
    assert threshold == pytest.approx(9.0)
    assert table["transfer"]["transfer_ratio"] == pytest.approx((15.0 - 4.5) / 4.5)
    assert table["transfer"]["reached"] == 3  # the seeds at 10, 20 and 100 reach 9, not 0
    assert "transfer_ratio" not in table["scratch"]


def test_the_report_marks_runs_still_training_and_unfinished(tmp_path):
    done = _fake_run(tmp_path, "Hopper", "ppo", 1, [1.0, 2.0, 3.0])
    going = _fake_run(tmp_path, "Hopper", "ppo", 2, [1.0, 2.0], total=300)
    stopped = _fake_run(tmp_path, "Hopper", "ppo", 3, [1.0], total=300)
    lock = RunLock(going).acquire()
    try:
        states = {r.path: r.status for r in discover(tmp_path)}
        assert states == {done: "finished", going: "running", stopped: "stopped"}
        text = write_report(tmp_path).read_text()
    finally:
        lock.release()
    assert "| ppo | 3 (1), 1 running |" in text
    assert "| Hopper/ppo__s2 | running | 200 / 300 |" in text
    assert "| Hopper/ppo__s3 | stopped | 100 / 300 |" in text
    assert (tmp_path / "report" / "curves.png").stat().st_size > 0
    assert {r.status for r in discover(tmp_path)} == {"finished", "stopped"}  # lock released


def test_several_tasks_get_a_normalised_aggregate(tmp_path):
    for task, scale in (("A", 1.0), ("B", 1000.0)):
        for seed in (1, 2):
            _fake_run(tmp_path, task, "good", seed, [scale] * 3)
            _fake_run(tmp_path, task, "bad", seed, [0.0] * 3)
    text = write_report(tmp_path).read_text()
    # min-max per task: good = 1, bad = 0 on both, whatever the tasks' scales
    assert "| good | 1.00 [1.00, 1.00] |" in text and "| bad | 0.00 [0.00, 0.00] |" in text


def test_lock_holder_names_a_live_holder_only(tmp_path):
    assert RunLock.holder(tmp_path) is None
    lock = RunLock(tmp_path).acquire()
    assert RunLock.holder(tmp_path)["pid"] > 0
    lock.release()
    (tmp_path / ".lock").write_text('{"pid": 1}')  # left by a killed process: stale
    assert RunLock.holder(tmp_path) is None


def test_included_runs_at_a_common_budget(tmp_path):
    """A stage's short runs against another grid's longer reference, cut at the stage's
    budget: the reference's statistics are those of its first 500 steps."""
    stage, reference = tmp_path / "stage", tmp_path / "reference"
    for seed in (1, 2):
        _fake_run(stage, "C", "init", seed, [50.0] * 5)  # 500 steps
        _fake_run(reference, "C", "scratch", seed, np.arange(10.0))  # 1000 steps: 0..9
    text = write_report(stage, include=(reference,), budget=500, scratch="scratch").read_text()
    # scratch cut at 500 steps: 0..4, AUC 2, final 4 (the last 10%: step 500); threshold 4
    assert "| scratch | 2 (2) | 500 | 0.0 [0.0, 0.0] | 2.0 [2.0, 2.0] | 4.0 [4.0, 4.0] |" in text
    assert "| init | 2 (2) | 500 | 50.0 [50.0, 50.0] | 50.0 [50.0, 50.0] |" in text
    assert "+24.00 |" in text  # (50 - 2) / 2
    assert f"--include {reference} --budget 500 --scratch scratch" in text
    full = write_report(stage, include=(reference,), scratch="scratch").read_text()
    assert "| scratch | 2 (2) | 1,000 | 0.0 [0.0, 0.0] | 4.5 [4.5, 4.5] | 9.0 [9.0, 9.0] |" in full
    assert write_report(stage, include=(stage,)).read_text().count("| init | 2 (2) |") == 1
    _fake_run(reference, "C", "init", 1, [0.0] * 5)  # the same label and seed elsewhere
    with pytest.raises(ConfigError, match="C init seed 1 is both"):
        write_report(stage, include=(reference,))
    with pytest.raises(ConfigError, match="no run has that label"):
        write_report(stage, scratch="nope")
    with pytest.raises(ConfigError, match="positive number of steps"):
        write_report(stage, budget=0)


def _with_start(path: Path, mean: float) -> Path:
    (path / "jumpstart.json").write_text(json.dumps({"mean": mean, "episodes": 8}))
    return path


def test_the_results_table_of_a_two_task_grid_by_hand(tmp_path):
    """Constant curves: each run's jumpstart, AUC and final return are its level, and the
    IQM of two seeds is their mean (rliable's IQM of 2 values trims nothing)."""
    levels = {("A", "turret"): (10.0, 30.0), ("A", "mlp"): (2.0, 4.0), ("B", "turret"): (5.0, 7.0)}
    for (task, label), seeds in levels.items():
        for seed, level in enumerate(seeds, start=1):
            _fake_run(tmp_path, task, label, seed, [level] * 4)
    text = write_report(tmp_path).read_text()
    table = text[text.index("## Results table") : text.index("## A")]
    assert "| method | A | B |" in table
    assert "| turret | 20.0 [10.0, 30.0] | 6.0 [5.0, 7.0] |" in table  # AUC
    assert "| mlp | 3.0 [2.0, 4.0] | - |" in table  # no mlp run on B
    assert table.count("| turret |") == 3  # jumpstart, AUC, final
    data = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert data["A"]["methods"]["turret"]["auc"] == [20.0, 10.0, 30.0]
    assert data["A"]["methods"]["mlp"]["final_runs"] == [2.0, 4.0]
    assert data["B"]["threshold"] is None  # no scratch reference in this grid


def test_a_threshold_below_a_runs_start_is_flagged(tmp_path):
    for seed in (1, 2):
        _with_start(_fake_run(tmp_path, "C", "transfer", seed, [500.0] * 5), 400.0 + seed)
        _fake_run(tmp_path, "C", "scratch", seed, np.linspace(0, 100, 5))
    text = write_report(tmp_path, scratch="scratch").read_text()
    # scratch's final (100) is below the transfer's measured starts (401, 402)
    assert "| transfer | 2 (2) | 500 | 401.5 [401.0, 402.0] |" in text
    assert "0k (2/2), 2 at start |" in text
    assert "**Threshold below the start** of transfer (2/2) runs" in text
    assert "`--threshold C=RETURN`" in text
    above = write_report(tmp_path, scratch="scratch", thresholds={"C": 450.0}).read_text()
    assert "Threshold below the start" not in above and "Threshold: 450.0 (given)" in above
    rows, _ = task_table(discover(tmp_path), "scratch", 450.0)
    assert {r["label"]: r["at_start"] for r in rows} == {"transfer": 0, "scratch": 0}


def test_report_methods_selects_labels_and_names_unknown_ones(tmp_path):
    for label in ("a", "b", "c"):
        _fake_run(tmp_path, "T", label, 1, [1.0, 2.0])
    text = write_report(tmp_path, methods=("a", "c")).read_text()
    assert "| a | 1 (1) |" in text and "| c | 1 (1) |" in text and "| b |" not in text
    assert "--methods a --methods c" in text
    with pytest.raises(ConfigError, match=r"--methods \['z'\]: no run has that label"):
        write_report(tmp_path, methods=("a", "z"))


def _with_omega(path: Path, omega_rows: list[list[float]], names=("A", "B")) -> None:
    """Adds ``transfer/omega_*`` columns (and their entropy) to a fake run's metrics."""
    lines = (path / "metrics.csv").read_text().splitlines()
    keys = [f"transfer/omega_{i}_{n}" for i, n in enumerate(names)]
    lines[0] += "," + ",".join([*keys, "transfer/omega_entropy"])
    for i, w in enumerate(omega_rows, start=1):
        h = -sum(x * np.log(x) for x in w) if np.isfinite(w).all() else float("nan")
        lines[i] += "," + ",".join(str(x) for x in [*w, h])
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_the_report_puts_omega_of_the_first_half_beside_the_returns(tmp_path):
    nan = float("nan")
    # 4 updates of 100 steps, budget 400: the first half is updates 1-2
    one = _fake_run(tmp_path, "T", "multi", 1, [1.0, 2.0, 3.0, 4.0])
    _with_omega(one, [[0.9, 0.1], [0.7, 0.3], [0.5, 0.5], [nan, nan]])
    two = _fake_run(tmp_path, "T", "multi", 2, [1.0, 2.0, 3.0, 4.0])
    _with_omega(two, [[0.8, 0.2], [nan, nan], [nan, nan], [nan, nan]])  # weighed once
    _fake_run(tmp_path, "T", "scratch", 1, [1.0, 1.0, 1.0, 1.0])
    rows, _ = task_table(discover(tmp_path), "scratch", None)
    multi = next(r for r in rows if r["label"] == "multi")
    assert multi["omega"] == pytest.approx([(0.8 + 0.8) / 2, (0.2 + 0.2) / 2])
    h = lambda *w: -sum(x * np.log(x) for x in w)  # noqa: E731
    expected = ((h(0.9, 0.1) + h(0.7, 0.3)) / 2 + h(0.8, 0.2)) / 2
    assert multi["omega_entropy"] == pytest.approx(expected)
    assert "omega" not in next(r for r in rows if r["label"] == "scratch")
    text = write_report(tmp_path, scratch="scratch").read_text()
    assert f"| 0.80 / 0.20 (H {expected:.2f} of 0.69) |" in text
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["T"]["methods"]["multi"]["omega_first_half"] == pytest.approx([0.8, 0.2])
