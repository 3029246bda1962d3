"""``turret train`` / ``turret eval``: the run directory, bad input, and a real kill and resume."""

from __future__ import annotations

import csv
import json
import os
import platform
import re
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import pytest
import torch

from turret.algos.ppo import TIME_COLUMNS
from turret.cli import main

TINY = ["--num-envs", "4", "--ppo.steps-per-update", "256", "--ppo.num-minibatches", "4"]


def train_args(run_dir: Path, *extra: str, steps: int = 768) -> list[str]:
    return ["train", "--env", "Hopper", "--method", "ppo", "--total-timesteps", str(steps),
            "--seed", "5", "--run-dir", str(run_dir), "--checkpoint-every", "1", *TINY, *extra]  # fmt: skip


def snapshot(path: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


def rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


def fail(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    return capsys.readouterr().err


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    main(train_args(run_dir))
    return run_dir


def test_train_writes_the_run_directory(finished_run):
    config = json.loads((finished_run / "config.json").read_text())
    assert config["run"]["env"] == "Hopper" and config["run"]["ppo"]["steps_per_update"] == 256
    assert config["method"] == "ppo" and config["model"]["hidden_sizes"] == [64, 64]
    assert config["code_version"]["turret"] and "git_commit" in config["code_version"]
    libraries = config["code_version"]["libraries"]
    assert set(libraries) == {"mujoco", "gymnasium", "numpy", "torch"}
    assert libraries["mujoco"] == metadata.version("mujoco")
    model = json.loads((finished_run / "model.json").read_text())
    assert model["code_version"]["libraries"] == libraries
    # the CPU's SIMD level picks the matrix kernels, whose rounding moves one seed's numbers
    cpu = config["code_version"]["cpu"]
    assert cpu["torch_capability"] == torch.backends.cpu.get_cpu_capability()
    assert cpu["machine"] == platform.machine() and model["code_version"]["cpu"] == cpu
    with open(finished_run / "metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in table] == [256, 512, 768]
    assert {"charts/episodic_return", "losses/approx_kl", "charts/SPS", "time"} <= set(table[0])
    assert list((finished_run / "tb").glob("events.out.tfevents.*"))
    assert (finished_run / "model.safetensors").is_file() and (
        finished_run / "model.json"
    ).is_file()
    assert (finished_run / "checkpoints" / "update_000003.safetensors").is_file()
    assert not list(finished_run.rglob(".*.tmp*"))  # no temp files left behind


def test_eval_prints_mean_std_min_max(finished_run, capsys):
    main(["eval", "--run", str(finished_run), "--episodes", "3"])
    out = capsys.readouterr().out
    found = re.search(r"return over 3 episodes: mean (\S+)  std (\S+)  min (\S+)  max (\S+)", out)
    assert found, out
    mean, std, lo, hi = map(float, found.groups())
    assert lo <= mean <= hi
    assert 0 <= std <= (hi - lo) / 2 + 0.01  # a population std is at most half the range


def test_eval_takes_a_zoo_name_and_matches_the_evaluation_by_path(capsys):
    from turret.experiments.zoo import ZOO_DIR

    args = ["--episodes", "1", "--seed", "3", "--env-kwargs", '{"max_episode_steps": 50}']
    main(["eval", "--run", "Hopper-paper1m", *args])
    by_name = capsys.readouterr().out
    main(["eval", "--run", str(ZOO_DIR / "Hopper-paper1m"), *args])
    assert "return over 1 episodes" in by_name and by_name == capsys.readouterr().out


def test_eval_std_scale_samples_with_a_scaled_std(capsys):
    """A vanishing std samples the mean action: --std-scale 1e-9 reproduces the
    deterministic return, and the std it reports is the policy's times the scale."""
    from turret.algos.loading import load_policy, resolve_source

    args = ["--run", "Hopper-pjl2m-tkl", "--episodes", "2", "--seed", "3"]
    args += ["--env-kwargs", '{"max_episode_steps": 60}']

    def mean(out: str) -> float:
        return float(re.search(r"return over 2 episodes: mean (\S+)", out).group(1))

    main(["eval", *args])
    deterministic = mean(capsys.readouterr().out)
    main(["eval", *args, "--stochastic", "--std-scale", "1e-9"])
    out = capsys.readouterr().out
    assert mean(out) == pytest.approx(deterministic, abs=1e-3)
    std = float(load_policy(resolve_source("Hopper-pjl2m-tkl"))[0].log_std.detach().exp().mean())
    assert f"std x1e-09: mean std {std * 1e-9:.3f}" in out
    main(["eval", *args, "--stochastic"])
    assert abs(mean(capsys.readouterr().out) - deterministic) > 1e-3  # sampling does move it
    with pytest.raises(SystemExit):
        main(["eval", *args, "--std-scale", "0.5"])
    assert "needs --stochastic" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env", "Hoper"], "unknown env id 'Hoper'"),
        (["--method", "mpl"], "unknown method 'mpl'; known methods: cat, mlp (= ppo), nerv"),
        (["--method", "cat"], "method 'cat' transfers from trained sources: run `turret transfer"),
        (["--total-timesteps", "0"], "--total-timesteps must be positive"),
        (["--total-timesteps", "-5"], "--total-timesteps must be positive"),
        (["--num-envs", "3"], "multiple of --num-envs"),
    ],
)
def test_bad_input_is_a_clear_error_and_creates_nothing(tmp_path, capsys, flags, message):
    err = fail([*train_args(tmp_path / "run"), *flags], capsys)
    assert message in err
    assert not (tmp_path / "run").exists()


def test_fresh_start_in_a_used_run_dir_is_refused(finished_run, capsys):
    before = snapshot(finished_run)
    err = fail(train_args(finished_run), capsys)
    assert "already exists and is not empty; pass --resume" in err
    assert snapshot(finished_run) == before


def test_resume_with_a_different_config_is_refused(finished_run, capsys):
    before = snapshot(finished_run)
    err = fail([*train_args(finished_run, "--resume"), "--seed", "6"], capsys)
    assert "config differs" in err and "run.seed: 5 (saved) vs 6 (given)" in err
    assert snapshot(finished_run) == before


def test_resume_without_a_run_is_refused(tmp_path, capsys):
    err = fail(train_args(tmp_path / "nothing", "--resume"), capsys)
    assert "holds no run" in err


@pytest.mark.parametrize("damage", ["truncate", "corrupt"])
def test_resume_from_a_damaged_checkpoint_is_refused(tmp_path, capsys, damage):
    run_dir = tmp_path / "run"
    main(train_args(run_dir, steps=512))
    tensors = run_dir / "checkpoints" / "update_000002.safetensors"
    blob = tensors.read_bytes()
    flipped = blob[:-1] + bytes([blob[-1] ^ 0xFF])
    tensors.write_bytes(blob[: len(blob) // 2] if damage == "truncate" else flipped)
    before = snapshot(run_dir)
    err = fail(train_args(run_dir, "--resume", steps=512), capsys)
    assert "truncated or corrupt" in err
    assert snapshot(run_dir) == before


def test_resume_of_a_finished_run_changes_nothing(finished_run):
    before = {k: v for k, v in snapshot(finished_run).items() if not k.startswith("tb")}
    main(train_args(finished_run, "--resume"))
    after = {k: v for k, v in snapshot(finished_run).items() if not k.startswith("tb")}
    assert after == before


def test_sigkill_and_resume_equals_uninterrupted(tmp_path):
    steps = 10 * 256
    main(train_args(tmp_path / "full", steps=steps))
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "turret.cli", *train_args(killed, steps=steps)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    try:  # kill it at some point after the third update, wherever it is
        while time.monotonic() < deadline and proc.poll() is None:
            if (killed / "metrics.csv").exists() and len(rows(killed)) >= 3:
                break
            time.sleep(0.02)
    finally:
        os.kill(proc.pid, signal.SIGKILL) if proc.poll() is None else None
        proc.wait()
    assert 3 <= len(rows(killed)) < 10, "the run finished before it could be killed"
    main(train_args(killed, "--resume", steps=steps))
    assert rows(killed) == rows(tmp_path / "full")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_stop_at_an_update_with_a_checkpoint_and_resume_exactly(tmp_path, sig):
    # checkpoint_every 100: without the graceful stop the last checkpoint would be none
    steps, every = 10 * 256, ["--checkpoint-every", "100"]
    main([*train_args(tmp_path / "full", steps=steps), *every])
    stopped = tmp_path / "stopped"
    cmd = [sys.executable, "-m", "turret.cli", *train_args(stopped, steps=steps), *every]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (stopped / "metrics.csv").exists() and len(rows(stopped)) >= 2:
            proc.send_signal(sig)
            break
        time.sleep(0.02)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig.value, out
    assert "continue with --resume" in out
    done = len(rows(stopped))
    assert 2 <= done < 10, "the run finished before it could be stopped"
    # the checkpoint is of the update where it stopped, not of an earlier one
    latest = json.loads((stopped / "checkpoints" / "latest.json").read_text())
    assert f"update_{done:06d}" in json.dumps(latest)
    main([*train_args(stopped, "--resume", steps=steps), *every])
    assert rows(stopped) == rows(tmp_path / "full")


def test_resume_repairs_a_half_written_model_and_removes_temp_files(tmp_path):
    from turret.algos.loading import load_policy

    run_dir = tmp_path / "run"
    main(train_args(run_dir, steps=512))
    model = run_dir / "model.safetensors"
    model.write_bytes(model.read_bytes()[:100])  # as if killed while replacing the pair
    (run_dir / ".model.json.tmp123").write_text("{")
    main(train_args(run_dir, "--resume", steps=512))
    load_policy(run_dir)
    assert not list(run_dir.glob(".*.tmp*"))


# ---- --env-kwargs: a user's MJCF robot with its own constructor arguments

CRAWLER = str(Path(__file__).parent / "assets" / "crawler.xml")
# Only the alive bonus, 7 per step: an episode's return is exactly 7 x its length.
ALIVE_ONLY = '{"healthy_reward": 7.0, "ctrl_cost_weight": 0.0, "forward_reward_weight": 0.0}'


def crawler_args(run_dir: Path, *extra: str) -> list[str]:
    return ["train", "--env", CRAWLER, "--method", "ppo", "--total-timesteps", "256", "--seed", "2",
            "--run-dir", str(run_dir), *TINY, *extra]  # fmt: skip


def test_env_kwargs_reach_the_env_the_checkpoint_and_eval(tmp_path, capsys):
    run_dir = tmp_path / "run"
    main(crawler_args(run_dir, "--env-kwargs", ALIVE_ONLY))
    config = json.loads((run_dir / "config.json").read_text())
    assert json.loads(config["run"]["env_kwargs"])["healthy_reward"] == 7.0
    meta = json.loads((run_dir / "model.json").read_text())
    assert meta["env"]["env_kwargs"] == json.loads(ALIVE_ONLY)
    capsys.readouterr()
    main(["eval", "--run", str(run_dir), "--episodes", "2", "--stochastic"])
    mean = float(capsys.readouterr().out.split("mean ")[1].split()[0])
    assert mean > 0 and (mean / 7.0) == pytest.approx(round(mean / 7.0))  # 7 per step
    # eval can override them: with no alive bonus and no costs every reward is 0
    zero = '{"healthy_reward": 0.0, "ctrl_cost_weight": 0.0, "forward_reward_weight": 0.0}'
    main(["eval", "--run", str(run_dir), "--episodes", "2", "--env-kwargs", zero])
    assert "mean 0.00" in capsys.readouterr().out


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ('{"healthy_reward": 1', "--env-kwargs is not valid JSON"),
        ("[1, 2]", "--env-kwargs must be a JSON object"),
        ('{"bogus": 1}', "does not take the env argument(s) bogus (--env-kwargs); it takes: "),
    ],
)
def test_bad_env_kwargs_are_a_clear_error_and_create_nothing(tmp_path, capsys, kwargs, message):
    err = fail(crawler_args(tmp_path / "run", "--env-kwargs", kwargs), capsys)
    assert message in err
    if "bogus" in kwargs:
        assert "healthy_z_range" in err  # lists what the env does accept
    assert not (tmp_path / "run").exists()


def test_resume_of_a_run_saved_before_a_field_existed(finished_run, tmp_path, capsys):
    # A config.json written by an older turret lacks newer fields (here env_kwargs): on
    # resume they count as their defaults, so the run is accepted, not refused.
    old = tmp_path / "old"
    for p in finished_run.rglob("*"):
        if p.is_file():
            (old / p.relative_to(finished_run)).parent.mkdir(parents=True, exist_ok=True)
            (old / p.relative_to(finished_run)).write_bytes(p.read_bytes())
    config = json.loads((old / "config.json").read_text())
    del config["compare"]["run"]["env_kwargs"]
    (old / "config.json").write_text(json.dumps(config))
    before = rows(old)
    main(train_args(old, "--resume"))  # no SystemExit
    assert rows(old) == before
    # ... but a non-default value for the missing field is a real difference
    err = fail([*train_args(old, "--resume"), "--env-kwargs", '{"healthy_reward": 2.0}'], capsys)
    assert "config differs" in err and "run.env_kwargs" in err
