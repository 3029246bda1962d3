"""``turret experiment``: specs plan or fail before any run, grids resume, backends agree."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from turret.algos.ppo import TIME_COLUMNS
from turret.cli import main
from turret.errors import CheckpointError, ConfigError, UnknownEnvError
from turret.experiments.runner import run_grid, run_state
from turret.experiments.spec import SCALES, list_specs, load_spec, plan
from turret.nn.structured import StructuredConfig

SPEC = """
name = "tiny"
about = "two PPO seeds on Hopper"
scratch = "ppo"
[[tasks]]
target = "{target}"
sources = [{sources}]
[methods.ppo]
method = "{method}"
[scales.smoke]
total_timesteps = {steps}
seeds = [1, 2]
run = {{ num_envs = 2, checkpoint_every = 1, ppo = {{ steps_per_update = 64, num_minibatches = 2, update_epochs = 2 }} }}
"""


def _spec(tmp_path: Path, target="Hopper", method="ppo", sources="", steps=6 * 64) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(SPEC.format(target=target, method=method, sources=sources, steps=steps))
    return path


def _metrics(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


def _grid_metrics(out: Path) -> dict[str, list[dict[str, str]]]:
    return {
        p.parent.name + "/" + p.name: _metrics(p) for p in sorted(out.glob("*/*__s*")) if p.is_dir()
    }


@pytest.mark.parametrize("name", list_specs())
def test_every_shipped_spec_plans_at_every_scale(name, tmp_path):
    spec = load_spec(name)
    assert set(spec.scales) == set(SCALES)
    for scale in SCALES:
        runs = plan(spec, scale, tmp_path)
        keys = [r.key for r in runs]
        assert len(keys) == len(set(keys)) > 0
        assert all(Path(r.run.run_dir) == tmp_path / r.key for r in runs)
    smoke = plan(spec, "smoke", tmp_path)
    assert max(r.total_steps for r in smoke) <= 256  # CI-sized
    assert min(r.total_steps for r in plan(spec, "paper", tmp_path)) >= 10_000_000
    assert {r.seed for r in plan(spec, "paper", tmp_path)} == {1, 2, 3, 4, 5}


def test_experiment_help_names_every_shipped_spec(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "1000")  # no wrapping inside a name
    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    out = capsys.readouterr().out
    unnamed = [n for n in list_specs() if not re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", out)]
    assert unnamed == [], "add them to ExperimentConfig.name's help (turret/cli/grids.py)"


def test_spec_fields_left_out_take_todays_defaults_not_a_saved_configs(tmp_path):
    """A spec is written by a user: a model without ``preset`` is today's default network
    (as on the command line), not the ``paper`` network that a *saved* config without the
    key stands for."""
    path = tmp_path / "nets.toml"
    path.write_text(
        SPEC.format(
            target="Centipede-6", method="turret", sources='"Centipede-4-paper1m"', steps=64
        )
        + '[methods.pj]\nmethod = "turret"\nmodel = { action_decoder = "per_joint" }\n'
        + '[methods.tr]\nmethod = "turret-transfer"\nmodel = { target = { num_layers = 2 } }\n'
    )
    models = {r.label: r.model for r in plan(load_spec(path), "smoke", tmp_path)}
    assert models["ppo"] == StructuredConfig()  # the label of the template's turret run
    assert models["pj"] == StructuredConfig(action_decoder="per_joint")
    assert models["tr"].target == StructuredConfig(num_layers=2)
    assert StructuredConfig().preset == "lean"


def test_methods_and_seeds_select_a_part_of_the_grid_and_unknown_ones_are_named(tmp_path):
    from turret.cli.grids import select

    path = tmp_path / "two.toml"
    path.write_text(_spec(tmp_path).read_text() + '[methods.turret]\nmethod = "turret"\n')
    runs = plan(load_spec(path), "smoke", tmp_path)
    assert [r.key for r in runs] == [f"Hopper/{m}__s{s}" for s in (1, 2) for m in ("ppo", "turret")]
    assert [r.key for r in select(runs, ("turret",), (2,))] == ["Hopper/turret__s2"]
    assert select(runs, (), ()) == runs
    with pytest.raises(ConfigError, match=r"--methods: \['mlp'\] not in .* ppo, turret"):
        select(runs, ("mlp",), ())
    with pytest.raises(ConfigError, match=r"--seeds: \[7\] not in .* 1, 2"):
        select(runs, (), (7,))  # the CLI plans asked seeds first (next test)
    assert select(runs, (), (), ("Hopper",)) == runs
    with pytest.raises(ConfigError, match=r"--tasks: \['Ant'\] not in .* Hopper"):
        select(runs, (), (), ("Ant",))


def test_extra_seeds_add_runs_configured_as_the_scales_and_the_manifest_keeps_them(tmp_path):
    from turret.experiments.runner import write_manifest

    spec = load_spec(_spec(tmp_path))
    base = plan(spec, "smoke", tmp_path)
    more = plan(spec, "smoke", tmp_path, extra_seeds=(4, 2, 4))  # 2 is the scale's already
    assert [r.key for r in more] == ["Hopper/ppo__s1", "Hopper/ppo__s2", "Hopper/ppo__s4"]
    strip = {"seed": 0, "run_dir": ""}
    assert dataclasses.replace(more[2].run, **strip) == dataclasses.replace(base[0].run, **strip)
    assert more[2].run.seed == 4 and str(more[2].run.run_dir) == str(tmp_path / "Hopper/ppo__s4")
    write_manifest(spec, "smoke", tmp_path, more)
    write_manifest(spec, "smoke", tmp_path, base)  # a later call without the extra seed
    manifest = json.loads((tmp_path / "experiment.json").read_text())
    assert manifest["runs"] == ["Hopper/ppo__s1", "Hopper/ppo__s2", "Hopper/ppo__s4"]


def test_experiment_seeds_beyond_the_scale_train_those_seeds(tmp_path, capsys):
    out, path = tmp_path / "grid", tmp_path / "two.toml"
    path.write_text(_spec(tmp_path, steps=64).read_text() + '[methods.turret]\nmethod = "turret"\n')
    main(["experiment", str(path), "--out", str(out), "--seeds", "3", "--methods", "ppo"])
    assert "seeds 3: beyond the scale's" in capsys.readouterr().out
    assert sorted(p.name for p in out.glob("Hopper/ppo__s*")) == ["ppo__s3"]
    assert json.loads((out / "Hopper/ppo__s3/config.json").read_text())["run"]["seed"] == 3
    manifest = json.loads((out / "experiment.json").read_text())
    assert manifest["runs"] == [  # the grid, and of seed 3 only the run asked of it
        "Hopper/ppo__s1",
        "Hopper/turret__s1",
        "Hopper/ppo__s2",
        "Hopper/turret__s2",
        "Hopper/ppo__s3",
    ]


def test_transfer_methods_get_the_tasks_sources():
    runs = plan(load_spec("morphology-transfer"), "paper", "out")
    by_task = {r.task: r.model.sources for r in runs if r.run.method == "turret-transfer"}
    assert by_task == {
        "Walker2d": ("Hopper-paper1m", "Centipede-4-paper1m"),
        "Centipede-8": ("HalfCheetah-paper1m", "Ant-paper1m"),
        "Humanoid": ("HalfCheetah-paper1m", "Ant-paper1m"),
    }
    ablation = {r.label: r.model for r in plan(load_spec("ablations"), "smoke", "out")}
    assert ablation["wo-attention"].target.propagation == "mean"
    assert ablation["wo-distance"].weighting == "performance"
    assert ablation["turret-transfer"].target.preset == "paper"


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"method": "nervenett"}, ConfigError, "unknown method 'nervenett'"),
        ({"target": "Centipod-8"}, UnknownEnvError, "unknown env id 'Centipod-8'"),
        ({"sources": '"Centipede-44"'}, CheckpointError, "source 'Centipede-44'"),
    ],
)
def test_a_spec_with_an_unknown_name_fails_before_any_run(tmp_path, kwargs, error, match):
    spec = load_spec(_spec(tmp_path, **kwargs))
    out = tmp_path / "out"
    with pytest.raises(error, match=match):
        plan(spec, "smoke", out)
    assert not out.exists()


def test_steps_factor_trains_one_method_longer_at_every_scale(tmp_path):
    path = tmp_path / "two.toml"
    path.write_text(
        _spec(tmp_path).read_text() + '[methods.long]\nmethod = "ppo"\nsteps_factor = 1.5\n'
    )
    budgets = {r.label: r.run.total_timesteps for r in plan(load_spec(path), "smoke", tmp_path)}
    assert budgets == {"ppo": 6 * 64, "long": 9 * 64}
    for bad in ("0", "-1", '"2"', "true"):
        path.write_text(
            _spec(tmp_path).read_text() + f'[methods.long]\nmethod = "ppo"\nsteps_factor = {bad}\n'
        )
        with pytest.raises(ConfigError, match="steps_factor must be a positive number"):
            load_spec(path)
    path.write_text(
        _spec(tmp_path).read_text()
        + '[methods.long]\nmethod = "ppo"\nrun = { total_timesteps = 999 }\n'
    )
    with pytest.raises(ConfigError, match="give the method steps_factor"):
        load_spec(path)


def test_the_3m_source_spec_arm_is_the_zoo_entrys_run():
    """``turret-sources``' ``turret-tkl-3m`` at the local scale plans exactly the run that made
    the zoo's ``Centipede-4-pjl3m-tkl`` (its model.json's config and training settings)."""
    from turret.experiments.zoo import ZOO_DIR

    (run,) = [
        r
        for r in plan(load_spec("turret-sources"), "local", "out")
        if r.key == "Centipede-4/turret-tkl-3m__s1"
    ]
    zoo = json.loads((ZOO_DIR / "Centipede-4-pjl3m-tkl" / "zoo.json").read_text())
    assert run.run.total_timesteps == zoo["planned_steps"] == 3_000_000
    flags = zoo["command"].split()
    assert f"--num-envs {run.run.num_envs}" in zoo["command"]
    assert flags[flags.index("--ppo.target-kl") + 1] == str(run.run.ppo.target_kl)
    assert flags[flags.index("--model.action-decoder") + 1] == run.model.action_decoder
    assert flags[flags.index("--model.preset") + 1] == run.model.preset


def test_a_misspelt_key_or_scale_is_named(tmp_path):
    path = _spec(tmp_path)
    path.write_text(path.read_text().replace("seeds =", "sedes ="))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['sedes'\]"):
        load_spec(path)
    with pytest.raises(ConfigError, match="has no scale 'paper'"):
        plan(load_spec(_spec(tmp_path)), "paper", tmp_path)
    with pytest.raises(ConfigError, match="unknown experiment 'size-transfr'"):
        load_spec("size-transfr")


def test_the_smoke_scale_runs_end_to_end_and_a_rerun_skips_it(tmp_path):
    out = tmp_path / "grid"
    runs = plan(load_spec("size-transfer"), "smoke", out)
    results = run_grid(runs, workers=2)
    methods = ("ppo", "turret", "turret-transfer", "nervenet", "snowflake", "swat")
    assert [r["status"] for r in results] == ["finished"] * len(methods)
    assert {run_state(r) for r in runs} == {"finished"}
    before = _grid_metrics(out)
    assert sorted(before) == sorted(f"Centipede-12/{m}__s1" for m in methods)
    assert all(len(rows) == 2 for rows in before.values())
    again = run_grid(runs, workers=2)
    assert [r["status"] for r in again] == ["skipped"] * len(methods)
    assert _grid_metrics(out) == before


def test_a_run_with_another_config_stops_the_grid_before_it_starts(tmp_path):
    out = tmp_path / "grid"
    spec = load_spec(_spec(tmp_path, steps=2 * 64))
    run_grid(plan(spec, "smoke", out), workers=1)
    # a longer budget is another run too: the learning-rate schedule depends on it
    with pytest.raises(ConfigError, match=r"total_timesteps: 128 \(saved\) vs 256 \(given\)"):
        run_grid(plan(load_spec(_spec(tmp_path, steps=4 * 64)), "smoke", out), workers=1)
    path = _spec(tmp_path, steps=2 * 64)
    path.write_text(path.read_text().replace("update_epochs = 2", "update_epochs = 3"))
    with pytest.raises(ConfigError, match=r"ppo.update_epochs: 2 \(saved\) vs 3 \(given\)"):
        run_grid(plan(load_spec(path), "smoke", out), workers=1)


def test_a_failed_run_is_reported_and_the_others_finish(tmp_path):
    out = tmp_path / "grid"
    runs = plan(load_spec(_spec(tmp_path, steps=2 * 64)), "smoke", out)
    blocker = Path(runs[0].run.run_dir)
    blocker.mkdir(parents=True)
    (blocker / "stray.txt").write_text("not a run")  # train refuses a non-empty new directory
    results = run_grid(runs, workers=1)
    assert results[0]["status"] == "failed" and "not empty" in results[0]["error"]
    assert results[1]["status"] == "finished"


def _wait_for_rows(proc: subprocess.Popen, metrics: Path, rows: int = 2) -> None:
    """Waits (up to 120 s) until ``metrics`` has ``rows`` data rows or ``proc`` has ended."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if metrics.is_file() and len(metrics.read_text().splitlines()) >= 1 + rows:
            break
        time.sleep(0.05)


