"""The transfer study's gradient-path options: additive mixing, adapters, learned p."""

from __future__ import annotations

import pytest
import torch

from tests.test_presets import _rows, _tiny_turret, train_killed_and_resumed
from tests.test_transfer import _obs, _save_source, _transfer, sources  # noqa: F401 (fixture)
from turret.algos.loading import load_policy
from turret.errors import ConfigError
from turret.nn.structured import StructuredConfig
from turret.transfer.config import TransferConfig
from turret.transfer.weights import adapt, lateral_mix, learned_p


def test_additive_mix_by_hand():
    z, z_src = torch.tensor([[1.0, -1.0]]), torch.tensor([[[3.0, 1.0]], [[5.0, 3.0]]])
    omega = torch.tensor([[0.5, 0.5]])
    # z + (1 - p) * (0.5 * [3, 1] + 0.5 * [5, 3]) = [1, -1] + 0.75 * [4, 2]
    assert lateral_mix(z, z_src, omega, 0.25, "additive").tolist() == [[4.0, 0.5]]
    assert lateral_mix(z, z_src, omega, 1.0, "additive") is z


def test_adapt_by_hand_and_identity_is_a_no_op():
    z_src = torch.tensor([[[1.0, 2.0]], [[3.0, 4.0]]])  # [S=2, B=1, H=2]
    swap, double = torch.tensor([[0.0, 1.0], [1.0, 0.0]]), 2 * torch.eye(2)
    out = adapt(z_src, torch.stack([swap, double]))
    assert out.tolist() == [[[2.0, 1.0]], [[6.0, 8.0]]]
    per_joint = torch.randn(2, 3, 4, 2)  # [S, B, A, H]
    assert torch.equal(adapt(per_joint, torch.eye(2).repeat(2, 1, 1)), per_joint)


def test_learned_p_is_floored_by_the_schedule():
    logits = torch.tensor([-0.1, 0.01], requires_grad=True)
    start = learned_p(torch.tensor(0.0), logits)
    assert float(start.detach()) == pytest.approx(
        torch.softmax(torch.tensor([-0.1, 0.01]), 0)[0].item()
    )
    assert float(start.detach()) == pytest.approx(0.4725, abs=1e-4)  # CAT's initial student share
    start.backward()
    assert logits.grad.abs().sum() > 0
    assert float(learned_p(torch.tensor(0.9), logits).detach()) == pytest.approx(0.9)


def test_identity_adapters_give_the_papers_outputs(sources):  # noqa: F811
    plain, adapted = _transfer(sources[:2]), _transfer(sources[:2], adapters=True)
    adapted.load_state_dict({**plain.state_dict(), **_only_new(adapted, plain)})
    for policy in (plain, adapted):
        policy.set_training_progress(0.1)
    obs = _obs()
    for a, b in zip(plain.mixed_outputs(obs), adapted.mixed_outputs(obs), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    with torch.no_grad():  # a non-identity adapter changes the outputs
        adapted.actor_adapters[0].mul_(2.0)
    assert not torch.allclose(plain.mixed_outputs(obs)[0], adapted.mixed_outputs(obs)[0])


def _only_new(policy, reference) -> dict:
    return {k: v for k, v in policy.state_dict().items() if k not in reference.state_dict()}


@pytest.mark.parametrize("rule", ["convex", "additive"])
def test_at_p_zero_only_additive_mixing_trains_the_targets_hidden_layers(sources, rule):  # noqa: F811
    policy = _transfer(sources[:2], lateral=rule, p_ramp_fraction=0.5)
    policy.set_training_progress(0.0)
    logp, _, _ = policy.evaluate_actions(_obs(), torch.randn(6, policy.target.log_std.numel()))
    logp.mean().backward()
    actor = policy.target.actor
    first = actor.F_out.layers[0].weight.grad
    g_grads = [p.grad for p in actor.G.parameters() if p.grad is not None]
    last = actor.F_out.layers[-1].weight.grad
    assert last.abs().sum() > 0  # the output layer trains either way
    if rule == "convex":  # the paper: z^j = 0 * z^j + sum_i omega_i z_i^j below the output
        assert first is None or first.abs().sum() == 0
        assert all(g.abs().sum() == 0 for g in g_grads)
    else:
        assert first.abs().sum() > 0 and any(g.abs().sum() > 0 for g in g_grads)


def test_learned_p_and_adapters_get_gradients_and_log(sources):  # noqa: F811
    policy = _transfer(sources[:2], learn_p=True, adapters=True)
    policy.set_training_progress(0.1)  # schedule 0.2 < learned 0.47: the learned share acts
    assert float(policy.current_p().detach()) == pytest.approx(0.4725, abs=1e-4)
    logp, _, value = policy.evaluate_actions(_obs(), torch.randn(6, policy.target.log_std.numel()))
    (logp.mean() + value.mean()).backward()
    assert policy.p_logits.grad.abs().sum() > 0
    assert all(u.grad.abs().sum() > 0 for u in [*policy.actor_adapters, *policy.critic_adapters])
    assert policy.training_metrics()["transfer/p_learned"] == pytest.approx(0.4725, abs=1e-4)
    policy.set_training_progress(0.5)  # the schedule's end: the plain target, sources gone
    assert policy.independent and float(policy.current_p()) == 1.0


def test_an_unknown_lateral_rule_is_refused():
    with pytest.raises(ConfigError, match="lateral must be 'convex'"):
        TransferConfig(sources=("Centipede-4",), lateral="sum")


def test_a_transfer_with_every_option_saves_loads_and_resumes_exactly(tmp_path):
    net = StructuredConfig(
        preset="paper", hidden=16, heads=2, readout_heads=2, s_emb_dim=8, out_hidden=(8,)
    )
    src = _save_source(tmp_path, "Centipede-4", cfg=net, seed=1)
    cfg = TransferConfig(
        sources=(src,), preset="paper", lateral="additive", adapters=True, learn_p=True,
        p_ramp_fraction=1.0,
        target=net,
    )  # fmt: skip
    run = lambda d, **kw: _tiny_turret(d, method="turret-transfer", **kw)  # noqa: E731
    full = train_killed_and_resumed(tmp_path, run, cfg)
    rows = _rows(tmp_path / "killed")
    assert rows == _rows(tmp_path / "full")
    assert len({r["transfer/p_learned"] for r in rows}) > 1  # p's logits trained
    loaded, _ = load_policy(tmp_path / "killed")
    obs = _obs("Centipede-4", batch=4)
    with torch.no_grad():
        torch.testing.assert_close(
            loaded.distribution(obs).mean, full.policy.eval().distribution(obs).mean, rtol=0, atol=0
        )
