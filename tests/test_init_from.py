"""``--init-from``: a structured policy starts from a trained one's weights where they fit."""

from __future__ import annotations

import json

import pytest
import torch

import turret
from turret.algos.loading import load_policy
from turret.algos.policy import EnvInfo
from turret.errors import CheckpointError, ConfigError
from turret.experiments.zoo import ZOO_DIR
from turret.nn.structured import StructuredConfig, adjacency_tensor, make_turret_policy
from turret.persist.checkpoint import policy_meta, save_policy
from turret.persist.config import RunConfig, validate


def _info(env_id: str) -> EnvInfo:
    m = turret.make(env_id).unwrapped.morphology
    return EnvInfo(env_id, (m.num_nodes, m.feature_dim), m.num_actuators, m)


def _fresh(env_id: str, cfg: StructuredConfig, seed: int = 5):
    torch.manual_seed(seed)
    return make_turret_policy(_info(env_id), cfg)


def test_the_same_robot_and_network_copies_everything_and_acts_like_the_source():
    source, _ = load_policy(ZOO_DIR / "Centipede-4-paper1m")
    target = _fresh("Centipede-4", StructuredConfig(preset="paper"))
    report = target.initialise_from(source)
    assert report["fresh"] == [] and report["log_std"] == "copied"
    assert set(report["copied"]) == set(target.state_dict())
    obs = torch.randn(4, *_info("Centipede-4").obs_shape)
    with torch.no_grad():
        a, b = target.distribution(obs), source.distribution(obs)
        assert torch.equal(a.mean, b.mean) and torch.equal(a.stddev, b.stddev)
        assert torch.equal(target.value(obs), source.value(obs))


def test_another_robot_gets_G_and_hidden_layers_and_a_fresh_output_layer():
    source, _ = load_policy(ZOO_DIR / "Centipede-4-paper1m")  # paper: actor and critic own a G each
    target = _fresh("Centipede-12", StructuredConfig())  # lean: one shared G
    before = {k: v.clone() for k, v in target.state_dict().items()}
    report = target.initialise_from(source)
    src = source.state_dict()
    out = "actor.F_out.layers.2"
    assert set(report["fresh"]) == {f"{out}.weight", f"{out}.bias"}
    for key in report["fresh"]:
        assert torch.equal(target.state_dict()[key], before[key])
    for key in (
        "actor.G.P.layers.0.lin.weight",
        "critic.F_out.layers.0.weight",
        "obs_normalizer.mean",
    ):
        assert torch.equal(target.state_dict()[key], src[key]), key
    torch.testing.assert_close(
        target.log_std, torch.full((34,), float(source.log_std.detach().mean()))
    )
    assert "source mean" in report["log_std"]


def test_a_shared_G_source_fills_both_Gs_of_a_paper_target():
    source = _fresh("Hopper", StructuredConfig(preset="paper", shared_representation=True), seed=1)
    target = _fresh("Hopper", StructuredConfig(preset="paper"), seed=2)
    report = target.initialise_from(source)
    assert report["fresh"] == []
    for key, value in target.state_dict().items():
        if key.startswith("critic.G."):
            assert torch.equal(value, source.state_dict()["actor.G." + key[len("critic.G.") :]])


def test_a_per_joint_network_starts_on_a_bigger_robot_as_its_source():
    """Zero-shot = jumpstart: the initialised target acts exactly as the source on its graph."""
    cfg = StructuredConfig(action_decoder="per_joint")
    source = _fresh("Centipede-4", cfg, seed=1)
    source.obs_normalizer.update(torch.randn(40, *_info("Centipede-4").obs_shape) * 3)
    target = _fresh("Centipede-12", cfg, seed=2)
    report = target.initialise_from(source)
    assert report["fresh"] == []
    obs = torch.randn(3, *_info("Centipede-12").obs_shape)
    adj12 = adjacency_tensor(_info("Centipede-12").morphology)
    with torch.no_grad():
        torch.testing.assert_close(
            target.action_mean(obs), source.action_mean(obs, adjacency=adj12)
        )


def test_nothing_fits_or_no_structured_source_is_a_clear_error():
    source = _fresh("Hopper", StructuredConfig(hidden=32, s_emb_dim=32, out_hidden=(32,)))
    target = _fresh("Hopper", StructuredConfig())
    with pytest.raises(CheckpointError, match="no weight of the source fits"):
        target.initialise_from(source)
    with pytest.raises(CheckpointError, match="needs a structured policy"):
        target.initialise_from(torch.nn.Linear(2, 2))


