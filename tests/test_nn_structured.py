"""The structured policy network: G = F_read . P . F_in, F_out, TurretPolicy, transfer API."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from turret.algos.policy import EnvInfo, Policy
from turret.envs.morphology import Morphology
from turret.errors import ConfigError
from turret.nn.mlp import MLP, mlp_forward
from turret.nn.structured import (
    RepresentationModel,
    StructuredConfig,
    TurretPolicy,
    adjacency_tensor,
    graph_bias,
    make_turret_policy,
)

F_DIM = 33


def random_tree(n: int, seed: int = 0) -> Morphology:
    """A ``Morphology`` with a random tree over ``n`` nodes (node 0 = root)."""
    rng = np.random.default_rng(seed)
    edges = np.array([(int(rng.integers(0, i)), i) for i in range(1, n)], dtype=np.int64)
    return Morphology(
        name=f"tree{n}",
        node_names=tuple(f"n{i}" for i in range(n)),
        node_types=("root",) + ("joint",) * (n - 1),
        edges=edges.reshape(-1, 2),
        actuator_of_node=np.arange(-1, n - 1),
        root_body=1,
        joint_ids=np.arange(n - 1),
        joint_bodies=np.arange(n - 1),
    )


def make_policy(m: Morphology, cfg: StructuredConfig | None = None, seed: int = 0) -> TurretPolicy:
    torch.manual_seed(seed)
    info = EnvInfo(m.name, (m.num_nodes, F_DIM), m.num_actuators, m)
    # the global head by default: this file tests it (the per-joint ones: test_decoder.py)
    return make_turret_policy(info, cfg or StructuredConfig(action_decoder="global"))


def permute_graph(x: torch.Tensor, adj: torch.Tensor, perm: torch.Tensor):
    return x[:, perm], adj[perm][:, perm]


CONFIGS = {
    "default": StructuredConfig(),
    "paper": StructuredConfig(preset="paper"),
    "mean_heads": StructuredConfig(preset="paper", head_combine="mean", heads=2),
    "w/o_attention": StructuredConfig(propagation="mean"),
    "paper_w/o_attention": StructuredConfig(preset="paper", propagation="mean"),
}


def test_paper_preset_follows_spec():
    cfg = StructuredConfig(preset="paper")
    assert (cfg.hidden, cfg.num_layers, cfg.heads, cfg.readout_seeds) == (64, 3, 4, 4)
    assert cfg.s_emb_dim == 64
    assert cfg.out_hidden == (64, 64) and cfg.activation == "tanh" and cfg.log_std_init == 0.0
    assert cfg.propagation == "attention" and cfg.readout_mask
    assert cfg.readout_encoder_layers == 2 and cfg.readout_decoder_layers == 1
    assert not cfg.shared_representation
    assert StructuredConfig.from_dict(dataclasses.asdict(cfg)) == cfg
    assert StructuredConfig.from_dict({"out_hidden": [32]}).out_hidden == (32,)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"propagation": "gcn"},
        {"head_combine": "sum"},
        {"hidden": 30, "heads": 4},
        {"num_layers": 0},
    ],
)
def test_config_rejects_invalid_values(kwargs):
    with pytest.raises(ConfigError):
        StructuredConfig(**kwargs)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_P_equivariant_and_G_invariant_under_node_reordering(name: str):
    torch.manual_seed(0)
    G = RepresentationModel(F_DIM, CONFIGS[name])
    m = random_tree(14, seed=1)
    x, adj = torch.randn(3, 14, F_DIM), adjacency_tensor(m)
    perm = torch.randperm(14)
    xp, adjp = permute_graph(x, adj, perm)
    torch.testing.assert_close(
        G.node_embeddings(xp, adjp), G.node_embeddings(x, adj)[:, perm], atol=1e-5, rtol=1e-5
    )
    torch.testing.assert_close(G(xp, adjp), G(x, adj), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("extra", [0, 5])
def test_s_emb_does_not_depend_on_padding(name: str, extra: int):
    """The same robot padded to M = N or N + 5 nodes (garbage in padded rows)."""
    torch.manual_seed(0)
    G = RepresentationModel(F_DIM, CONFIGS[name])
    m = random_tree(9, seed=2)
    x, adj = torch.randn(4, 9, F_DIM), adjacency_tensor(m)
    M = 9 + extra
    x_pad = torch.cat([x, 50 * torch.randn(4, extra, F_DIM)], 1)
    adj_pad = torch.zeros(M, M, dtype=torch.bool)
    adj_pad[:9, :9] = adj
    adj_pad[9:, :] = True  # padded rows may hold anything: the node mask wins
    mask = torch.arange(M) < 9
    torch.testing.assert_close(G(x_pad, adj_pad, mask), G(x, adj), atol=1e-5, rtol=1e-5)


def test_batch_of_different_robots_with_per_sample_graphs():
    torch.manual_seed(0)
    G = RepresentationModel(F_DIM, StructuredConfig())
    small, big = random_tree(4, seed=3), random_tree(11, seed=4)
    xs, xb = torch.randn(1, 4, F_DIM), torch.randn(1, 11, F_DIM)
    x = torch.zeros(2, 11, F_DIM)
    x[0, :4], x[1] = xs[0], xb[0]
    adj = torch.zeros(2, 11, 11, dtype=torch.bool)
    adj[0, :4, :4], adj[1] = adjacency_tensor(small), adjacency_tensor(big)
    mask = torch.stack([torch.arange(11) < 4, torch.ones(11, dtype=torch.bool)])
    out = G(x, adj, mask)
    torch.testing.assert_close(out[0], G(xs, adjacency_tensor(small))[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[1], G(xb, adjacency_tensor(big))[0], atol=1e-5, rtol=1e-5)


def test_unmasked_readout_option_sees_padding():
    """readout_mask=False is the paper's zero-row readout: s_emb then depends on M."""
    torch.manual_seed(0)
    G = RepresentationModel(F_DIM, StructuredConfig(readout_mask=False))
    x, adj = torch.randn(2, 6, F_DIM), adjacency_tensor(random_tree(6))
    x_pad = torch.cat([x, torch.randn(2, 3, F_DIM)], 1)
    adj_pad = torch.eye(9, dtype=torch.bool)
    adj_pad[:6, :6] = adj
    mask = torch.arange(9) < 6
    assert not torch.allclose(G(x_pad, adj_pad, mask), G(x, adj), atol=1e-4)


