"""Learning-curve metrics on curves small enough to check by hand, and the plots."""

from __future__ import annotations

import numpy as np
import pytest

from turret.analysis.metrics import (
    area_under_curve,
    bootstrap_ci,
    final_return,
    jumpstart,
    on_grid,
    read_curve,
    summarize,
    truncate,
)
from turret.analysis.plots import plot_learning_curves, plot_omega

STEPS = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
VALUES = np.array([0.0, 10.0, 10.0, 20.0, 40.0])


def test_area_under_curve_by_hand():
    # trapezoids: 50 + 100 + 150 + 300 = 600 over a span of 40
    assert area_under_curve(STEPS, VALUES) == pytest.approx(15.0)
    assert area_under_curve(STEPS, VALUES, total_steps=20) == pytest.approx(150 / 20)
    assert area_under_curve(np.array([5.0]), np.array([3.0])) == 3.0


def test_jumpstart_and_final_by_hand():
    assert jumpstart(STEPS, VALUES, fraction=0.25) == pytest.approx(5.0)  # steps 0 and 10
    assert jumpstart(STEPS, VALUES, fraction=0.0) == 0.0
    assert final_return(STEPS, VALUES, fraction=0.25) == pytest.approx(30.0)  # steps 30, 40
    assert np.isnan(final_return(np.array([]), np.array([])))


def test_truncate_keeps_the_points_up_to_the_step():
    s, v = truncate(STEPS, VALUES, 25)
    assert s.tolist() == [0.0, 10.0, 20.0] and v.tolist() == [0.0, 10.0, 10.0]
    assert truncate(STEPS, VALUES, 20)[0].tolist() == [0.0, 10.0, 20.0]  # the step itself stays
    assert truncate(STEPS, VALUES, None)[1] is VALUES
    assert len(truncate(STEPS, VALUES, -1)[0]) == 0


def test_bootstrap_ci_contains_mean_and_shrinks_with_agreement():
    lo, hi = bootstrap_ci(np.array([1.0, 2.0, 3.0, 4.0]))
    assert lo <= 2.5 <= hi and lo >= 1.0 and hi <= 4.0
    assert bootstrap_ci(np.array([2.0, 2.0, 2.0])) == (2.0, 2.0)
    wide = np.subtract(*bootstrap_ci(np.array([0.0, 10.0, 20.0]))[::-1])
    narrow = np.subtract(*bootstrap_ci(np.array([9.0, 10.0, 11.0]))[::-1])
    assert narrow < wide


def test_on_grid_interpolates_and_pads_with_nan():
    out = on_grid(
        [(STEPS, VALUES), (np.array([0.0, 20.0]), np.array([0.0, 2.0]))], np.array([5.0, 25.0])
    )
    assert out[0].tolist() == [5.0, 15.0]
    assert out[1, 0] == 0.5 and np.isnan(out[1, 1])


def _write_run(path, returns):
    path.mkdir()
    lines = ["global_step,update,charts/episodic_return"]
    lines += [f"{(i + 1) * 100},{i + 1},{r}" for i, r in enumerate(returns)]
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")
    return path


def test_read_curve_skips_updates_without_episodes_and_summarize(tmp_path):
    a = _write_run(tmp_path / "a", [1.0, "nan", 3.0, 5.0])
    b = _write_run(tmp_path / "b", [3.0, 3.0, 3.0, 3.0])
    steps, values = read_curve(a)
    assert steps.tolist() == [100.0, 300.0, 400.0] and values.tolist() == [1.0, 3.0, 5.0]
    table = summarize([a, b])
    assert table["runs"] == 2 and table["final_mean"] == pytest.approx((5.0 + 3.0) / 2)
    assert table["final_ci_low"] <= table["final_mean"] <= table["final_ci_high"]

    png = plot_learning_curves({"A": [a, b]}, tmp_path / "curve.png", title="t")
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    png = plot_omega(np.array([[0.2, 0.8], [0.6, 0.4]]), ["s0", "s1"], tmp_path / "om.png", "x")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_summarize_until_step_equals_the_shorter_run(tmp_path):
    # a run cut at a step must score exactly like the same run had it stopped there
    returns = [1.0, 4.0, 2.0, 8.0, 16.0, 32.0]
    long_ = _write_run(tmp_path / "long", returns)
    short = _write_run(tmp_path / "short", returns[:3])
    cut, whole = summarize([long_], until_step=300), summarize([short])
    for key in ("jumpstart_mean", "auc_mean", "final_mean", "steps"):
        assert cut[key] == pytest.approx(whole[key])
    # only the AUC moves with total_steps; the final return still reads the whole run
    auc_only = summarize([long_], total_steps=300)
    assert auc_only["auc_mean"] == pytest.approx(whole["auc_mean"])
    assert auc_only["final_mean"] == 32.0 and cut["final_mean"] == 2.0


