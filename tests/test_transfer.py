"""Adaptive multi-source transfer: hand-computed math, the p extremes, ablations, errors."""

from __future__ import annotations

import dataclasses
import math
import warnings

import pytest
import torch

import turret
from turret.algos.policy import EnvInfo, evaluate_rollout
from turret.errors import CheckpointError, ConfigError
from turret.nn.structured import StructuredConfig, make_turret_policy
from turret.persist.checkpoint import policy_meta, save_policy
from turret.transfer.config import TransferConfig
from turret.transfer.sources import make_transfer_policy
from turret.transfer.weights import (
    entropy,
    lateral_mix,
    p_schedule,
    performance_weights,
    transfer_weights,
)

SIZES = {"hidden": 16, "heads": 2, "readout_heads": 2, "s_emb_dim": 8, "out_hidden": (12, 10)}
SMALL = StructuredConfig(preset="paper", **SIZES)  # own G per head: the paper's layout
# lean's representation with the paper's global head, as SMALL (lean's own is per_joint_local)
SMALL_LEAN = StructuredConfig(preset="lean", action_decoder="global", **SIZES)


def _info(env_id: str) -> EnvInfo:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = turret.make(env_id).unwrapped.morphology
    return EnvInfo(env_id, (m.num_nodes, m.feature_dim), m.num_actuators, m)


def _save_source(tmp_path, env_id, cfg=SMALL, seed=0, method="turret"):
    torch.manual_seed(seed)
    info = _info(env_id)
    policy = make_turret_policy(info, cfg)
    # a non-trivial normaliser, so that "each source normalises with its own" matters
    policy.obs_normalizer.update(torch.randn(50, *info.obs_shape) * (seed + 1))
    path = tmp_path / f"{env_id}_{seed}"
    path.mkdir()
    save_policy(path / "model", policy, policy_meta(method, cfg, info, "graph"))
    return str(path)


@pytest.fixture
def sources(tmp_path):
    return [
        _save_source(tmp_path, "Centipede-4", seed=1),
        _save_source(tmp_path, "Hopper", seed=2),
        _save_source(tmp_path, "Centipede-6", seed=3),
    ]


def _transfer(sources, target_env="Centipede-5", **kw):
    torch.manual_seed(10)
    kw.setdefault("preset", "paper")  # the paper's mixing, which these tests check
    cfg = TransferConfig(sources=tuple(sources), target=kw.pop("target", SMALL), **kw)
    policy = make_transfer_policy(_info(target_env), cfg)
    policy.obs_normalizer.update(torch.randn(40, *_info(target_env).obs_shape))
    return policy


def _obs(env_id="Centipede-5", batch=6):
    torch.manual_seed(3)
    shape = _info(env_id).obs_shape
    return torch.randn(batch, *shape)


# ---------------------------------------------------------------- pure functions
def test_transfer_weights_by_hand():
    s_emb = torch.tensor([[0.0, 0.0]])
    srcs = torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]]])  # squared distances 1 and 4
    omega = transfer_weights(s_emb, srcs, eps=0.0)
    e1, e2 = math.exp(1.0), math.exp(0.25)
    assert omega.shape == (1, 2)
    assert omega[0].tolist() == pytest.approx([e1 / (e1 + e2), e2 / (e1 + e2)])


def test_transfer_weights_sum_to_one_and_nearest_wins():
    torch.manual_seed(0)
    s_emb = torch.randn(32, 8)
    srcs = torch.randn(3, 32, 8) * 2
    srcs[1] = s_emb + 0.01 * torch.randn(32, 8)  # source 1 is nearest everywhere
    omega = transfer_weights(s_emb, srcs)
    assert torch.allclose(omega.sum(1), torch.ones(32))
    assert (omega.argmax(1) == 1).all() and (omega >= 0).all()
    with pytest.raises(ValueError, match=r"\[S, B, D\]"):
        transfer_weights(s_emb, srcs[:, :5])