@pytest.mark.parametrize("n", [2, 3, 7, 23, 40])
def test_graphs_of_2_to_40_nodes(n: int):
    policy = make_policy(random_tree(n, seed=n))
    obs = torch.randn(5, n, F_DIM)
    dist = policy.distribution(obs)
    assert dist.mean.shape == dist.stddev.shape == (5, n - 1)
    assert policy.value(obs).shape == (5,)
    assert policy.embed(policy.normalize(obs)).shape == (5, 64)
    assert torch.isfinite(dist.mean).all()


@pytest.mark.parametrize("name", list(CONFIGS))
def test_gradients_reach_every_parameter(name: str):
    policy = make_policy(random_tree(8, seed=5), CONFIGS[name])
    obs = torch.randn(16, 8, F_DIM)
    dist = policy.distribution(obs)
    actions = dist.sample()
    loss = -dist.log_prob(actions).sum(-1).mean() + (policy.value(obs) - 1).pow(2).mean()
    loss.backward()
    for pname, p in policy.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, pname


def test_policy_protocol_and_initial_std():
    policy = make_policy(random_tree(6), StructuredConfig(log_std_init=-0.5))
    assert isinstance(policy, Policy)
    dist = policy.distribution(torch.randn(3, 6, F_DIM))
    torch.testing.assert_close(dist.stddev, torch.full((3, 5), float(np.exp(-0.5))))
    assert policy.obs_normalizer.shape == (F_DIM,)


def test_policy_normalises_internally():
    policy = make_policy(random_tree(5))
    obs = 3.0 + 2.0 * torch.randn(256, 5, F_DIM)
    policy.obs_normalizer.update(obs)
    torch.testing.assert_close(policy.normalize(obs), policy.obs_normalizer(obs))
    expected = policy.actor(policy.obs_normalizer(obs), policy.adjacency)
    torch.testing.assert_close(policy.distribution(obs).mean, expected)


def test_factory_rejects_flat_observations():
    m = random_tree(5)
    with pytest.raises(ConfigError, match="obs_mode='graph'"):
        make_turret_policy(EnvInfo("x", (99,), 4, m), StructuredConfig())


def test_checkpoint_round_trip_reproduces_actions(tmp_path):
    m = random_tree(10, seed=6)
    policy = make_policy(m, seed=1)
    obs = torch.randn(8, 10, F_DIM)
    policy.obs_normalizer.update(obs)
    with torch.no_grad():
        policy.log_std.fill_(-0.3)
    save_file(policy.state_dict(), tmp_path / "model.safetensors")
    restored = make_policy(m, seed=2)
    restored.load_state_dict(load_file(tmp_path / "model.safetensors"))
    with torch.no_grad():
        a, b = policy.distribution(obs), restored.distribution(obs)
        assert torch.equal(a.mean, b.mean) and torch.equal(a.stddev, b.stddev)
        assert torch.equal(policy.value(obs), restored.value(obs))
        torch.manual_seed(7)
        sample_a = a.sample()
        torch.manual_seed(7)
        assert torch.equal(sample_a, b.sample())


