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
