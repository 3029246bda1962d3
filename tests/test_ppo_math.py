"""GAE and the PPO loss against values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from turret.algos.ppo_math import (
    compute_gae,
    explained_variance,
    normalize_advantages,
    ppo_loss,
    ppo_loss_grads,
)


def col(*xs: float) -> torch.Tensor:
    """A ``[T, 1]`` float64 column (one env)."""
    return torch.tensor(xs, dtype=torch.float64).reshape(-1, 1)


def test_gae_by_hand_single_episode():
    # T = 3, no episode end, gamma 0.9, lambda 0.8.
    r, v, nv = col(1.0, 2.0, 3.0), col(0.5, 1.0, 1.5), col(1.0, 1.5, 2.0)
    zero = col(0, 0, 0).bool()
    adv, ret = compute_gae(r, v, nv, zero, zero, gamma=0.9, lam=0.8)
    d2 = 3.0 + 0.9 * 2.0 - 1.5  # 3.3
    d1 = 2.0 + 0.9 * 1.5 - 1.0  # 2.35
    d0 = 1.0 + 0.9 * 1.0 - 0.5  # 1.4
    a2 = d2
    a1 = d1 + 0.9 * 0.8 * a2
    a0 = d0 + 0.9 * 0.8 * a1
    torch.testing.assert_close(adv, col(a0, a1, a2))
    torch.testing.assert_close(ret, col(a0, a1, a2) + v)


def test_gae_closed_form_reward_at_last_step():
    # SB3's test_gae idea: constant value 0, reward 1 only at the terminal step, lambda 1:
    # the advantage is the discounted return gamma^(T-1-t).
    T, gamma = 6, 0.95
    r = col(*([0.0] * (T - 1) + [1.0]))
    v = torch.zeros(T, 1, dtype=torch.float64)
    term = col(*([0] * (T - 1) + [1])).bool()
    nv = torch.zeros_like(v)
    nv[-1] = 123.0  # V(terminal obs) must be ignored
    adv, ret = compute_gae(r, v, nv, term, term, gamma=gamma, lam=1.0)
    expected = col(*(gamma ** (T - 1 - t) for t in range(T)))
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected)


@pytest.mark.parametrize("kind", ["terminated", "truncated"])
def test_gae_truncation_bootstraps_termination_does_not(kind):
    # Episode ends at t = 1; a new one runs at t = 2. next_values[1] is V(final obs) = 10.
    gamma, lam = 0.9, 0.5
    r, v = col(1.0, 1.0, 1.0), col(2.0, 3.0, 4.0)
    nv = col(3.0, 10.0, 5.0)
    done = col(0, 1, 0).bool()
    term = done if kind == "terminated" else col(0, 0, 0).bool()
    adv, _ = compute_gae(r, v, nv, term, done, gamma=gamma, lam=lam)
    a2 = 1.0 + gamma * 5.0 - 4.0
    a1 = 1.0 - 3.0 if kind == "terminated" else 1.0 + gamma * 10.0 - 3.0
    a0 = (1.0 + gamma * 3.0 - 2.0) + gamma * lam * a1  # a2 does not leak back across the end
    torch.testing.assert_close(adv, col(a0, a1, a2))


def test_gae_envs_are_independent():
    torch.manual_seed(0)
    T, E = 7, 3
    r, v, nv = torch.randn(T, E), torch.randn(T, E), torch.randn(T, E)
    done = torch.rand(T, E) < 0.3
    term = done & (torch.rand(T, E) < 0.5)
    adv, ret = compute_gae(r, v, nv, term, done, 0.99, 0.95)
    for e in range(E):
        sl = slice(e, e + 1)
        a, rr = compute_gae(r[:, sl], v[:, sl], nv[:, sl], term[:, sl], done[:, sl], 0.99, 0.95)
        torch.testing.assert_close(adv[:, sl], a)
        torch.testing.assert_close(ret[:, sl], rr)


def test_gae_rejects_mismatched_shapes():
    x = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="one shape"):
        compute_gae(x, x, torch.zeros(3, 1), x.bool(), x.bool(), 0.99, 0.95)


def test_ppo_loss_by_hand():
    new_lp = torch.tensor([math.log(1.5), math.log(0.9)], requires_grad=True)
    old_lp = torch.zeros(2)
    adv = torch.tensor([1.0, -1.0])
    values = torch.tensor([1.0, 2.0], requires_grad=True)
    returns = torch.tensor([0.0, 4.0])
    entropy = torch.tensor([1.0, 3.0])
    out = ppo_loss(
        new_lp, old_lp, adv, values, returns, entropy,
        clip_coef=0.2, vf_coef=0.5, ent_coef=0.01, norm_adv=False,
    )  # fmt: skip
    # sample 0: ratio 1.5, A = 1 -> max(-1.5, -1.2) = -1.2 (clipped)
    # sample 1: ratio 0.9, A = -1 -> max(0.9, 0.9) = 0.9
    assert out.policy_loss.item() == pytest.approx((-1.2 + 0.9) / 2)
    assert out.value_loss.item() == pytest.approx(0.5 * (1.0 + 4.0) / 2)
    assert out.entropy.item() == pytest.approx(2.0)
    assert out.loss.item() == pytest.approx(-0.15 - 0.01 * 2.0 + 0.5 * 1.25)
    kl = ((0.5 - math.log(1.5)) + (-0.1 - math.log(0.9))) / 2
    assert out.approx_kl.item() == pytest.approx(kl)
    assert out.clipfrac.item() == pytest.approx(0.5)
    out.loss.backward()
    # Clipped sample gets no policy gradient; the other d/dlogp = -A * ratio / B = 0.45.
    torch.testing.assert_close(new_lp.grad, torch.tensor([0.0, 0.45]))
    # d(vf_coef * 0.5 * mean((v - R)^2))/dv = vf_coef * (v - R) / B
    torch.testing.assert_close(values.grad, torch.tensor([0.5 * 1.0 / 2, 0.5 * -2.0 / 2]))


def test_ppo_loss_clipped_value_loss_by_hand():
    lp = torch.zeros(2)
    out = ppo_loss(
        lp, lp, torch.ones(2), torch.tensor([1.0, 0.1]), torch.tensor([0.0, 0.0]), torch.zeros(2),
        clip_coef=0.2, vf_coef=1.0, ent_coef=0.0, norm_adv=False,
        old_values=torch.tensor([0.5, 0.0]), clip_vloss=True,
    )  # fmt: skip
    # sample 0: unclipped (1 - 0)^2 = 1, clipped v = 0.7 -> 0.49; max = 1
    # sample 1: unclipped 0.01, clipped v = 0.1 (inside the range) -> 0.01
    assert out.value_loss.item() == pytest.approx(0.5 * (1.0 + 0.01) / 2)
    with pytest.raises(ValueError, match="old_values"):
        ppo_loss(lp, lp, lp, lp, lp, lp, clip_coef=0.2, vf_coef=1, ent_coef=0, clip_vloss=True)


def test_ppo_loss_ratio_one_and_advantage_normalisation():
    torch.manual_seed(1)
    lp = torch.randn(64)
    adv = torch.randn(64) * 5 + 3
    out = ppo_loss(lp, lp, adv, torch.zeros(64), torch.zeros(64), torch.zeros(64),
                   clip_coef=0.2, vf_coef=0.5, ent_coef=0.0, norm_adv=True)  # fmt: skip
    # With ratio 1 the surrogate is -mean(normalised A) = 0, and KL and clipfrac are 0.
    assert out.policy_loss.item() == pytest.approx(0.0, abs=1e-6)
    assert out.approx_kl.item() == pytest.approx(0.0, abs=1e-7)
    assert out.clipfrac.item() == 0.0
    n = normalize_advantages(adv)
    assert n.mean().item() == pytest.approx(0.0, abs=1e-6)
    assert n.std().item() == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("norm_adv", [True, False])
@pytest.mark.parametrize("clip_vloss", [True, False])
def test_ppo_loss_grads_match_autograd(norm_adv, clip_vloss):
    torch.manual_seed(2)
    B = 256
    new_lp = (torch.randn(B, dtype=torch.float64) * 0.3).requires_grad_()
    values = torch.randn(B, dtype=torch.float64).requires_grad_()
    entropy = torch.randn(B, dtype=torch.float64).requires_grad_()
    old_lp, adv, ret = (torch.randn(B, dtype=torch.float64) for _ in range(3))
    old_v = values.detach() + 0.3 * torch.randn(B, dtype=torch.float64)
    kw = dict(
        clip_coef=0.2,
        vf_coef=0.7,
        ent_coef=0.05,
        norm_adv=norm_adv,
        old_values=old_v,
        clip_vloss=clip_vloss,
    )
    ref = ppo_loss(new_lp * 0.1, old_lp * 0.1, adv, values, ret, entropy, **kw)
    ref.loss.backward()
    arrays = [x.detach().numpy() for x in (new_lp * 0.1, old_lp * 0.1, adv, values, ret, entropy)]
    out, d_lp, d_v, d_h = ppo_loss_grads(*arrays, **{**kw, "old_values": old_v.numpy()})
    assert 0.05 < ref.clipfrac.item() < 0.95
    for a, b in zip(out, ref, strict=True):
        assert a.dtype == np.float64
        torch.testing.assert_close(torch.tensor(a), b.detach().double())
    torch.testing.assert_close(torch.from_numpy(d_lp * 0.1), new_lp.grad)
    torch.testing.assert_close(torch.from_numpy(d_v), values.grad)
    torch.testing.assert_close(torch.from_numpy(d_h), entropy.grad)


def test_ppo_loss_grads_keeps_float32_and_handles_one_sample():
    one = np.ones(1, dtype=np.float32)
    out, d_lp, d_v, d_h = ppo_loss_grads(
        one * 0.5, one * 0.5, one * 3.0, one * 2.0, one, one, clip_coef=0.2, vf_coef=0.5,
        ent_coef=0.01,
    )  # fmt: skip
    # One sample: the normalised advantage is 0 (mean removed, no division by a zero std).
    assert out.policy_loss == 0.0 and d_lp.tolist() == [0.0]
    assert out.value_loss == pytest.approx(0.5) and d_v.tolist() == [0.5]
    assert d_h.tolist() == pytest.approx([-0.01])
    assert all(np.asarray(x).dtype == np.float32 for x in (*out, d_lp, d_v, d_h))


def test_explained_variance():
    y = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(y, y) == pytest.approx(1.0)
    assert explained_variance(torch.full_like(y, y.mean()), y) == pytest.approx(0.0)
    assert math.isnan(explained_variance(y, torch.ones(4)))


def test_gaussian_log_prob_entropy_matches_torch_normal():
    from torch.distributions import Normal

    from turret.algos.ppo_math import gaussian_log_prob_entropy

    torch.manual_seed(0)
    mean, log_std, actions = torch.randn(5, 3), torch.randn(3), torch.randn(5, 3)
    log_prob, entropy = gaussian_log_prob_entropy(mean, log_std, actions)
    dist = Normal(mean, log_std.exp())
    assert torch.allclose(log_prob, dist.log_prob(actions).sum(-1), atol=1e-6)
    assert torch.allclose(entropy, dist.entropy().sum(-1), atol=1e-6)
    # by hand, one dimension: N(0, 1) at 0 has log density -log(sqrt(2 pi))
    lp, ent = gaussian_log_prob_entropy(torch.zeros(1, 1), torch.zeros(1), torch.zeros(1, 1))
    assert lp.item() == pytest.approx(-0.5 * math.log(2 * math.pi))
    assert ent.item() == pytest.approx(0.5 + 0.5 * math.log(2 * math.pi))


def test_adaptive_learning_rate_by_hand():
    from turret.algos.ppo_math import adapt_learning_rate

    assert adapt_learning_rate(3e-4, 0.05, 0.01, 3e-7, 3e-4) == pytest.approx(2e-4)  # > 2x
    assert adapt_learning_rate(1e-4, 0.001, 0.01, 3e-7, 3e-4) == pytest.approx(1.5e-4)  # < x/2
    assert adapt_learning_rate(1e-4, 0.015, 0.01, 3e-7, 3e-4) == 1e-4  # in between: kept
    assert adapt_learning_rate(2.5e-4, 0.0, 0.01, 3e-7, 3e-4) == 3e-4  # capped above
    assert adapt_learning_rate(4e-7, 9.0, 0.01, 3e-7, 3e-4) == 3e-7  # and below


def test_scheduled_learning_rate_by_hand():
    from turret.algos.ppo_math import scheduled_learning_rate as rate

    assert rate(3e-4, 0, 10, anneal=False) == 3e-4
    assert rate(3e-4, 5, 10) == pytest.approx(1.5e-4)  # annealed halfway
    # a 4-update warm-up: 1/4, 2/4, 3/4, then the schedule's rate
    assert [rate(4e-4, u, 10, anneal=False, warmup=4) for u in range(6)] == pytest.approx(
        [1e-4, 2e-4, 3e-4, 4e-4, 4e-4, 4e-4]
    )
    assert rate(4e-4, 1, 10, warmup=4) == pytest.approx(4e-4 * 0.9 * 0.5)  # both at once
