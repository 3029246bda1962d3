"""The Python API: ``turret.load(...).predict(obs)``, ``turret.train``, ``turret.transfer``.

``predict`` must act exactly as ``turret eval`` does (the same mean action, clipped as the
envs clip it), on the observations of ``turret.make``; ``train`` and ``transfer`` must be
what the commands run, with the same options under the config fields' names.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re

import numpy as np
import pytest
import torch
from test_transfer import SMALL, _save_source

import turret
from turret.algos.evaluate import evaluate_episodes
from turret.algos.ppo import TIME_COLUMNS
from turret.cli import main
from turret.errors import CheckpointError, ConfigError

SHORT = {"max_episode_steps": 120}  # whole episodes, in a second
TINY = {"num_envs": 4, "ppo": {"steps_per_update": 256, "num_minibatches": 4}}


def _episode(policy: turret.Agent, seed: int) -> tuple[float, int]:
    """Return and length of one deterministic episode of ``policy`` on ``make_env()``."""
    env = policy.make_env()
    obs, _ = env.reset(seed=seed)
    total, steps, done = 0.0, 0, False
    while not done:
        action, state = policy.predict(obs, deterministic=True)
        assert state is None and action.dtype == np.float64
        assert action.shape == env.action_space.shape
        obs, reward, terminated, truncated, _ = env.step(action)
        total, steps, done = total + float(reward), steps + 1, terminated or truncated
    env.close()
    return total, steps


@pytest.mark.parametrize(
    "name, env",
    [("Hopper-mlp", None), ("Hopper-pjl2m-tkl", None), ("Centipede-6-pjl2m-tkl", "Centipede-8")],
)
def test_predict_plays_the_episode_that_eval_plays(name, env, capsys):
    policy = turret.load(name, env, env_kwargs=SHORT)
    assert policy.env_id == (env or policy.meta["env"]["env_id"])
    total, steps = _episode(policy, seed=7)
    # evaluate_episodes (`turret eval`) with one env seeded 7: the same episode, bit for bit
    ref = evaluate_episodes(policy.policy, policy.env_id, policy.obs_mode, 1, 7, True, SHORT)
    assert (total, steps) == (ref["return"][0], ref["length"][0])
    argv = ["eval", "--run", name, "--episodes", "1", "--seed", "7"]
    argv += ["--env-kwargs", json.dumps(SHORT)] + (["--env", env] if env else [])
    main(argv)
    printed = re.search(r"return over 1 episodes: mean (\S+)", capsys.readouterr().out).group(1)
    assert printed == f"{total:.2f}"


def test_predict_is_the_clipped_mean_of_the_policy_for_one_or_a_batch():
    policy = turret.load("Centipede-4-pjl2m-tkl")
    env = policy.make_env()
    obs = np.stack([env.reset(seed=s)[0] for s in range(3)])
    with torch.no_grad():
        mean = policy.policy.distribution(torch.from_numpy(obs)).mean.numpy()
    low, high = env.action_space.low, env.action_space.high
    batch, _ = policy.predict(obs)
    np.testing.assert_allclose(batch, np.clip(mean, low, high), rtol=1e-6, atol=1e-7)
    one, _ = policy.predict(obs[1])
    np.testing.assert_allclose(one, batch[1], rtol=1e-5, atol=1e-6)
    torch.manual_seed(0)
    sampled, _ = policy.predict(obs, deterministic=False)
    assert not np.allclose(sampled, batch) and ((low <= sampled) & (sampled <= high)).all()


def test_predict_and_load_refuse_what_the_policy_cannot_read():
    mlp = turret.load("Hopper-mlp")
    assert mlp.obs_mode == "flat" and mlp.method == "ppo"
    graph_obs, _ = turret.make("Hopper").reset(seed=0)  # the graph form of the same robot
    with pytest.raises(ConfigError, match=r"flat observations \(11,\).*make_env"):
        mlp.predict(graph_obs)
    with pytest.raises(ConfigError, match=r"graph methods .* act on other robots"):
        turret.load("Hopper-mlp", env="Walker2d")
    with pytest.raises(CheckpointError, match="neither a run directory nor a zoo policy"):
        turret.load("No-such-policy")


def _rows(run_dir) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


def test_train_is_the_cli_and_returns_the_run(tmp_path, capsys):
    run = turret.train(
        "Hopper", "mlp", total_timesteps=512, seed=3, run_dir=tmp_path / "api", **TINY
    )
    assert run.path == tmp_path / "api" and run.stopped_by is None
    assert [r["global_step"] for r in run.metrics] == [256, 512]
    config = json.loads((run.path / "config.json").read_text())
    assert config["method"] == "ppo" and config["run"]["method"] == "ppo"  # mlp is saved as ppo
    # the command trains the same run: same seed, same metrics
    main([
        "train", "--env", "Hopper", "--method", "mlp", "--total-timesteps", "512", "--seed", "3",
        "--num-envs", "4", "--ppo.steps-per-update", "256", "--ppo.num-minibatches", "4",
        "--out", str(tmp_path / "cli"),
    ])  # fmt: skip
    assert _rows(tmp_path / "cli") == _rows(run.path)
    # the run's policy is the one turret.load reads from its directory
    obs, _ = run.policy.make_env().reset(seed=0)
    again = turret.load(run.path)
    np.testing.assert_array_equal(again.predict(obs)[0], run.policy.predict(obs)[0])
    assert again.meta["global_step"] == 512


def test_train_refuses_unknown_options_and_transfer_methods(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['total_steps'\]"):
        turret.train("Hopper", total_steps=10)
    with pytest.raises(ConfigError, match="unknown option"):
        turret.train("Hopper", ppo={"lr": 1.0})
    with pytest.raises(ConfigError, match=r"use turret\.transfer"):
        turret.train("Hopper", "cat")
    with pytest.raises(ConfigError, match="network must be a MLPConfig"):
        turret.train("Hopper", "mlp", network=SMALL, run_dir=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_transfer_trains_the_target_from_its_sources(tmp_path, caplog):
    src = _save_source(tmp_path, "Centipede-2", SMALL, seed=1)
    with caplog.at_level("INFO", logger="turret.api"):
        run = turret.transfer(
            "Centipede-3", [src], total_timesteps=64, num_envs=4, run_dir=tmp_path / "t",
            ppo={"steps_per_update": 64, "num_minibatches": 2},
        )  # fmt: skip
    assert "the target network is the sources' (paper preset" in caplog.text
    config = json.loads((run.path / "config.json").read_text())
    assert config["method"] == "turret-transfer" and config["model"]["sources"] == [src]
    assert config["model"]["target"]["hidden"] == SMALL.hidden  # the sources' network
    assert run.policy.env_id == "Centipede-3" and len(run.metrics) == 1


def test_transfer_configs_have_one_knob_for_the_starts_std_and_its_rate():
    from turret.api import transfer_configs

    def configs(**options):
        run, model = transfer_configs("Hopper", ["a"], **options)
        return (
            run.init_std_scale,
            model.new_robot_std_scale,
            run.ppo.adaptive_kl,
            model.own_robot_kl,
        )

    # left out: the preset's rules (finetune: x0.6 on another robot, KL 0.01 on its own)
    assert configs() == (1.0, 0.6, None, 0.01)
    assert configs(preset="paper") == (1.0, 1.0, None, 0.0)
    # a std scale applies on any robot; 1 is the source's std on any robot
    assert configs(init_std_scale=0.4)[:2] == (0.4, 0.6)  # 0.4 wins over 0.6
    assert configs(init_std_scale=1.0)[:2] == (1.0, 1.0)
    # an adaptive KL applies on any robot; 0 is PPO's annealed rate on any robot
    assert configs(ppo={"adaptive_kl": 0.02})[2:] == (0.02, 0.01)  # 0.02 wins over 0.01
    assert configs(ppo={"adaptive_kl": 0})[2:] == (None, 0.0)
    run, cat = transfer_configs("Centipede-6", ["s"], method="cat", eval_steps=3, seed=2)
    assert (cat.sources, cat.eval_steps, run.method, run.seed) == (("s",), 3, "cat", 2)
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['preset'\]"):
        transfer_configs("Centipede-6", ["s"], method="cat", preset="paper")


def test_the_api_names_are_turret_attributes():
    from turret import api

    assert turret.load is api.load and turret.train is api.train and turret.Agent is api.Agent
    # turret.transfer is the package of the method and, called, api.transfer
    from turret.transfer.config import TransferConfig

    assert turret.transfer.config.TransferConfig is TransferConfig and callable(turret.transfer)
    with pytest.raises(AttributeError):
        turret.nothing  # noqa: B018
    assert dataclasses.is_dataclass(turret.Run)


def test_the_readme_python_example_runs_as_written(tmp_path, monkeypatch, capsys):
    """The README's Python block, verbatim, in a fresh directory (it writes runs/ there)."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.DOTALL)
    assert len(blocks) == 1 and "turret.load(" in blocks[0] and ".predict(" in blocks[0]
    monkeypatch.chdir(tmp_path)
    exec(compile(blocks[0], "README.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "Centipede-8" in printed and (tmp_path / "runs").is_dir()
