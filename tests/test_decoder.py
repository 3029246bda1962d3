"""The per-joint action decoders (``action_decoder="per_joint"`` and ``"per_joint_local"``):
any graph gets actions."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_nn_structured import F_DIM, make_policy, random_tree  # same folder (rootdir on sys.path)

import turret
from turret.algos.loading import load_policy
from turret.algos.policy import EnvInfo
from turret.algos.ppo import train
from turret.errors import CheckpointError
from turret.nn.structured import StructuredConfig, adjacency_tensor, make_turret_policy
from turret.persist.checkpoint import policy_meta, save_policy
from turret.persist.config import PPOConfig, RunConfig
from turret.transfer.config import TransferConfig
from turret.transfer.policy import TransferPolicy
from turret.transfer.sources import make_transfer_policy

PER_JOINT = StructuredConfig(action_decoder="per_joint")
LOCAL = StructuredConfig(action_decoder="per_joint_local")
SMALL = StructuredConfig(
    action_decoder="per_joint", hidden=16, heads=2, readout_heads=2, s_emb_dim=8,
    out_hidden=(12, 10),
)  # fmt: skip
SMALL_LOCAL = dataclasses.replace(SMALL, action_decoder="per_joint_local")


def _info(env_id: str) -> EnvInfo:
    m = turret.make(env_id).unwrapped.morphology
    return EnvInfo(env_id, (m.num_nodes, m.feature_dim), m.num_actuators, m)


@pytest.mark.parametrize("preset", ["lean", "paper"])
def test_each_action_is_the_shared_head_on_its_joint_node(preset):
    policy = make_policy(
        random_tree(7, seed=1), StructuredConfig(preset=preset, action_decoder="per_joint")
    )
    net = policy.actor
    assert net.F_out.layers[0].in_features == 64 + 64 and net.F_out.layers[-1].out_features == 1
    x = torch.randn(3, 7, F_DIM)
    H = net.G.node_embeddings(x, policy.adjacency)
    s_emb = net.G.F_read(H)
    by_hand = torch.stack(
        [net.F_out(torch.cat([H[:, a + 1], s_emb], -1)).squeeze(-1) for a in range(6)], -1
    )
    torch.testing.assert_close(policy.action_mean(x), by_hand)
    assert policy.distribution(x).mean.shape == (3, 6)


@pytest.mark.parametrize("preset", ["lean", "paper"])
def test_the_local_head_reads_its_joint_node_alone(preset):
    policy = make_policy(
        random_tree(7, seed=1), StructuredConfig(preset=preset, action_decoder="per_joint_local")
    )
    net = policy.actor
    assert net.F_out.layers[0].in_features == 64 and net.F_out.layers[-1].out_features == 1
    x = torch.randn(3, 7, F_DIM)
    H = net.G.node_embeddings(x, policy.adjacency)
    by_hand = torch.stack([net.F_out(H[:, a + 1]).squeeze(-1) for a in range(6)], -1)
    torch.testing.assert_close(policy.action_mean(x), by_hand)
    # F_read (s_emb) plays no part in the actions: scrambling it changes none of them
    with torch.no_grad():
        for w in net.G.F_read.parameters():
            w.add_(torch.randn_like(w))
    torch.testing.assert_close(policy.action_mean(x), by_hand)


def _chain(n: int) -> torch.Tensor:
    """Bool ``[n, n]`` adjacency of the path 0 - 1 - ... - n-1, with self loops."""
    i = torch.arange(n)
    return (i[:, None] - i[None, :]).abs() <= 1


@pytest.mark.parametrize("decoder", ["per_joint", "per_joint_local"])
def test_the_local_head_sees_only_its_K_hop_neighbourhood(decoder):
    cfg = StructuredConfig(action_decoder=decoder)  # K = cfg.num_layers = 3
    policy = make_policy(random_tree(10, seed=4), cfg)
    adj = _chain(10)
    x = torch.randn(2, 10, F_DIM)
    far = x.clone()
    far[:, 9] += 3.0  # node 9 is 8 hops from node 1 (actuator 0), 1 hop from node 8
    with torch.no_grad():
        before, after = policy.action_mean(x, adj), policy.action_mean(far, adj)
    assert not torch.allclose(before[:, 7], after[:, 7])  # actuator 7 (node 8) sees node 9
    near = before[:, : 9 - cfg.num_layers - 1]  # actuators of nodes 1 .. 5: > K hops away
    if decoder == "per_joint_local":
        torch.testing.assert_close(after[:, : near.shape[1]], near)
    else:  # the global s_emb carries node 9 to every joint
        assert not torch.allclose(after[:, 0], before[:, 0])


@pytest.mark.parametrize("cfg", [PER_JOINT, LOCAL], ids=["per_joint", "local"])
def test_actions_follow_any_reordering_of_the_joints(cfg):
    m = random_tree(9, seed=2)
    policy = make_policy(m, cfg)
    x, adj = torch.randn(4, 9, F_DIM), adjacency_tensor(m)
    perm = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.randperm(8)])  # root stays
    xp, adjp = x[:, perm], adj[perm][:, perm]
    torch.testing.assert_close(
        policy.action_mean(xp, adjacency=adjp),
        policy.action_mean(x, adjacency=adj)[:, perm[1:] - 1],
        atol=1e-5, rtol=1e-5,
    )  # fmt: skip


@pytest.mark.parametrize("cfg", [PER_JOINT, LOCAL], ids=["per_joint", "local"])
@pytest.mark.parametrize("extra", [1, 6])
def test_padded_nodes_change_no_real_joints_action(extra, cfg):
    m = random_tree(6, seed=3)
    policy = make_policy(m, cfg)
    x, adj = torch.randn(2, 6, F_DIM), adjacency_tensor(m)
    M = 6 + extra
    x_pad = torch.cat([x, 30 * torch.randn(2, extra, F_DIM)], 1)
    adj_pad = torch.ones(M, M, dtype=torch.bool)  # padded rows may hold anything
    adj_pad[:6, :6] = adj
    mask = torch.arange(M) < 6
    out = policy.action_mean(x_pad, adjacency=adj_pad, node_mask=mask)
    assert out.shape == (2, M - 1)
    torch.testing.assert_close(out[:, :5], policy.action_mean(x), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("cfg", [PER_JOINT, LOCAL], ids=["per_joint", "local"])
def test_a_centipede4_network_drives_centipede12(cfg):
    policy = make_turret_policy(_info("Centipede-4"), cfg)
    env12 = turret.make("Centipede-12")
    obs, _ = env12.reset(seed=0)
    adj12 = adjacency_tensor(env12.unwrapped.morphology)
    with torch.no_grad():
        mean = policy.action_mean(torch.from_numpy(obs)[None], adjacency=adj12)
    assert mean.shape == (1, env12.action_space.shape[0]) == (1, 34)
    assert torch.isfinite(mean).all()
    env12.step(mean[0].clamp(-1, 1).numpy())  # a valid action for the bigger robot
    with pytest.raises(ValueError, match=r"34 joints.*action_mean"):
        policy.distribution(torch.from_numpy(obs)[None], adjacency=adj12)
    # the paper's global decoder cannot: its output width is its own robot's
    paper = make_turret_policy(_info("Centipede-4"), StructuredConfig(preset="paper"))
    assert paper.action_mean(torch.from_numpy(obs)[None], adjacency=adj12).shape == (1, 10)


# ------------------------------------------------------------------ transfer, joint by joint


def _source(tmp_path, env_id: str, cfg: StructuredConfig, seed: int) -> str:
    torch.manual_seed(seed)
    policy = make_turret_policy(_info(env_id), cfg)
    policy.obs_normalizer.update(torch.randn(30, *_info(env_id).obs_shape) * (seed + 1))
    path = tmp_path / f"{env_id}_{seed}"
    path.mkdir()
    save_policy(path / "model", policy, policy_meta("turret", cfg, _info(env_id), "graph"))
    return str(path)


@pytest.mark.parametrize("cfg", [SMALL, SMALL_LOCAL], ids=["per_joint", "local"])
def test_transfer_mixes_a_per_joint_head_joint_by_joint(tmp_path, cfg):
    sources = (
        _source(tmp_path, "Centipede-4", cfg, 1),
        _source(tmp_path, "Centipede-6", cfg, 2),
    )
    torch.manual_seed(0)
    policy: TransferPolicy = make_transfer_policy(
        _info("Centipede-5"), TransferConfig(sources=sources, preset="paper", target=cfg)
    )
    policy.set_training_progress(0.2)
    p = float(policy.p)
    assert 0 < p < 1
    obs = torch.randn(5, *_info("Centipede-5").obs_shape)
    embs, actor_z, _ = policy.source_outputs(obs)
    A = policy.target.log_std.numel()
    assert actor_z[0].shape == (2, 5, A, 12)  # [S, B, joints of the target, H_0]
    # by hand: every joint's first hidden layer mixed with the same state's omega
    x = policy.target.normalize(obs)
    s_emb, head_in = policy.target.actor.features(x, policy.graph)
    omega = policy._omega(s_emb, embs)
    layers, act = policy.target.actor.F_out.layers, torch.tanh
    h = head_in
    for j, layer in enumerate(layers[:-1]):
        z = layer(h)
        z = p * z + (1 - p) * (omega.T[:, :, None, None] * actor_z[j]).sum(0)
        h = act(z)
    by_hand = layers[-1](h).squeeze(-1)
    mean, _, _ = policy.mixed_outputs(obs)
    torch.testing.assert_close(mean, by_hand)
    # the rollout cache round-trips the per-joint pre-activations
    actions = torch.randn(5, A)
    aux = policy.rollout_aux(obs)
    for a, b in zip(
        policy.evaluate_actions(obs, actions, aux),
        policy.evaluate_actions(obs, actions),
        strict=True,
    ):
        torch.testing.assert_close(a, b)
    policy.p.fill_(1.0)
    torch.testing.assert_close(policy.distribution(obs).mean, policy.target.distribution(obs).mean)


def test_per_joint_and_global_heads_cannot_be_mixed(tmp_path):
    src = _source(tmp_path, "Centipede-4", SMALL, 1)
    global_target = StructuredConfig(
        hidden=16, heads=2, readout_heads=2, s_emb_dim=8, out_hidden=(12, 10),
        action_decoder="global",
    )  # fmt: skip
    with pytest.raises(CheckpointError, match="action decoder 'per_joint' != target's 'global'"):
        make_transfer_policy(
            _info("Centipede-5"),
            TransferConfig(sources=(src,), preset="paper", target=global_target),
        )


def test_a_global_source_and_the_default_target_name_the_decoder_and_the_fix(tmp_path):
    # a Python user's TransferConfig keeps the default (per_joint_local) target, while the
    # zoo's 1M-step sources have the global head: the error says which field to set
    src = _source(tmp_path, "Centipede-4", StructuredConfig(action_decoder="global"), 1)
    with pytest.raises(CheckpointError, match=r"'global' != target's 'per_joint_local'.*"
                       r"TransferConfig\.target"):  # fmt: skip
        make_transfer_policy(_info("Centipede-5"), TransferConfig(sources=(src,), preset="paper"))
    fixed = TransferConfig(
        sources=(src,), preset="paper", target=StructuredConfig(action_decoder="global")
    )
    assert not make_transfer_policy(_info("Centipede-5"), fixed).target.actor.per_joint


def test_trains_and_reloads(tmp_path):
    cfg = RunConfig(
        env="Centipede-4", method="turret", total_timesteps=256, num_envs=2, seed=1,
        run_dir=tmp_path / "run", ppo=PPOConfig(steps_per_update=128, num_minibatches=2, update_epochs=2),
    )  # fmt: skip
    result = train(cfg, SMALL)
    assert all(abs(r["losses/approx_kl"]) < 1.0 for r in result.metrics)
    loaded, meta = load_policy(tmp_path / "run")
    assert meta["model_config"]["action_decoder"] == "per_joint" and loaded.actor.per_joint
    obs = torch.randn(3, *_info("Centipede-4").obs_shape)
    with torch.no_grad():
        assert torch.equal(loaded.action_mean(obs), result.policy.eval().action_mean(obs))


def test_mix_output_mixes_the_action_means_joint_by_joint(tmp_path):
    sources = (
        _source(tmp_path, "Centipede-4", SMALL, 1),
        _source(tmp_path, "Centipede-6", SMALL, 2),
    )
    policies = {}
    for mix in (False, True):
        torch.manual_seed(0)
        cfg = TransferConfig(sources=sources, preset="paper", target=SMALL, mix_output=mix)
        policies[mix] = make_transfer_policy(_info("Centipede-5"), cfg)
        policies[mix].set_training_progress(0.2)
    p = float(policies[True].p)
    obs = torch.randn(4, *_info("Centipede-5").obs_shape)
    hidden_only, _, omega = policies[False].mixed_outputs(obs)
    adj = policies[True].target.adjacency
    src_means = torch.stack([s.action_mean(obs, adjacency=adj) for s in policies[True].sources])
    by_hand = p * hidden_only + (1 - p) * (omega.T[:, :, None] * src_means).sum(0)
    mean, _, _ = policies[True].mixed_outputs(obs)
    torch.testing.assert_close(mean, by_hand)
    actions = torch.randn(4, policies[True].target.log_std.numel())
    aux = policies[True].rollout_aux(obs)
    for a, b in zip(
        policies[True].evaluate_actions(obs, actions, aux),
        policies[True].evaluate_actions(obs, actions),
        strict=True,
    ):
        torch.testing.assert_close(a, b)


def test_mix_output_with_the_global_decoder_needs_equal_action_counts(tmp_path):
    from turret.errors import ConfigError

    glob = StructuredConfig(
        hidden=16, heads=2, readout_heads=2, s_emb_dim=8, out_hidden=(12,), action_decoder="global"
    )
    own = _source(tmp_path, "Centipede-4", glob, 1)
    policy = make_transfer_policy(
        _info("Centipede-4"),
        TransferConfig(sources=(own,), preset="paper", target=glob, mix_output=True),
    )  # self-transfer: same actions, so the output layer can mix
    policy.set_training_progress(0.0)  # p = 0: the means are the source's own
    obs = torch.randn(3, *_info("Centipede-4").obs_shape)
    torch.testing.assert_close(policy.mixed_outputs(obs)[0], policy.sources[0].action_mean(obs))
    other = _source(tmp_path, "Centipede-6", glob, 2)
    with pytest.raises(ConfigError, match="needs sources with the target's 10 actions"):
        make_transfer_policy(
            _info("Centipede-4"),
            TransferConfig(sources=(other,), preset="paper", target=glob, mix_output=True),
        )


def test_a_per_joint_policy_is_evaluated_zero_shot_on_another_robot(tmp_path, capsys):
    from turret.cli import main

    run = tmp_path / "c4"
    args = ["train", "--env", "Centipede-4", "--method", "turret", "--total-timesteps", "64",
            "--num-envs", "2", "--ppo.steps-per-update", "64", "--ppo.num-minibatches", "2",
            "--model.hidden", "8", "--model.heads", "2", "--model.readout-heads", "2"]  # fmt: skip
    main([*args, "--model.action-decoder", "per_joint", "--run-dir", str(run)])
    capsys.readouterr()
    main(["eval", "--run", str(run), "--env", "Centipede-8", "--episodes", "2"])
    assert capsys.readouterr().out.startswith("Centipede-8: turret after 64 steps")
    # the global decoder cannot (the paper's; the lean default is per_joint_local)
    main([*args, "--model.action-decoder", "global", "--run-dir", str(tmp_path / "global")])
    with pytest.raises(SystemExit):
        main(["eval", "--run", str(tmp_path / "global"), "--env", "Centipede-8"])
    assert "--model.action-decoder per_joint drives any robot" in capsys.readouterr().err