def _cli(run_dir, *extra):
    return ["train", "--env", "Centipede-4", "--method", "turret", "--total-timesteps", "128",
            "--num-envs", "2", "--ppo.steps-per-update", "128", "--ppo.num-minibatches", "2",
            "--ppo.update-epochs", "1", "--run-dir", str(run_dir), *extra]  # fmt: skip


def _saved_source(tmp_path):
    """A fresh default structured Centipede-4 policy saved as ``tmp_path/src``."""
    src = tmp_path / "src"
    src.mkdir()
    save_policy(
        src / "model",
        _fresh("Centipede-4", StructuredConfig()),
        policy_meta("turret", StructuredConfig(), _info("Centipede-4"), "graph"),
    )
    return src


def test_cli_init_from_writes_its_report_and_refuses_the_mlp(tmp_path, capsys):
    from turret.cli import main

    src = _saved_source(tmp_path)
    main(_cli(tmp_path / "run", "--init-from", str(src)))
    report = json.loads((tmp_path / "run" / "init_from.json").read_text())
    assert report["source"] == str(src) and report["source_env"] == "Centipede-4"
    assert report["fresh"] == [] and "actor.G.F_in.layers.0.weight" in report["copied"]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["run"]["init_from"] == str(
        src
    )
    with pytest.raises(SystemExit):
        main(["train", "--env", "Hopper", "--method", "ppo", "--total-timesteps", "64",
              "--run-dir", str(tmp_path / "mlp"), "--init-from", str(src)])  # fmt: skip
    assert "cannot start from another policy's weights" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(_cli(tmp_path / "missing", "--init-from", "no-such-policy"))
    assert "neither a run directory nor a zoo policy" in capsys.readouterr().err
    assert not (tmp_path / "missing").exists()  # a bad source creates nothing


class _KilledError(Exception):
    pass


def test_a_fine_tuned_run_resumes_exactly(tmp_path):
    from test_presets import _rows, _tiny_turret  # same folder (rootdir on sys.path)

    from turret.algos.ppo import train

    small = StructuredConfig(hidden=16, heads=2, readout_heads=2, s_emb_dim=8, out_hidden=(8,))
    src = tmp_path / "src"
    src.mkdir()
    save_policy(
        src / "model",
        _fresh("Centipede-4", small),
        policy_meta("turret", small, _info("Centipede-4"), "graph"),
    )
    train(_tiny_turret(tmp_path / "full", init_from=str(src)), small)

    def die(row):
        if row["update"] == 3:
            raise _KilledError

    with pytest.raises(_KilledError):
        train(_tiny_turret(tmp_path / "killed", init_from=str(src)), small, callback=die)
    # resuming loads the checkpoint (update 2) over the initialised weights
    train(_tiny_turret(tmp_path / "killed", init_from=str(src), resume=True), small)
    assert _rows(tmp_path / "killed") == _rows(tmp_path / "full")


def test_init_std_scale_multiplies_the_started_std_and_needs_a_start(tmp_path, capsys):
    import math

    from turret.algos.run_setup import scale_start_std
    from turret.cli import main

    source, _ = load_policy(ZOO_DIR / "Centipede-6-pjl2m-tkl")
    target = _fresh("Centipede-8", StructuredConfig(action_decoder="per_joint_local"))
    target.initialise_from(source)
    before = target.log_std.detach().clone()
    note = scale_start_std(target, 0.6)
    assert torch.allclose(target.log_std, before + math.log(0.6))
    assert note == f"x0.6: mean std {float(before.exp().mean()) * 0.6:.3f}"

    src = _saved_source(tmp_path)  # a fresh network's std is 1
    main(_cli(tmp_path / "run", "--init-from", str(src), "--init-std-scale", "0.5"))
    report = json.loads((tmp_path / "run" / "init_from.json").read_text())
    assert report["std_scale"] == "x0.5: mean std 0.500"
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["run"]
    assert saved["init_std_scale"] == 0.5
    with pytest.raises(SystemExit):
        main(_cli(tmp_path / "no-start", "--init-std-scale", "0.5"))
    assert "this run starts from none: add --init-from" in capsys.readouterr().err
    assert not (tmp_path / "no-start").exists()
    with pytest.raises(SystemExit):
        main(_cli(tmp_path / "bad", "--init-from", str(src), "--init-std-scale", "0"))
    assert "--init-std-scale must be positive" in capsys.readouterr().err