def test_mlp_hidden_preactivations_and_lateral_hook():
    torch.manual_seed(0)
    mlp = MLP(6, (5, 4), 3, "tanh", output_gain=0.01)
    x = torch.randn(2, 6)
    l0, l1, l2 = mlp.layers
    z0 = l0(x)
    z1 = l1(torch.tanh(z0))
    expected = l2(torch.tanh(z1))
    hidden = mlp.hidden_preactivations(x)
    assert len(hidden) == 2 and mlp.hidden_sizes == (5, 4)
    torch.testing.assert_close(hidden[0], z0)
    torch.testing.assert_close(hidden[1], z1)
    torch.testing.assert_close(mlp(x), expected)
    out, pre = mlp.forward_with_hidden(x, lateral=lambda j, z: 2 * z)
    torch.testing.assert_close(pre[0], z0)  # pre-activations are reported before the hook
    torch.testing.assert_close(out, l2(torch.tanh(l1(torch.tanh(2 * z0)) * 2)))
    out_act, _ = mlp_forward(mlp.layers, x, torch.tanh, activate_output=True)
    torch.testing.assert_close(out_act, torch.tanh(expected))


def test_lateral_mixing_of_two_sources_on_the_target_graph():
    """docs/spec.md §4 with the exposed API: z^j = p z^j + (1 - p) sum_i omega_i z_i^j."""
    target_m, src_m = random_tree(12, seed=7), random_tree(5, seed=8)
    target = make_policy(target_m, seed=0)
    sources = [make_policy(src_m, seed=1), make_policy(random_tree(7, seed=9), seed=2)]
    obs = torch.randn(4, 12, F_DIM)
    sources[0].obs_normalizer.update(3 * obs)
    adj = target.adjacency
    with torch.no_grad():
        s_emb = target.embed(target.normalize(obs))
        s_embs = [src.embed(src.normalize(obs), adjacency=adj) for src in sources]
        d2 = torch.stack([(s_emb - s).pow(2).sum(-1) for s in s_embs], -1)  # [B, S]
        omega = torch.softmax(1 / (d2 + 1e-8), -1)
        z_src = [src.actor.hidden_preactivations(s) for src, s in zip(sources, s_embs, strict=True)]
        p = 0.3

        def lateral(j: int, z: torch.Tensor) -> torch.Tensor:
            mix = sum(omega[:, i : i + 1] * z_src[i][j] for i in range(len(sources)))
            return p * z + (1 - p) * mix

        mean = target.distribution(obs, lateral=lateral).mean
        # by hand through F_out's layers
        l0, l1, l2 = target.actor.F_out.layers
        z0 = p * l0(s_emb) + (1 - p) * sum(omega[:, i : i + 1] * z_src[i][0] for i in range(2))
        z1 = l1(torch.tanh(z0))
        z1 = p * z1 + (1 - p) * sum(omega[:, i : i + 1] * z_src[i][1] for i in range(2))
        torch.testing.assert_close(mean, l2(torch.tanh(z1)))
        out = target.actor_outputs(target.normalize(obs), lateral=lateral)
        torch.testing.assert_close(out.out, mean)
        torch.testing.assert_close(out.s_emb, s_emb)
        assert [h.shape for h in out.hidden] == [(4, 64), (4, 64)]
        value_out = target.critic_outputs(target.normalize(obs))
        torch.testing.assert_close(value_out.out.squeeze(-1), target.value(obs))