def test_omega_temperature_by_hand_and_sharpening():
    s_emb = torch.tensor([[0.0, 0.0]])
    srcs = torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]]])  # squared distances 1 and 4
    omega = transfer_weights(s_emb, srcs, eps=0.0, temperature=0.1)  # logits 10 and 2.5
    e1, e2 = math.exp(10.0), math.exp(2.5)
    assert omega[0].tolist() == pytest.approx([e1 / (e1 + e2), e2 / (e1 + e2)])
    # tau = 1 is exactly the paper's omega; far-apart embeddings: nearly uniform unless tau
    far = srcs * 15  # d^2 = 225 and 900, as in the demo
    paper = transfer_weights(s_emb, far)
    assert torch.equal(paper, transfer_weights(s_emb, far, temperature=1.0))
    assert entropy(paper).item() > math.log(2) - 1e-4
    sharp = transfer_weights(s_emb, far, temperature=0.1 / 225)  # logits 10 and 2.5 again
    assert entropy(sharp).item() < entropy(paper).item() - 0.1 and sharp[0, 0] > 0.8


def test_omega_temperature_must_be_positive():
    with pytest.raises(ConfigError, match="omega_temperature must be positive"):
        TransferConfig(sources=("x",), omega_temperature=0.0)


def test_relative_omega_by_hand_and_scale_free():
    s_emb = torch.tensor([[0.0, 0.0]])
    srcs = torch.tensor([[[1.0, 0.0]], [[0.0, 3.0]]])  # d^2 = 1 and 9, mean 5
    omega = transfer_weights(s_emb, srcs, eps=0.0, relative=True)  # 1/0.2 and 1/1.8
    e1, e2 = math.exp(5.0), math.exp(1 / 1.8)
    assert omega[0].tolist() == pytest.approx([e1 / (e1 + e2), e2 / (e1 + e2)])
    # a common scale of the embeddings changes nothing (the paper's omega goes uniform)
    for c in (0.01, 30.0):
        assert torch.allclose(transfer_weights(s_emb * c, srcs * c, relative=True), omega)
    assert entropy(transfer_weights(s_emb * 30, srcs * 30)).item() > math.log(2) - 1e-3
    assert torch.allclose(transfer_weights(s_emb, srcs * 0.5, relative=True, temperature=2.0),
                          transfer_weights(s_emb, srcs, relative=True, temperature=2.0))  # fmt: skip


def test_relative_omega_sums_to_one_nearest_wins_and_degenerate_cases():
    torch.manual_seed(0)
    s_emb = torch.randn(32, 8) * 40  # the C12 grid's scale: d^2 in the hundreds
    srcs = s_emb + torch.randn(3, 32, 8) * torch.tensor([8.0, 4.0, 12.0]).view(3, 1, 1)
    omega = transfer_weights(s_emb, srcs, relative=True)
    assert torch.allclose(omega.sum(1), torch.ones(32)) and (omega >= 0).all()
    d2 = (srcs - s_emb).pow(2).sum(-1).T  # [B, S]
    assert torch.equal(omega.argmax(1), d2.argmin(1))
    assert torch.equal(omega.argsort(1), d2.argsort(1, descending=True))  # order preserved
    # informative, unlike the paper's omega at this scale (d^2 of 100-1000: uniform)
    assert entropy(omega).mean() < math.log(3) - 0.3
    assert entropy(transfer_weights(s_emb, srcs)).min() > math.log(3) - 1e-3
    # every source on the target: uniform, no NaN; one source: weight 1
    same = transfer_weights(s_emb, s_emb.expand(3, -1, -1).clone(), relative=True)
    assert torch.allclose(same, torch.full((32, 3), 1 / 3))
    assert (transfer_weights(s_emb, srcs[:1], relative=True) == 1).all()


def test_omega_distance_must_be_known():
    with pytest.raises(ConfigError, match="omega_distance must be 'absolute'"):
        TransferConfig(sources=("x",), omega_distance="cosine")