def test_curves_command(tmp_path, capsys):
    from turret.cli import main

    a = _write_run(tmp_path / "a", [1.0, 2.0, 3.0, 4.0])
    b = _write_run(tmp_path / "b", [3.0, 4.0, 5.0, 6.0])
    main(["curves", "--group", f"A={a},{b}", "--out", str(tmp_path / "c.png")])
    out = capsys.readouterr().out
    # final return = last 10% of 100..400 -> the last row: (4 + 6) / 2
    assert "| A | 2 | 400 |" in out and "5.0 ± 1.0" in out
    assert (tmp_path / "c.png").is_file()
    with pytest.raises(SystemExit):
        main(["curves", "--group", "no-equals-sign"])
    assert "LABEL=RUN_DIR" in capsys.readouterr().err

    # --until-step 250 keeps steps 100 and 200: jumpstart = the row at 100: 1 and 3;
    # AUC (1+2)/2 = 1.5 and (3+4)/2 = 3.5; final = the row at 200: 2 and 4
    short = _write_run(tmp_path / "short", [0.0])
    png = tmp_path / "cut.png"
    groups = ["--group", f"A={a},{b}", "--group", f"S={short}"]
    main(["curves", *groups, "--until-step", "250", "--out", str(png)])
    captured = capsys.readouterr()
    # two seeds: the bootstrap means are the two values and their mean, so the 95% CI of
    # each metric spans the two runs
    assert (
        "| A | 2 | 200 | 2.0 ± 1.0 | 2.5 ± 1.0 [1.5, 3.5] | 3.0 ± 1.0 [2.0, 4.0] |" in captured.out
    )
    assert png.is_file()
    assert f"end before step 250, so their metrics cover fewer steps: {short} (100)" in (
        captured.err
    )
    assert str(a) not in captured.err
    with pytest.raises(SystemExit):
        main(["curves", "--group", f"A={a}", "--until-step", "0"])
    assert "--until-step must be positive" in capsys.readouterr().err


def test_long_plot_titles_wrap_and_short_ones_stay(tmp_path, monkeypatch):
    import matplotlib.axes

    seen = []
    original = matplotlib.axes.Axes.set_title

    def record(ax, label, *args, **kwargs):
        seen.append(label)
        return original(ax, label, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "set_title", record)
    run = _write_run(tmp_path / "a", [1.0, 2.0])
    long = "Centipede-8 from Centipede-6-pjl2m-tkl + Centipede-4-pjl2m-tkl vs scratch (seed 1)"
    plot_learning_curves({"A": [run]}, tmp_path / "long.png", title=long)
    plot_learning_curves({"A": [run]}, tmp_path / "short.png", title="Hopper")
    # the words are all kept, on two lines of at most 70 characters (the demo's title with
    # the 2M zoo names is 83 and ran past the figure's edge)
    assert seen[0].replace("\n", " ") == long and seen[0].count("\n") == 1
    assert max(len(line) for line in seen[0].split("\n")) <= 70
    assert seen[1] == "Hopper"


def test_mean_ci_is_students_t_interval_by_hand():
    from turret.analysis.metrics import mean_ci

    mean, lo, hi = mean_ci(np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 9.0]]))
    assert mean.tolist() == [3.0, 5.0]
    # column 0: sd 2 (ddof 1), sem 2 / sqrt(3), t(0.975, 2 dof) = 4.302653
    assert hi[0] - mean[0] == pytest.approx(4.302653 * 2 / np.sqrt(3), rel=1e-6)
    assert mean[0] - lo[0] == pytest.approx(hi[0] - mean[0])
    one = mean_ci(np.array([[7.0, 8.0]]))
    assert [x.tolist() for x in one] == [[7.0, 8.0]] * 3  # one run: no band


def test_smooth_is_a_trailing_moving_average():
    from turret.analysis.metrics import smooth

    assert smooth(np.array([0.0, 3.0, 6.0, 9.0]), 2).tolist() == [0.0, 1.5, 4.5, 7.5]
    assert smooth(np.array([1.0, 5.0]), 1).tolist() == [1.0, 5.0]


def test_plotted_curves_start_at_the_measured_jumpstart(tmp_path):
    """The first update's return counts the fallen episodes only; the curve's step-0 point
    is the initial policy's whole-episode return when the run measured it."""
    import json

    from turret.analysis.plots import _runs_on_grid, steps_label

    run = _write_run(tmp_path / "a", [10.0, 20.0, 30.0, 40.0])
    grid, values = _runs_on_grid([run], points=5, until_step=None, window=1)
    assert grid[0] == 100.0 and values[0, 0] == 10.0  # no jumpstart.json: the first update
    (run / "jumpstart.json").write_text(json.dumps({"mean": 250.0}))
    grid, values = _runs_on_grid([run], points=5, until_step=None, window=1)
    assert grid[0] == 0.0 and values[0, 0] == 250.0 and grid[-1] == 400.0
    assert [steps_label(x) for x in (0, 20480, 1.5e6)] == ["0", "20.5k", "1.5M"]


def test_early_stop_fraction_counts_updates_cut_below_the_configured_epochs(tmp_path):
    import json

    from turret.analysis.metrics import early_stop_fraction

    run = tmp_path / "r"
    run.mkdir()
    rows = ["global_step,update,charts/episodic_return,losses/epochs"]
    rows += [f"{i * 100},{i},1.0,{e}" for i, e in enumerate([4, 1, 4, 2], start=1)]
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    (run / "config.json").write_text(json.dumps({"run": {"ppo": {"update_epochs": 4}}}))
    assert early_stop_fraction(run) == 0.5
    (run / "metrics.csv").write_text("global_step,update,charts/episodic_return\n100,1,1.0\n")
    assert np.isnan(early_stop_fraction(run))
