"""End to end: `turret transfer` / `omega` / `robots` / `zoo` / `demo` on tiny budgets."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_transfer import SIZES, SMALL, SMALL_LEAN, _save_source

from turret.algos.ppo import TIME_COLUMNS, train
from turret.analysis.metrics import EVAL_KEY
from turret.analysis.omega import rollout_omega
from turret.analysis.plots import _runs_on_grid
from turret.cli import main
from turret.errors import ConfigError
from turret.experiments.demo import DemoConfig, run_demo
from turret.experiments.zoo import list_zoo
from turret.persist.config import PPOConfig, RunConfig
from turret.transfer.config import TransferConfig

TINY_PPO = PPOConfig(steps_per_update=64, num_minibatches=2, update_epochs=2)


def _rows(run_dir):
    with open(Path(run_dir) / "metrics.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


@pytest.fixture
def two_sources(tmp_path):
    return (_save_source(tmp_path, "Centipede-2", seed=1), _save_source(tmp_path, "Hopper", seed=2))


class _KilledError(Exception):
    pass


def _kill_at(update):
    def callback(row):
        if row["update"] == update:
            raise _KilledError  # after update - 1 was checkpointed, before this one is

    return callback


def _transfer_run(
    run_dir, sources, total=256, resume=False, weighting="distance", callback=None, target=SMALL
):
    cfg = RunConfig(
        env="Centipede-3", method="turret-transfer", total_timesteps=total, seed=3, num_envs=4,
        run_dir=run_dir, resume=resume, checkpoint_every=1, ppo=TINY_PPO,
    )  # fmt: skip
    model = TransferConfig(
        sources=sources, preset="paper", target=target, weighting=weighting, perf_max_steps=5
    )
    return train(cfg, model, callback)


@pytest.mark.parametrize(
    ("weighting", "target"),
    [("distance", SMALL), ("performance", SMALL), ("distance", SMALL_LEAN)],
    ids=["distance-paper", "performance-paper", "distance-lean"],
)
def test_transfer_logs_p_and_omega_and_resumes_exactly(tmp_path, two_sources, weighting, target):
    full = tmp_path / "full"
    _transfer_run(full, two_sources, weighting=weighting, target=target)
    rows = _rows(full)
    assert [float(r["transfer/p"]) for r in rows] == [0.0, 0.5, 1.0, 1.0]
    first = rows[0]
    omega = [
        float(first[k]) for k in first if k.startswith("transfer/omega_") and "entropy" not in k
    ]
    assert sum(omega) == pytest.approx(1.0)
    assert "transfer/omega_1_Hopper" in first and first["transfer/omega_entropy"] != ""
    # killed after two updates, then resumed: the same metrics, row for row
    part = tmp_path / "part"
    with pytest.raises(_KilledError):
        _transfer_run(part, two_sources, weighting=weighting, callback=_kill_at(3), target=target)
    _transfer_run(part, two_sources, resume=True, weighting=weighting, target=target)
    assert _rows(part) == rows


def test_transfer_cli_and_omega_plot(tmp_path, two_sources, capsys):
    run = tmp_path / "run"
    main([
        "transfer", "--env", "Centipede-3", "--source", two_sources[0], "--source", two_sources[1],
        "--total-timesteps", "128", "--num-envs", "4", "--ppo.steps-per-update", "64",
        "--ppo.num-minibatches", "2", "--model.hidden", "16", "--model.heads", "2",
        "--model.readout-heads", "2", "--model.s-emb-dim", "8", "--model.out-hidden", "12", "10",
        "--omega-distance", "relative", "--omega-temperature", "0.5", "--run-dir", str(run),
        "--preset", "paper",
    ])  # fmt: skip
    assert (run / "model.safetensors").is_file()
    main(["omega", "--run", str(run), "--max-steps", "20"])
    out = capsys.readouterr().out
    assert "mean omega: Centipede-2" in out and (run / "omega.png").read_bytes()[:4] == b"\x89PNG"
    assert "||s_emb - s_emb_i||^2 5/50/95%" in out
    # the weighting flags reached the policy: the run weighs by relative d^2 at tau 0.5
    rec = rollout_omega(run, max_steps=20)
    by_hand = _softmax_of_inverse(rec.sq_dist / rec.sq_dist.mean(1, keepdims=True), 0.5)
    np.testing.assert_allclose(rec.omega, by_hand, rtol=1e-5)


def _softmax_of_inverse(sq_dist, tau, eps=1e-8):
    logits = 1.0 / (tau * (sq_dist + eps))
    w = np.exp(logits - logits.max(1, keepdims=True))
    return w / w.sum(1, keepdims=True)


def test_omega_at_another_temperature_reweighs_the_same_episode(tmp_path, two_sources, capsys):
    run = tmp_path / "run"
    _transfer_run(run, two_sources, total=64)
    paper = rollout_omega(run, max_steps=30)
    sharp = rollout_omega(run, max_steps=30, temperature=0.05)
    # same episode and distances; weights by hand from them, at the run's tau (1) and 0.05
    np.testing.assert_array_equal(paper.sq_dist, sharp.sq_dist)
    assert paper.episode_return == sharp.episode_return and paper.sq_dist.shape[1] == 2
    np.testing.assert_allclose(paper.omega, _softmax_of_inverse(paper.sq_dist, 1.0), rtol=1e-5)
    np.testing.assert_allclose(sharp.omega, _softmax_of_inverse(sharp.sq_dist, 0.05), rtol=1e-4)
    assert np.abs(sharp.omega - paper.omega).max() > 0.01  # the temperature mattered
    main(["omega", "--run", str(run), "--max-steps", "10", "--temperature", "0.05"])
    assert "mean omega at tau 0.05" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["omega", "--run", str(run), "--max-steps", "10", "--temperature", "0"])
    assert e.value.code == 2 and "--temperature must be positive" in capsys.readouterr().err


def test_omega_with_relative_distances_reweighs_the_same_episode(tmp_path, two_sources, capsys):
    run = tmp_path / "run"
    _transfer_run(run, two_sources, total=64)
    paper = rollout_omega(run, max_steps=30)
    rel = rollout_omega(run, max_steps=30, distance="relative")
    np.testing.assert_array_equal(paper.sq_dist, rel.sq_dist)
    assert paper.episode_return == rel.episode_return
    by_hand = _softmax_of_inverse(rel.sq_dist / rel.sq_dist.mean(1, keepdims=True), 1.0)
    np.testing.assert_allclose(rel.omega, by_hand, rtol=1e-5)
    main(["omega", "--run", str(run), "--max-steps", "10", "--distance", "relative"])
    assert "mean omega (relative d^2)" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["omega", "--run", str(run), "--max-steps", "10", "--distance", "cosine"])
    assert e.value.code == 2


def test_transfer_cli_refuses_bad_sources(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["transfer", "--env", "Centipede-3", "--run-dir", str(tmp_path / "r")])
    assert e.value.code == 2 and "at least one source" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(
            [
                "transfer",
                "--env",
                "Centipede-3",
                "--source",
                "NoSuchZoo",
                "--run-dir",
                str(tmp_path / "r"),
            ]
        )
    assert "neither a run directory nor a zoo policy" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_omega_refuses_a_non_transfer_run(tmp_path, capsys):
    src = _save_source(tmp_path, "Centipede-2")
    with pytest.raises(SystemExit):
        main(["omega", "--run", src])
    assert "needs a run of `turret transfer`" in capsys.readouterr().err


def test_train_turret_with_mean_propagation(tmp_path):
    run = tmp_path / "mean"
    main([
        "train", "--env", "Centipede-2", "--method", "turret", "--propagation", "mean",
        "--total-timesteps", "64", "--num-envs", "4", "--ppo.steps-per-update", "64",
        "--ppo.num-minibatches", "2", "--run-dir", str(run),
    ])  # fmt: skip
    text = (run / "config.json").read_text()
    assert '"propagation": "mean"' in text


def test_model_options_are_refused_for_the_mlp(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(
            [
                "train",
                "--env",
                "Hopper",
                "--method",
                "ppo",
                "--propagation",
                "mean",
                "--run-dir",
                str(tmp_path / "x"),
            ]
        )
    assert "does not use them" in capsys.readouterr().err


def test_robots_and_zoo_commands(capsys):
    main(["robots"])
    assert "Centipede-12" in capsys.readouterr().out
    main(["robots", "Centipede-4"])
    out = capsys.readouterr().out
    assert "11 nodes" in out and "body_pitch_1" in out
    main(["robots", "Hopper", "--dot"])
    assert capsys.readouterr().out.startswith('graph "Hopper"')
    main(["zoo", "--all"])
    lines = capsys.readouterr().out.splitlines()
    entries = list_zoo()
    header, rows = lines[0], lines[1 : 1 + len(entries)]
    # one row per entry, each value in its header's column however long the names run
    # (per_joint_local and Centipede-4-snowflake once overran fixed widths)
    decoder_col, steps_end = header.index("decoder"), header.index("steps") + len("steps")
    assert len(rows) == len(entries)
    for e, row in zip(entries, rows, strict=True):
        assert row.startswith(e["name"] + " ")
        decoder = e.get("action_decoder") or ("global" if e.get("preset") else "-")
        assert row[decoder_col:].split()[0] == decoder, row
        assert row[:steps_end].endswith(f"{e['steps']:,}"), row


def test_demo_trains_both_and_reports(tmp_path):
    pj = dataclasses.replace(SMALL, action_decoder="per_joint")
    cfg = DemoConfig(
        target="Centipede-2",
        source=tuple(_save_source(tmp_path, e, pj, seed=i) for i, e in [(1, "Centipede-2")]),
        total_timesteps=2048,
        num_envs=8,
        jumpstart_episodes=2,
        out_dir=tmp_path / "demo",
    )
    # the demo uses the default network, so sources with other widths are refused...
    with pytest.raises(Exception, match="hidden widths"):
        run_demo(cfg)
    # ...and default-width sources work
    wide = dataclasses.replace(pj, **_DEFAULT_WIDTHS)
    big = tuple(
        _save_source(tmp_path, env, cfg=wide, seed=4 + i)
        for i, env in enumerate(["Centipede-2", "Hopper"])
    )
    summary, png, changed = run_demo(dataclasses.replace(cfg, source=big))
    assert set(summary) == {"TURRET transfer (finetune)", "TURRET from scratch"}
    assert all(t["runs"] == 1 and t["steps"] == 2048 for t in summary.values())
    assert png.read_bytes()[:4] == b"\x89PNG" and changed == []
    for run in ("turret-transfer", "turret"):  # the jumpstart is the measured one
        jump = json.loads((cfg.out_dir / run / "jumpstart.json").read_text())
        label = "TURRET from scratch" if run == "turret" else "TURRET transfer (finetune)"
        assert summary[label]["jumpstart_mean"] == pytest.approx(jump["mean"])
        # the curve is the periodic evaluation, and its point at step 0 is the jumpstart
        grid, values = _runs_on_grid([cfg.out_dir / run], 50, None, 1, EVAL_KEY)
        assert grid[0] == 0.0 and values[0, 0] == pytest.approx(jump["mean"])
    # the scratch run is a fresh network at the transfer's initial std (its start's std)
    scratch_init = json.loads((cfg.out_dir / "turret" / "init_from.json").read_text())
    assert scratch_init["parts"] == "std" and scratch_init["copied"] == ["log_std"]
    start = json.loads((cfg.out_dir / "turret-transfer" / "init_from.json").read_text())
    assert scratch_init["source"] == start["source"] == big[0]
    # Rerunning skips the finished runs; after a source is retrained in place, the rerun
    # still reports the run made with the saved copy, and names the changed source.
    again = run_demo(dataclasses.replace(cfg, source=big))
    assert again.summary == summary and again.changed_sources == []
    retrained = Path(big[1]).with_name("retrained")
    retrained.mkdir()
    shutil.copytree(
        _save_source(retrained, "Hopper", wide, seed=9),
        big[1],
        dirs_exist_ok=True,
    )
    stale = run_demo(dataclasses.replace(cfg, source=big))
    assert stale.summary == summary and stale.changed_sources == [big[1]]
    # a demo run saved by an earlier version (before new_robot_std_scale, whose missing key
    # stands for 1) is named with the fix before anything trains, not resumed
    path = cfg.out_dir / "turret-transfer" / "config.json"
    saved = json.loads(path.read_text())
    del saved["compare"]["model"]["new_robot_std_scale"]
    path.write_text(json.dumps(saved))
    metrics = (cfg.out_dir / "turret" / "metrics.csv").read_bytes()
    with pytest.raises(
        ConfigError,
        match=r"(?s)another config.*new_robot_std_scale: 1.0 \(saved\) vs 0.6.*--out\b",
    ):
        run_demo(dataclasses.replace(cfg, source=big))
    assert (cfg.out_dir / "turret" / "metrics.csv").read_bytes() == metrics


def test_demo_sources_given_replace_the_shipped_pair():
    import tyro

    from turret.experiments.demo import DEFAULT_SOURCES, demo_sources

    assert demo_sources(tyro.cli(DemoConfig, args=[])) == DEFAULT_SOURCES
    # an append action would add to a non-empty default: --source must replace it
    given = tyro.cli(DemoConfig, args=["--source", "a", "--source", "b"])
    assert demo_sources(given) == ("a", "b")


def test_demo_runs_take_the_sources_decoder_and_refuse_a_global_one(tmp_path):
    from turret.experiments.demo import demo_runs

    seeds = iter(range(100))

    def sources(decoder, *more):
        cfg = dataclasses.replace(SMALL, action_decoder=decoder)
        made = (_save_source(tmp_path, "Centipede-2", cfg, seed=next(seeds)) for _ in range(2))
        return (*made, *more)

    local = demo_runs(DemoConfig(source=sources("per_joint_local"), out_dir=tmp_path / "d"))
    (transfer_run, transfer_net), (_, scratch_net) = local.values()
    # the scratch run is the control: the target's network, decoder included
    assert transfer_net.target.action_decoder == scratch_net.action_decoder == "per_joint_local"
    assert transfer_run.method == "turret-transfer"
    for bad in (sources("global"), sources("per_joint", *sources("per_joint_local"))):
        with pytest.raises(ConfigError, match="one per-joint action decoder"):
            demo_runs(DemoConfig(source=bad, out_dir=tmp_path / "d"))


_DEFAULT_WIDTHS = {"s_emb_dim": 64, "out_hidden": (64, 64)}


def test_a_transfer_run_can_be_a_source(tmp_path, two_sources):
    from turret.transfer.sources import load_source

    run = tmp_path / "chain"
    _transfer_run(run, two_sources, total=64)
    policy, meta = load_source(str(run))
    assert meta["method"] == "turret-transfer" and type(policy).__name__ == "TurretPolicy"
    assert policy.morphology.name == "Centipede-3"


@pytest.mark.parametrize("decoder", ["per_joint", "per_joint_local"])
def test_transfer_cli_gives_the_target_its_per_joint_sources_decoder(tmp_path, capsys, decoder):
    pj = dataclasses.replace(SMALL, action_decoder=decoder)
    src = _save_source(tmp_path, "Centipede-2", pj, seed=1)
    run = tmp_path / "run"
    main([
        "transfer", "--env", "Centipede-3", "--source", src, "--total-timesteps", "64",
        "--num-envs", "4", "--ppo.steps-per-update", "64", "--ppo.num-minibatches", "2",
        "--model.preset", "paper", "--model.hidden", "16", "--model.heads", "2",
        "--model.readout-heads", "2", "--model.s-emb-dim", "8", "--model.out-hidden", "12", "10",
        "--run-dir", str(run),
    ])  # fmt: skip
    assert f"sources have {decoder} action decoders; so has the target" in capsys.readouterr().out
    model = json.loads((run / "config.json").read_text())["model"]
    assert model["preset"] == "finetune" and model["target"]["action_decoder"] == decoder
    assert json.loads((run / "init_from.json").read_text())["fresh"] == []  # a complete start


def test_transfer_cli_gives_the_target_its_sources_network_and_a_start_that_acts_alike(
    tmp_path, capsys
):
    """`turret transfer --env Hopper --source Hopper`: the zoo's Hopper is a ``paper``
    network and the command's default is ``lean``; without --model.* options the target
    is the source's network, so that the start acts as the source does, and on the source's
    own robot it trains with the adaptive rate (``own_robot_kl``)."""
    import torch
    from test_transfer import _info

    from turret.cli.training import TransferCommand, _target_network_from_sources, transfer_config
    from turret.nn.structured import StructuredConfig
    from turret.persist.config import from_dict
    from turret.transfer.sources import load_source, make_transfer_policy

    src = _save_source(tmp_path, "Centipede-3", SMALL, seed=1)
    source = load_source(src)[0]
    run = tmp_path / "run"
    main([
        "transfer", "--env", "Centipede-3", "--source", src, "--total-timesteps", "64",
        "--num-envs", "4", "--ppo.steps-per-update", "64", "--ppo.num-minibatches", "2",
        "--run-dir", str(run),
    ])  # fmt: skip
    assert "the target network is the sources' (paper preset" in capsys.readouterr().out
    saved = json.loads((run / "config.json").read_text())
    assert from_dict(StructuredConfig, saved["model"]["target"]) == source.cfg == SMALL
    assert saved["run"]["ppo"]["adaptive_kl"] == 0.01  # the source's own robot
    assert json.loads((run / "init_from.json").read_text())["fresh"] == []
    # the start (rebuilt as the run built it) acts exactly as the source
    cfg = _target_network_from_sources(TransferCommand(env="Centipede-3", source=(src,)))
    start = make_transfer_policy(_info("Centipede-3"), transfer_config(cfg)).target
    obs = torch.randn(16, *_info("Centipede-3").obs_shape)
    with torch.no_grad():
        mine, theirs = start.distribution(obs), source.distribution(obs)
    torch.testing.assert_close(mine.mean, theirs.mean, rtol=0, atol=0)
    torch.testing.assert_close(mine.stddev, theirs.stddev, rtol=0, atol=0)
    # --model.* options keep the target's network the user's...
    given = TransferCommand(env="Centipede-3", source=(src,), model=SMALL_LEAN)
    assert _target_network_from_sources(given).model == SMALL_LEAN
    # ...but a decoder left at its preset's (lean: per_joint_local) becomes the sources' one
    # (global here), which lateral mixing and a full start need
    lean = StructuredConfig(preset="lean", **SIZES)
    adopted = _target_network_from_sources(dataclasses.replace(given, model=lean)).model
    assert adopted == dataclasses.replace(lean, action_decoder="global") == SMALL_LEAN
