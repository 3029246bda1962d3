"""Network presets (``lean`` default, ``paper``) and the options they are made of.

Each option must change only what it claims; ``paper`` must still be the network that
trained the zoo; configs and checkpoints written before presets existed must load as
``paper``; a lean policy must save, load and resume exactly; transfer must work from
sources of either preset.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import turret
from turret.algos.loading import load_policy
from turret.algos.policy import EnvInfo
from turret.algos.ppo import TIME_COLUMNS, train
from turret.cli import main
from turret.errors import ConfigError
from turret.experiments.zoo import ZOO_DIR
from turret.nn.structured import (
    PRESETS,
    StructuredConfig,
    adjacency_tensor,
    make_turret_policy,
)
from turret.persist.checkpoint import policy_meta, save_policy
from turret.persist.config import PPOConfig, RunConfig, from_dict, to_dict
from turret.transfer.config import TransferConfig
from turret.transfer.sources import make_transfer_policy

REFERENCE = Path(__file__).parent / "assets" / "paper_reference.safetensors"


def _info(env_id: str) -> EnvInfo:
    m = turret.make(env_id).unwrapped.morphology
    return EnvInfo(env_id, (m.num_nodes, m.feature_dim), m.num_actuators, m)


def _policy(env_id: str, cfg: StructuredConfig, seed: int = 0):
    torch.manual_seed(seed)
    return make_turret_policy(_info(env_id), cfg)


# ------------------------------------------------------------------ config


def test_default_is_lean_and_presets_fill_only_unset_fields():
    assert StructuredConfig() == StructuredConfig(preset="lean")
    lean, paper = StructuredConfig(), StructuredConfig(preset="paper")
    assert (lean.shared_representation, lean.readout_encoder_layers) == (True, 0)
    assert (paper.shared_representation, paper.readout_encoder_layers) == (False, 2)
    assert (lean.action_decoder, paper.action_decoder) == ("per_joint_local", "global")
    # the presets differ in exactly the fields PRESETS names
    diff = {
        f.name
        for f in dataclasses.fields(StructuredConfig)
        if getattr(lean, f.name) != getattr(paper, f.name)
    }
    assert diff == {"preset", *PRESETS["lean"]}
    # an explicit value wins over the preset, in either direction
    mixed = StructuredConfig(preset="paper", readout_encoder_layers=1)
    assert (mixed.shared_representation, mixed.readout_encoder_layers) == (False, 1)
    assert (
        StructuredConfig.from_preset("lean", shared_representation=False).shared_representation
        is False
    )


def test_unknown_preset_and_negative_layers_are_clear_errors():
    with pytest.raises(ConfigError, match=r"unknown preset 'fast'.*lean, paper"):
        StructuredConfig(preset="fast")
    with pytest.raises(ConfigError, match="readout_encoder_layers"):
        StructuredConfig(readout_encoder_layers=-1)


@pytest.mark.parametrize("preset", ["lean", "paper"])
def test_config_round_trips_through_json(preset):
    cfg = StructuredConfig(preset=preset, num_layers=2)
    data = json.loads(json.dumps(to_dict(cfg)))
    assert from_dict(StructuredConfig, data) == cfg == StructuredConfig.from_dict(data)
    transfer = TransferConfig(sources=("Centipede-4",), preset="paper", target=cfg)
    assert from_dict(TransferConfig, json.loads(json.dumps(to_dict(transfer)))) == transfer


def test_configs_saved_before_presets_load_as_paper():
    old = to_dict(StructuredConfig(preset="paper", num_layers=2))
    del old["preset"], old["shared_representation"]
    for cfg in (StructuredConfig.from_dict(old), from_dict(StructuredConfig, old)):
        assert cfg == StructuredConfig(preset="paper", num_layers=2)
    old_transfer = to_dict(TransferConfig(sources=("x",)))
    old_transfer["target"] = old
    assert from_dict(TransferConfig, old_transfer).target.preset == "paper"


def test_a_lean_config_saved_before_the_decoder_option_loads_with_the_global_decoder():
    # every network had the global head until action_decoder existed; lean's default is
    # per_joint_local since, so a missing key must not take today's default
    old = to_dict(StructuredConfig(action_decoder="global", num_layers=2))
    del old["action_decoder"]
    want = StructuredConfig(action_decoder="global", num_layers=2)
    assert StructuredConfig.from_dict(old) == from_dict(StructuredConfig, old) == want
    # a spec or command line that leaves it out means today's default
    assert from_dict(StructuredConfig, old, saved=False).action_decoder == "per_joint_local"


@pytest.mark.parametrize(
    "name", [f"{r}-paper1m" for r in ("Centipede-4", "Centipede-6", "Hopper", "HalfCheetah", "Ant")]
)
def test_zoo_policies_load_as_the_paper_preset(name):
    policy, meta = load_policy(ZOO_DIR / name)
    assert "preset" not in meta["model_config"]  # trained before presets existed
    assert policy.cfg == StructuredConfig(preset="paper")
    assert not policy.shared_representation


# ------------------------------------------------------------------ paper = the network of before


def test_paper_preset_reproduces_the_network_before_presets():
    """Outputs written at commit 38c6c9f by ``tests/assets/make_paper_reference.py``."""
    ref = load_file(REFERENCE)
    for robot in ("Centipede-8", "Hopper"):
        policy = _policy(robot, StructuredConfig(preset="paper"))
        obs = ref[f"{robot}.obs"]
        with torch.no_grad():
            torch.testing.assert_close(
                policy.distribution(obs).mean, ref[f"{robot}.mean"], atol=1e-5, rtol=1e-5
            )
            torch.testing.assert_close(
                policy.value(obs), ref[f"{robot}.value"], atol=1e-5, rtol=1e-5
            )
            torch.testing.assert_close(
                policy.embed(policy.normalize(obs)), ref[f"{robot}.s_emb"], atol=1e-5, rtol=1e-5
            )
    zoo, _ = load_policy(ZOO_DIR / "Centipede-4-paper1m")
    for robot in ("Centipede-4", "Centipede-12"):
        obs, adj = ref[f"zoo4_on_{robot}.obs"], adjacency_tensor(_info(robot).morphology)
        with torch.no_grad():
            mean = zoo.distribution(obs, adjacency=adj).mean
            value = zoo.value(obs, adjacency=adj)
        torch.testing.assert_close(mean, ref[f"zoo4_on_{robot}.mean"], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(value, ref[f"zoo4_on_{robot}.value"], atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------ each option, only what it claims


def test_shared_representation_changes_only_the_critic_G():
    own = _policy("Centipede-4", StructuredConfig(preset="paper"))
    shared = _policy("Centipede-4", StructuredConfig(preset="paper", shared_representation=True))
    assert shared.critic.G is shared.actor.G and shared.shared_representation
    own_keys, shared_keys = set(own.state_dict()), set(shared.state_dict())
    assert shared_keys < own_keys
    assert {k for k in own_keys - shared_keys} == {k for k in own_keys if k.startswith("critic.G.")}
    # parameters are counted once (the optimiser sees each tensor once)
    n_params = sum(p.numel() for p in shared.parameters())
    assert n_params == sum(
        v.numel() for k, v in shared.state_dict().items() if k in dict(shared.named_parameters())
    )
    # The actor is built first from the same seed: identical weights and actions.
    obs = torch.randn(5, *_info("Centipede-4").obs_shape)
    for key, value in shared.state_dict().items():
        if key.startswith(("actor.", "log_std")):
            assert torch.equal(value, own.state_dict()[key]), key
    assert torch.equal(shared.distribution(obs).mean, own.distribution(obs).mean)
    # The value head reads the actor's s_emb ...
    x = shared.normalize(obs)
    by_hand = shared.critic.F_out(shared.actor.G(x, shared.adjacency)).squeeze(-1)
    torch.testing.assert_close(shared.value(obs), by_hand)
    # ... so a value loss alone trains G, and evaluate_actions agrees with the two calls.
    actions = torch.randn(5, own.log_std.numel())
    log_prob, _, value = shared.evaluate_actions(obs, actions)
    value.pow(2).sum().backward()
    assert shared.actor.G.F_in.layers[0].weight.grad.abs().sum() > 0
    assert shared.actor.F_out.layers[0].weight.grad is None
    dist = shared.distribution(obs)
    torch.testing.assert_close(log_prob, dist.log_prob(actions).sum(-1))
    torch.testing.assert_close(value, shared.value(obs))


@pytest.mark.parametrize("layers", [0, 1, 2])
def test_readout_encoder_layers_changes_only_the_readout(layers):
    base = _policy("Centipede-4", StructuredConfig(preset="paper"))
    cfg = StructuredConfig(preset="paper", readout_encoder_layers=layers)
    policy = _policy("Centipede-4", cfg)
    G = policy.actor.G
    assert len(G.F_read.encoder) == layers
    strip = lambda keys: {k for k in keys if ".F_read.encoder." not in k}  # noqa: E731
    assert strip(policy.state_dict()) == strip(base.state_dict())
    assert all(
        policy.state_dict()[k].shape == v.shape
        for k, v in base.state_dict().items()
        if k in strip(policy.state_dict())
    )
    if layers == 0:  # PMA straight on P's output, then the decoder SAB and the linear map
        x = torch.randn(3, *_info("Centipede-4").obs_shape)
        H = G.node_embeddings(x, policy.adjacency)
        by_hand = G.F_read.lin(G.F_read.decoder[0](G.F_read.pma(H))).mean(1)
        torch.testing.assert_close(G(x, policy.adjacency), by_hand)


# ------------------------------------------------------------------ lean: save, load, resume


def _tiny_turret(run_dir: Path, **kw) -> RunConfig:
    args = dict(
        env="Centipede-4", method="turret", total_timesteps=4 * 128, num_envs=2, seed=2,
        checkpoint_every=1, run_dir=run_dir,
        ppo=PPOConfig(steps_per_update=128, num_minibatches=2, update_epochs=2),
    )  # fmt: skip
    args.update(kw)
    return RunConfig(**args)


def _rows(run_dir: Path) -> list[dict[str, str]]:
    import csv

    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


class _KilledError(Exception):
    pass


def train_killed_and_resumed(tmp_path: Path, make_run, model, kill_at: int = 3):
    """Trains ``make_run(tmp_path / "full")`` straight through, and ``tmp_path / "killed"``
    killed after update ``kill_at`` and resumed; returns the uninterrupted ``TrainResult``."""
    full = train(make_run(tmp_path / "full"), model)

    def die(row):
        if row["update"] == kill_at:
            raise _KilledError

    with pytest.raises(_KilledError):
        train(make_run(tmp_path / "killed"), model, callback=die)
    train(make_run(tmp_path / "killed", resume=True), model)
    return full


def test_lean_policy_saves_loads_and_resumes_exactly(tmp_path):
    lean = StructuredConfig(hidden=16, heads=2, readout_heads=2, s_emb_dim=8, out_hidden=(8,))
    full = train_killed_and_resumed(tmp_path, _tiny_turret, lean)
    assert _rows(tmp_path / "killed") == _rows(tmp_path / "full")
    loaded, meta = load_policy(tmp_path / "killed")
    assert meta["model_config"]["preset"] == "lean" and loaded.shared_representation
    obs = torch.randn(4, *_info("Centipede-4").obs_shape)
    with torch.no_grad():
        assert torch.equal(loaded.distribution(obs).mean, full.policy.eval().distribution(obs).mean)
        assert torch.equal(loaded.value(obs), full.policy.value(obs))


# ------------------------------------------------------------------ transfer across presets

SIZES = {"hidden": 16, "heads": 2, "readout_heads": 2, "s_emb_dim": 8, "out_hidden": (12, 10)}


def _source(tmp_path: Path, env_id: str, preset: str, seed: int, **kw) -> str:
    cfg = StructuredConfig(preset=preset, **{**SIZES, **kw})
    policy = _policy(env_id, cfg, seed)
    policy.obs_normalizer.update(torch.randn(30, *_info(env_id).obs_shape) * (seed + 1))
    path = tmp_path / f"{env_id}_{preset}_{seed}"
    path.mkdir()
    save_policy(path / "model", policy, policy_meta("turret", cfg, _info(env_id), "graph"))
    return str(path)


@pytest.mark.parametrize("decoder", ["global", "per_joint_local"])  # the presets' own ones
@pytest.mark.parametrize("target_preset", ["lean", "paper"])
def test_transfer_from_sources_of_either_preset(tmp_path, target_preset, decoder):
    sources = (
        _source(tmp_path, "Centipede-4", "paper", 1, action_decoder=decoder),
        _source(tmp_path, "Hopper", "lean", 2, action_decoder=decoder),
    )
    target = StructuredConfig(preset=target_preset, action_decoder=decoder, **SIZES)
    cfg = TransferConfig(sources=sources, target=target)
    torch.manual_seed(0)
    policy = make_transfer_policy(_info("Centipede-6"), cfg)
    policy.set_training_progress(0.1)
    obs = torch.randn(5, *_info("Centipede-6").obs_shape)
    embs, _, critic_z = policy.source_outputs(obs)
    lean_src = policy.sources[1]
    x = lean_src.normalize(obs)
    s_emb = lean_src.actor.embed(x, policy.target.adjacency)
    torch.testing.assert_close(embs[1], s_emb)
    for j, z in enumerate(lean_src.critic.hidden_preactivations(s_emb)):
        torch.testing.assert_close(critic_z[j][1], z)  # its value head reads its one G
    mean, value, _ = policy.mixed_outputs(obs)
    assert mean.shape == (5, policy.target.log_std.numel()) and torch.isfinite(value).all()
    policy.p.fill_(1.0)  # mixing at p = 1 is exactly the target
    torch.testing.assert_close(policy.distribution(obs).mean, policy.target.distribution(obs).mean)
    torch.testing.assert_close(policy.value(obs), policy.target.value(obs))


def test_transfer_from_a_source_of_other_head_widths_names_the_mismatch(tmp_path):
    from turret.errors import CheckpointError

    src = _source(tmp_path, "Centipede-4", "lean", 1, out_hidden=(12,))
    cfg = TransferConfig(sources=(src,), target=StructuredConfig(preset="paper", **SIZES))
    with pytest.raises(CheckpointError, match=r"hidden widths \(12,\) != target's \(12, 10\)"):
        make_transfer_policy(_info("Centipede-6"), cfg)


# ------------------------------------------------------------------ CLI


def _cli_args(run_dir: Path, *extra: str) -> list[str]:
    return ["train", "--env", "Centipede-4", "--method", "turret", "--total-timesteps", "256",
            "--seed", "3", "--run-dir", str(run_dir), "--num-envs", "2",
            "--ppo.steps-per-update", "128", "--ppo.num-minibatches", "2",
            "--ppo.update-epochs", "1", "--model.hidden", "16", "--model.heads", "2",
            "--model.readout-heads", "2", *extra]  # fmt: skip


def test_cli_preset_is_recorded_and_an_older_run_resumes_as_paper(tmp_path, capsys):
    run = tmp_path / "paper"
    main(_cli_args(run, "--model.preset", "paper", "--model.readout-encoder-layers", "1"))
    saved = json.loads((run / "config.json").read_text())
    assert saved["model"]["preset"] == "paper"
    assert saved["model"]["readout_encoder_layers"] == 1
    assert saved["model"]["shared_representation"] is False
    # Make it look like a run of before the presets: no preset fields in its config.
    for part in (saved["model"], saved["compare"]["model"]):
        del part["preset"], part["shared_representation"]
    (run / "config.json").write_text(json.dumps(saved))
    before = _rows(run)
    main(
        _cli_args(run, "--resume", "--model.preset", "paper", "--model.readout-encoder-layers", "1")
    )
    assert _rows(run) == before
    with pytest.raises(SystemExit):  # the default preset is a different network
        main(_cli_args(run, "--resume", "--model.readout-encoder-layers", "1"))
    err = capsys.readouterr().err
    assert "model.preset: 'paper' (saved) vs 'lean' (given)" in err
    assert "model.shared_representation: False (saved) vs True (given)" in err


def test_a_lean_run_from_before_the_decoder_option_resumes_with_the_global_decoder(
    tmp_path, capsys
):
    run = tmp_path / "lean"
    main(_cli_args(run, "--model.action-decoder", "global"))
    saved = json.loads((run / "config.json").read_text())
    for part in (saved["model"], saved["compare"]["model"]):  # as a run from before the option
        del part["action_decoder"]
    (run / "config.json").write_text(json.dumps(saved))
    before = _rows(run)
    main(_cli_args(run, "--resume", "--model.action-decoder", "global"))
    assert _rows(run) == before
    with pytest.raises(SystemExit):  # today's lean default is another network
        main(_cli_args(run, "--resume"))
    err = capsys.readouterr().err
    assert "model.action_decoder: 'global' (saved) vs 'per_joint_local' (given)" in err


def test_adaptive_kl_schedule_follows_the_kl_and_resumes_exactly(tmp_path):
    """With a KL target far below what the steps give, the rate falls by 1.5 per minibatch
    toward its floor; far above, it stays at --ppo.learning-rate (never annealed); a killed
    run resumes with the rate where it was."""
    import dataclasses

    from turret.algos.mlp_policy import MLPConfig

    tiny = _tiny_turret(tmp_path / "x").ppo
    for target in (1e-9, 10.0):
        ppo = dataclasses.replace(tiny, adaptive_kl=target)
        run = lambda d, ppo=ppo, **kw: _tiny_turret(  # noqa: E731
            d, method="ppo", ppo=ppo, **kw
        )
        root = tmp_path / str(target)
        train_killed_and_resumed(root, run, MLPConfig())
        rows = _rows(root / "killed")
        assert rows == _rows(root / "full")
        rates = [float(r["charts/learning_rate"]) for r in rows]
        if target > 1:  # no step comes near a KL of 20: the configured rate throughout
            assert rates == [3e-4] * 4
        else:  # every step's KL is above 2e-9 but the first of an update's (about 0)
            assert all(b < a / 1.5 for a, b in zip([3e-4, *rates], rates, strict=False))
            assert 3e-7 <= rates[-1] < 1e-5


def test_lr_warmup_ramps_the_logged_rate_and_refuses_adaptive_kl(tmp_path):
    """Update k of a 4-update run with --ppo.lr-warmup 2 trains at min(1, (k+1)/2) times
    the annealed rate; warm-up and the adaptive schedule together are refused."""
    import dataclasses

    from turret.algos.mlp_policy import MLPConfig
    from turret.algos.ppo import train
    from turret.errors import ConfigError

    cfg = _tiny_turret(tmp_path / "w", method="ppo")
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, lr_warmup=2))
    train(cfg, MLPConfig())
    rates = [float(r["charts/learning_rate"]) for r in _rows(tmp_path / "w")]
    assert rates == pytest.approx([3e-4 * 0.5, 3e-4 * 0.75, 3e-4 * 0.5, 3e-4 * 0.25])
    bad = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, adaptive_kl=0.01))
    with pytest.raises(ConfigError, match="two learning-rate schedules"):
        train(dataclasses.replace(bad, run_dir=tmp_path / "b"), MLPConfig())