def test_a_killed_grid_restarted_matches_an_uninterrupted_one(tmp_path):
    spec_path = _spec(tmp_path, steps=30 * 64)
    clean = tmp_path / "clean"
    run_grid(plan(load_spec(spec_path), "smoke", clean), workers=2)

    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "turret.cli", "experiment", str(spec_path), "--out", str(killed)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    first = killed / "Hopper" / "ppo__s1" / "metrics.csv"
    _wait_for_rows(proc, first)
    assert proc.poll() is None, "the grid ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its workers, mid-run
    proc.wait()
    assert len(first.read_text().splitlines()) < 1 + 30  # it was stopped part way
    results = run_grid(plan(load_spec(spec_path), "smoke", killed), workers=2)
    assert {r["status"] for r in results} == {"finished"}
    assert _grid_metrics(killed) == _grid_metrics(clean)


def _spawned_workers(parent: int) -> list[int]:
    """PIDs of the pool's spawned worker processes among ``parent``'s children (Linux)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue  # a process that ended meanwhile
        if ppid == parent and b"spawn_main" in cmdline:
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads /proc (Linux)")
def test_a_worker_stopped_alone_starts_nothing_in_its_place(tmp_path):
    spec_path = _spec(tmp_path, steps=30 * 64)
    out = tmp_path / "grid"
    cmd = [sys.executable, "-m", "turret.cli", "experiment", str(spec_path), "--out", str(out)]
    cmd += ["--workers", "1"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    first = out / "Hopper" / "ppo__s1" / "metrics.csv"
    _wait_for_rows(proc, first)
    workers = _spawned_workers(proc.pid)
    assert proc.poll() is None and len(workers) == 1, "no single worker to stop"
    os.kill(workers[0], signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1
    assert "stopped: Hopper/ppo__s1" in stderr and "not started after the stop: 1 runs" in stderr
    assert "0/2 runs finished" in stdout
    assert not (out / "Hopper" / "ppo__s2").exists()  # its place was not refilled
    runs = plan(load_spec(spec_path), "smoke", out)
    assert [run_state(r) for r in runs] == ["partial", "new"]
    assert {r["status"] for r in run_grid(runs, workers=1)} == {"finished"}


def test_the_cli_lists_the_plan_and_its_states(tmp_path, capsys):
    from turret.cli import main

    out = tmp_path / "grid"
    main(["experiment", str(_spec(tmp_path, steps=2 * 64)), "--out", str(out), "--dry-run"])
    text = capsys.readouterr().out
    assert "2 runs, 256 env steps in all; 0 finished, 0 to resume, 2 new" in text
    assert "new      Hopper/ppo__s1" in text and not out.exists()


def test_target_and_source_placeholders_are_filled_per_task(tmp_path):
    runs = {r.key: r for r in plan(load_spec("transfer-controls"), "local", tmp_path)}
    assert runs["Hopper/init__s1"].run.init_from == "Hopper-paper1m"
    assert runs["Centipede-4/init-transfer__s2"].run.init_from == "Centipede-4-paper1m"
    assert runs["Hopper/noise__s3"].model.sources == ("results/controls/noise_Hopper",)
    assert runs["Hopper/paper__s1"].model.sources == ("Hopper-paper1m",)
    path = _spec(tmp_path)
    path.write_text(
        path.read_text().replace(
            'method = "ppo"', 'method = "ppo"\nrun = { init_from = "{source}" }'
        )
    )
    with pytest.raises(ConfigError, match="names \\{source\\}, but task 'Hopper' has no sources"):
        plan(load_spec(path), "smoke", tmp_path)


def test_numbered_source_and_robot_placeholders_name_each_source_and_its_robot(tmp_path):
    path = _spec(tmp_path, target="Walker2d", sources='"Hopper-pjl2m-tkl", "Centipede-4-mlp"')
    path.write_text(
        path.read_text().replace(
            'method = "ppo"',
            'method = "cat"\nmodel = { sources = ["{robot}-mlp", "{robot2}-mlp"] }\n'
            'run = { init_from = "{source2}" }',
        )
    )
    run = plan(load_spec(path), "smoke", tmp_path)[0]
    assert run.model.sources == ("Hopper-mlp", "Centipede-4-mlp")
    assert run.run.init_from == "Centipede-4-mlp"
    path.write_text(path.read_text().replace("{source2}", "{source3}"))
    with pytest.raises(ConfigError, match=r"names \{source3\}, but task 'Walker2d' has only 2"):
        plan(load_spec(path), "smoke", tmp_path)


def test_a_specs_controls_are_made_by_the_runner_where_missing(tmp_path, monkeypatch, capsys):
    """A spec that reads a noise source plans from any directory: the runner makes the
    control (an untrained copy of its ``like``, seed 0), exactly as ``turret untrained``
    with the same options, and a dry run only names it."""
    from turret.cli import main
    from turret.experiments.controls import save_untrained
    from turret.experiments.spec import Control
    from turret.experiments.zoo import ZOO_DIR
    from turret.persist.config import from_dict

    path = _spec(tmp_path, target="Centipede-4", method="turret", sources='"Centipede-4-pjl"')
    path.write_text(
        path.read_text().replace(
            'method = "turret"',
            'method = "turret"\nrun = { init_from = "controls/noise-std_{source}" }',
        )
        + '[controls]\n"controls/noise-std_{source}" = { like = "{source}", log_std = true }\n'
    )
    monkeypatch.chdir(tmp_path)  # a directory without the committed controls
    runs = plan(load_spec(path), "smoke", "grid")
    assert runs[0].controls == (
        Control("controls/noise-std_Centipede-4-pjl", "Centipede-4-pjl", True),
    )
    main(["experiment", str(path), "--out", "grid", "--dry-run"])
    assert "to make: an untrained copy of Centipede-4-pjl" in capsys.readouterr().out
    assert not (tmp_path / "controls").exists()
    run_grid(runs[:1], workers=1)
    made = json.loads((tmp_path / "controls/noise-std_Centipede-4-pjl/model.json").read_text())
    like = json.loads((ZOO_DIR / "Centipede-4-pjl" / "model.json").read_text())
    by_hand = save_untrained(
        "Centipede-4", tmp_path / "by_hand", from_dict(StructuredConfig, like["model_config"]),
        0, "Centipede-4-pjl", "Centipede-4-pjl",
    )  # fmt: skip
    assert (
        made["tensors_sha256"]
        == json.loads(by_hand.with_suffix(".json").read_text())["tensors_sha256"]
    )
    assert made["untrained"] == {
        "seed": 0,
        "normaliser_from": "Centipede-4-pjl",
        "log_std_from": "Centipede-4-pjl",
    }
    path.write_text(path.read_text().replace("log_std = true", "log_std = 1"))
    with pytest.raises(ConfigError, match="needs like = 'POLICY'"):
        load_spec(path)