def test_graph_bias_masks_padded_nodes_to_self_loops():
    adj = torch.ones(3, 3, dtype=torch.bool)
    bias = graph_bias(adj, torch.tensor([True, True, False]))
    assert torch.equal(
        bias.isfinite(), torch.tensor([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=torch.bool)
    )


def test_trains_a_few_steps():
    """Regression to fixed targets: the loss drops under Adam (the network learns)."""
    policy = make_policy(random_tree(6, seed=10))
    obs = torch.randn(32, 6, F_DIM)
    target = torch.tanh(obs[:, 1:, 19])  # each joint's action = tanh(its joint angle slot)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = (policy.distribution(obs).mean - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_centipede4_network_reads_centipede12_observations():
    turret = pytest.importorskip("turret")
    src_env = turret.make("Centipede-4", obs_mode="graph")
    tgt_env = turret.make("Centipede-12", obs_mode="graph")
    m4, m12 = src_env.unwrapped.morphology, tgt_env.unwrapped.morphology
    info = EnvInfo(
        "Centipede-4", src_env.observation_space.shape, src_env.action_space.shape[0], m4
    )
    torch.manual_seed(0)
    policy = make_turret_policy(info, StructuredConfig(action_decoder="global"))
    obs4 = torch.as_tensor(np.stack([src_env.reset(seed=s)[0] for s in range(8)]))
    policy.obs_normalizer.update(obs4)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    for _ in range(2):  # "trained" on Centipede-4
        dist = policy.distribution(obs4)
        loss = -dist.log_prob(dist.sample()).sum(-1).mean() + policy.value(obs4).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    obs12 = torch.as_tensor(np.stack([tgt_env.reset(seed=s)[0] for s in range(3)]))
    adj12 = adjacency_tensor(m12)
    with torch.no_grad():
        s_emb = policy.embed(policy.normalize(obs12), adjacency=adj12)
        dist = policy.distribution(obs12, adjacency=adj12)
        value = policy.value(obs12, adjacency=adj12)
        # the Centipede-4 graph padded to Centipede-12's size gives the unpadded s_emb
        pad = torch.zeros(1, m12.num_nodes, obs4.shape[-1])
        pad[:, : m4.num_nodes] = obs4[:1]
        adj4 = torch.zeros(m12.num_nodes, m12.num_nodes, dtype=torch.bool)
        adj4[: m4.num_nodes, : m4.num_nodes] = policy.adjacency
        mask = torch.arange(m12.num_nodes) < m4.num_nodes
        s_pad = policy.embed(policy.normalize(pad), adjacency=adj4, node_mask=mask)
        s_ref = policy.embed(policy.normalize(obs4[:1]))
    assert s_emb.shape == (3, 64) and torch.isfinite(s_emb).all()
    assert dist.mean.shape == (3, m4.num_actuators) and value.shape == (3,)
    torch.testing.assert_close(s_pad, s_ref, atol=1e-5, rtol=1e-5)


def test_other_robot_without_its_adjacency_is_an_error():
    policy = make_policy(random_tree(5))
    with pytest.raises(ValueError, match="adjacency=adjacency_tensor"):
        policy.distribution(torch.randn(2, 7, F_DIM))


def test_P_attention_weights_respect_the_graph_and_the_padding():
    torch.manual_seed(0)
    cfg = StructuredConfig()
    G = RepresentationModel(F_DIM, cfg)
    adj = torch.zeros(9, 9, dtype=torch.bool)
    adj[:6, :6] = adjacency_tensor(random_tree(6, seed=11))
    mask = torch.arange(9) < 6
    bias = graph_bias(adj, mask)
    h, alphas = G.P(G.F_in(torch.randn(2, 9, F_DIM)), bias, return_attention_weights=True)
    assert len(alphas) == cfg.num_layers and h.shape == (2, 9, cfg.hidden)
    allowed = adj | torch.eye(9, dtype=torch.bool)
    for alpha in alphas:
        assert alpha.shape == (2, cfg.heads, 9, 9)
        torch.testing.assert_close(alpha.sum(-1), torch.ones(2, cfg.heads, 9))
        assert (alpha[:, :, ~allowed] == 0).all()


def test_evaluate_actions_matches_distribution_and_value():
    policy = make_policy(random_tree(7, seed=12), StructuredConfig(log_std_init=-0.7))
    obs = torch.randn(6, 7, F_DIM)
    policy.obs_normalizer.update(obs)
    actions = torch.randn(6, 6)
    log_prob, entropy, value = policy.evaluate_actions(obs, actions)
    dist = policy.distribution(obs)
    torch.testing.assert_close(log_prob, dist.log_prob(actions).sum(-1))
    torch.testing.assert_close(entropy, dist.entropy().sum(-1))
    torch.testing.assert_close(value, policy.value(obs))


def test_registered_as_method_turret():
    from turret.algos.policy import get_method
    from turret.nn.turret_method import make_policy

    spec = get_method("turret")
    assert spec.obs_mode == "graph" and spec.config_cls is StructuredConfig
    assert spec.factory is make_policy  # one robot: make_turret_policy; a robot set: its own


def test_factory_rejects_an_env_without_a_graph():
    with pytest.raises(ConfigError, match="needs a robot graph"):
        make_turret_policy(EnvInfo("Pendulum-v1", (3,), 1, None), StructuredConfig())