def test_lateral_mix_by_hand():
    z = torch.tensor([[1.0, -1.0]])
    z_src = torch.tensor([[[2.0, 0.0]], [[4.0, 2.0]]])
    omega = torch.tensor([[0.5, 0.5]])
    assert lateral_mix(z, z_src, omega, 0.25).tolist() == [[0.25 + 0.75 * 3.0, -0.25 + 0.75 * 1.0]]
    assert lateral_mix(z, z_src, omega, 1.0) is z
    assert lateral_mix(z, z_src, torch.tensor([[0.0, 1.0]]), 0.0).tolist() == [[4.0, 2.0]]


def test_p_schedule():
    assert p_schedule(0, 100) == 0.0
    assert p_schedule(25, 100) == 0.5
    assert p_schedule(50, 100) == 1.0 and p_schedule(90, 100) == 1.0
    assert p_schedule(0, 100, p_start=0.2, ramp_fraction=1.0) == 0.2
    assert p_schedule(50, 100, p_start=0.2, ramp_fraction=1.0) == pytest.approx(0.6)
    assert p_schedule(0, 100, ramp_fraction=0.0) == 1.0


def test_performance_weights():
    equal = performance_weights(torch.tensor([5.0, 5.0, 5.0]))
    assert torch.allclose(equal, torch.full((3,), 1 / 3))
    w = performance_weights(torch.tensor([100.0, 300.0]))
    assert w[1] > w[0] and w.sum().item() == pytest.approx(1.0)
    # scale-free: the same ranking spread gives the same weights at any reward scale
    assert torch.allclose(w, performance_weights(torch.tensor([1.0, 3.0])))
    assert performance_weights(torch.tensor([7.0])).tolist() == [1.0]
    assert entropy(torch.tensor([[0.5, 0.5]])).item() == pytest.approx(math.log(2))


# ---------------------------------------------------------------- the policy
@pytest.mark.parametrize("n_sources", [1, 2, 3])
def test_shapes_and_omega_for_any_number_of_sources(sources, n_sources):
    policy = _transfer(sources[:n_sources])
    obs = _obs()
    mean, value, omega = policy.mixed_outputs(obs)
    assert mean.shape == (6, policy.target.log_std.numel()) and value.shape == (6,)
    assert omega.shape == (6, n_sources)
    assert torch.allclose(omega.sum(1), torch.ones(6))
    if n_sources == 1:
        assert (omega == 1).all()


def test_p_one_is_exactly_the_target_network(sources, monkeypatch):
    policy = _transfer(sources[:2])
    policy.set_training_progress(0.5)  # end of the ramp
    assert policy.independent
    monkeypatch.setattr(policy, "source_outputs", lambda obs: pytest.fail("sources were run"))
    obs = _obs()
    assert torch.equal(policy.distribution(obs).mean, policy.target.distribution(obs).mean)
    assert torch.equal(policy.value(obs), policy.target.value(obs))
    assert policy.rollout_aux(obs) is None


def test_p_zero_uses_only_the_mixed_source_preactivations(sources):
    policy = _transfer(sources[:2])
    policy.set_training_progress(0.0)
    assert float(policy.p) == 0.0
    obs = _obs()
    mean, value, omega = policy.mixed_outputs(obs)
    _, actor_z, critic_z = policy.source_outputs(obs)
    # every hidden layer's input to the activation is sum_i omega_i z_i^j, so the target's
    # own layers matter only through the output layer
    act = torch.tanh
    mixed_last = torch.einsum("bs,sbh->bh", omega, actor_z[-1])
    expected_mean = policy.target.actor.F_out.layers[-1](act(mixed_last))
    assert torch.allclose(mean, expected_mean, atol=1e-6)
    mixed_last_v = torch.einsum("bs,sbh->bh", omega, critic_z[-1])
    expected_v = policy.target.critic.F_out.layers[-1](act(mixed_last_v)).squeeze(-1)
    assert torch.allclose(value, expected_v, atol=1e-6)