def test_init_parts_G_copies_the_representation_and_leaves_both_heads_fresh():
    """Walker2d from Hopper with ``--init-parts G``: the same ``s_emb`` as the source on the
    target's graph, the heads exactly as a fresh network made them, the source's mean std."""
    cfg = StructuredConfig(action_decoder="per_joint_local")
    source = _fresh("Hopper", cfg, seed=1)
    source.obs_normalizer.update(torch.randn(40, *_info("Hopper").obs_shape) * 3)
    with torch.no_grad():
        source.log_std.fill_(-1.2)
    target = _fresh("Walker2d", cfg, seed=2)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    report = target.initialise_from(source, parts="G")
    assert report["parts"] == "G"
    heads = {k for k in before if k.startswith(("actor.F_out.", "critic.F_out."))}
    assert heads and set(report["fresh"]) == heads
    for key in heads:
        assert torch.equal(target.state_dict()[key], before[key]), key
    assert set(report["copied"]) == set(before) - heads
    obs = torch.randn(3, *_info("Walker2d").obs_shape)
    adj = adjacency_tensor(_info("Walker2d").morphology)
    with torch.no_grad():
        torch.testing.assert_close(
            target.embed(target.normalize(obs)), source.embed(source.normalize(obs), adjacency=adj)
        )
    torch.testing.assert_close(target.log_std, torch.full((6,), -1.2))
    # "all" on the same pair copies the per-joint heads too
    assert _fresh("Walker2d", cfg, seed=2).initialise_from(source)["fresh"] == []
    with pytest.raises(ValueError, match="parts must be one of"):
        target.initialise_from(source, parts="heads")


def test_init_parts_std_copies_only_the_log_std_onto_a_fresh_network():
    """Scratch's control of a transfer to another robot: every weight and the normaliser as a
    fresh network made them, the std the start would have (the source's mean x the scale)."""
    cfg = StructuredConfig(action_decoder="per_joint_local")
    source = _fresh("Hopper", cfg, seed=1)
    source.obs_normalizer.update(torch.randn(40, *_info("Hopper").obs_shape) * 3)
    with torch.no_grad():
        source.log_std.copy_(torch.tensor([-1.0, -1.3, -1.6]))
    target = _fresh("Walker2d", cfg, seed=2)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    report = target.initialise_from(source, parts="std")
    assert report["parts"] == "std" and report["copied"] == ["log_std"]
    assert set(report["fresh"]) == set(before) - {"log_std"}
    for key in report["fresh"]:
        assert torch.equal(target.state_dict()[key], before[key]), key
    torch.testing.assert_close(target.log_std, torch.full((6,), -1.3))


def test_cli_init_parts_std_starts_fresh_at_the_scaled_std(tmp_path):
    from turret.cli import main

    src = _saved_source(tmp_path)
    source, _ = load_policy(src)
    run = tmp_path / "run"
    main(_cli(run, "--init-from", str(src), "--init-parts", "std", "--init-std-scale", "0.5"))
    report = json.loads((run / "init_from.json").read_text())
    assert report["parts"] == "std" and report["copied"] == ["log_std"]
    config = json.loads((run / "config.json").read_text())["run"]
    assert config["init_parts"] == "std" and config["init_std_scale"] == 0.5
    std = float((source.log_std.detach().exp() * 0.5).mean())
    assert report["std_scale"] == f"x0.5: mean std {std:.3f}"


def test_cli_init_parts_is_recorded_and_needs_a_start(tmp_path, capsys):
    from turret.cli import main

    src = _saved_source(tmp_path)
    main(_cli(tmp_path / "run", "--init-from", str(src), "--init-parts", "G"))
    report = json.loads((tmp_path / "run" / "init_from.json").read_text())
    assert report["parts"] == "G" and "actor.F_out.layers.0.weight" in report["fresh"]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["run"]["init_parts"] == "G"
    with pytest.raises(SystemExit):
        main(_cli(tmp_path / "no-start", "--init-parts", "G"))
    assert "this run starts from none: add --init-from" in capsys.readouterr().err
    assert not (tmp_path / "no-start").exists()
    with pytest.raises(ConfigError, match="--init-parts must be all, actor, G or std, got 'heads'"):
        validate(RunConfig(init_from=str(src), init_parts="heads"))  # a spec's typo


def test_init_parts_G_on_a_baseline_names_the_method():
    import types

    from turret.algos.policy import get_method
    from turret.algos.run_setup import initialise_policy

    nervenet_like = types.SimpleNamespace(initialise_from=lambda source: {})
    with pytest.raises(ConfigError, match=r"only the structured network .* 'nervenet' takes"):
        initialise_policy(nervenet_like, get_method("nervenet"), "Hopper", parts="G")


def test_the_cli_choices_of_init_parts_are_the_copy_modes():
    import typing

    from turret.nn.init_from import INIT_PARTS
    from turret.persist.config import InitParts

    assert set(typing.get_args(InitParts)) == set(INIT_PARTS)