def test_sources_read_the_target_graph_with_their_own_normaliser(sources):
    policy = _transfer(sources[:1])
    obs = _obs()
    embs, _, _ = policy.source_outputs(obs)
    src = policy.sources[0]
    by_hand = src.actor.embed(src.normalize(obs), policy.graph)
    assert torch.equal(embs[0], by_hand)
    assert not torch.equal(src.normalize(obs), policy.target.normalize(obs))


def test_cached_rollout_aux_equals_recomputation(sources):
    policy = _transfer(sources)
    obs = _obs()
    actions = torch.randn(6, policy.target.log_std.numel())
    fresh = policy.evaluate_actions(obs, actions)
    cached = policy.evaluate_actions(obs, actions, policy.rollout_aux(obs))
    for a, b in zip(fresh, cached, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    dist = policy.distribution(obs)
    assert torch.allclose(fresh[0], dist.log_prob(actions).sum(-1), atol=1e-5)


def test_rollout_actions_run_no_value_network(sources):
    policy = _transfer(sources[:2])
    policy.set_training_progress(0.1)
    policy.eval()
    critic_calls = []
    for net in [policy.target.critic, *(src.critic for src in policy.sources)]:
        net.G.register_forward_hook(lambda *_: critic_calls.append(1))
    obs = _obs()
    mean = policy.distribution(obs).mean
    assert critic_calls == []
    assert torch.equal(mean, policy.mixed_outputs(obs)[0])
    assert len(critic_calls) == 3  # mixed_outputs with its value: target + 2 sources


def test_evaluate_rollout_of_a_transfer_matches_whole_batch_passes(sources):
    policy = _transfer(sources[:2])
    policy.set_training_progress(0.1)
    policy.eval()
    T, E = 5, 3
    obs = _obs(batch=T * E).reshape(T, E, *_info("Centipede-5").obs_shape)
    actions = torch.randn(T, E, policy.target.log_std.numel())
    dones = torch.zeros(T, E, dtype=torch.bool)
    dones[1, 2] = True
    next_obs = torch.cat([obs[1:], torch.randn_like(obs[:1])])
    next_obs[1, 2] = torch.randn_like(next_obs[1, 2])  # a final observation, not obs[2, 2]
    ev = evaluate_rollout(policy, obs, actions, next_obs, dones, chunk=4)
    flat = obs.reshape(T * E, *obs.shape[2:])
    assert torch.allclose(ev.aux, policy.rollout_aux(flat), atol=1e-6)
    logp, _, values = policy.evaluate_actions(flat, actions.reshape(T * E, -1))
    assert torch.allclose(ev.log_probs, logp, atol=1e-5)
    assert torch.allclose(ev.values, values.reshape(T, E), atol=1e-6)
    expected_next = policy.value(next_obs.reshape(T * E, *obs.shape[2:])).reshape(T, E)
    assert torch.allclose(ev.next_values, expected_next, atol=1e-6)


def test_gradients_reach_the_target_only(sources):
    policy = _transfer(sources[:2])
    policy.set_training_progress(0.1)
    obs = _obs()
    logp, _, value = policy.evaluate_actions(obs, torch.randn(6, policy.target.log_std.numel()))
    (logp.mean() + value.mean()).backward()
    assert all(p.grad is None for p in policy.sources.parameters())
    assert all(not p.requires_grad for p in policy.sources.parameters())
    grads = [p.grad for p in policy.target.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_training_metrics(sources):
    policy = _transfer(sources[:2])
    policy.set_training_progress(0.2)
    policy.eval()
    with torch.no_grad():
        policy.distribution(_obs())
    row = policy.training_metrics()
    assert row["transfer/p"] == pytest.approx(0.4)
    omegas = [v for k, v in row.items() if k.startswith("transfer/omega_") and "entropy" not in k]
    assert len(omegas) == 2 and sum(omegas) == pytest.approx(1.0)
    assert 0.0 <= row["transfer/omega_entropy"] <= math.log(2) + 1e-9
    assert "transfer/omega_0_Centipede-4" in row and "transfer/omega_1_Hopper" in row


def test_relative_distance_changes_only_omega(sources):
    paper = _transfer(sources[:2])
    rel = _transfer(sources[:2], omega_distance="relative")
    obs = _obs()
    embs = paper.source_outputs(obs)[0]
    s_emb = paper.target.embed(paper.target.normalize(obs))
    _, _, omega_rel = rel.mixed_outputs(obs)
    assert torch.allclose(omega_rel, transfer_weights(s_emb, embs, relative=True), atol=1e-6)
    _, _, omega_paper = paper.mixed_outputs(obs)
    assert torch.allclose(omega_paper, transfer_weights(s_emb, embs), atol=1e-6)
    assert not torch.allclose(omega_rel, omega_paper, atol=1e-3)
    # the analysis override gives the same weights from the paper's run
    assert torch.allclose(paper.omega(obs, distance="relative")[0], omega_rel, atol=1e-6)


# ---------------------------------------------------------------- ablations
def test_performance_weighting_changes_only_omega(sources):
    dist = _transfer(sources[:2])
    perf = _transfer(sources[:2], weighting="performance", perf_max_steps=5)
    perf.set_training_progress(0.1)  # measures the sources on the target
    assert int(perf.perf_evaluations) == 1
    assert perf.perf_omega.sum().item() == pytest.approx(1.0)
    obs = _obs()
    # same target weights (same seed), same source outputs; only omega differs
    assert torch.equal(
        dist.target.embed(dist.target.normalize(obs)), perf.target.embed(perf.target.normalize(obs))
    )
    for a, b in zip(dist.source_outputs(obs)[0], perf.source_outputs(obs)[0], strict=True):
        assert torch.equal(a, b)
    _, _, omega = perf.mixed_outputs(obs)
    assert torch.equal(omega, perf.perf_omega.expand(6, -1))


def test_mean_propagation_changes_only_the_target(sources):
    att = _transfer(sources[:2])
    mean = _transfer(sources[:2], target=dataclasses.replace(SMALL, propagation="mean"))
    obs = _obs()
    for a, b in zip(att.source_outputs(obs)[0], mean.source_outputs(obs)[0], strict=True):
        assert torch.equal(a, b)
    assert not torch.allclose(
        att.target.embed(att.target.normalize(obs)), mean.target.embed(mean.target.normalize(obs))
    )
    assert mean.target.actor.G.P.layers[0].__class__.__name__ == "MeanAggregation"


# ---------------------------------------------------------------- errors
def test_bad_sources_get_clear_errors(tmp_path, sources):
    with pytest.raises(ConfigError, match="at least one source"):
        TransferConfig(sources=())
    with pytest.raises(CheckpointError, match="neither a run directory nor a zoo policy"):
        _transfer([str(tmp_path / "missing")])
    wide = _save_source(
        tmp_path, "Centipede-4", cfg=dataclasses.replace(SMALL, out_hidden=(12, 11)), seed=5
    )
    with pytest.raises(CheckpointError, match="hidden widths"):
        _transfer([sources[0], wide])
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "model.json").write_text((tmp_path / "Hopper_2" / "model.json").read_text())
    (corrupt / "model.safetensors").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError):
        _transfer([str(corrupt)])


def test_mlp_checkpoint_is_refused_as_source(tmp_path):
    from turret.algos.mlp_policy import MLPConfig, make_mlp_policy

    m = _info("Hopper").morphology
    info = EnvInfo("Hopper", (11,), 3, m)
    policy = make_mlp_policy(info, MLPConfig())
    path = tmp_path / "mlp"
    path.mkdir()
    save_policy(path / "model", policy, policy_meta("ppo", MLPConfig(), info, "flat"))
    with pytest.raises(CheckpointError, match="needs structured sources"):
        _transfer([str(path)])
