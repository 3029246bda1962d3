"""The masked softmax shared by P and F_read: values, exact zeros, extreme scores, grads."""

from __future__ import annotations

import math

import torch

from turret.nn.gat import EXP_FLOOR, attention_bias, softmax


def test_softmax_matches_torch_on_a_hand_case():
    x = torch.tensor([[0.0, math.log(3.0), 5.0]])
    bias = torch.tensor([[0.0, 0.0, -math.inf]])
    out = softmax(x, bias)
    # exp(0) : exp(log 3) = 1 : 3 over the kept entries, the masked one exactly 0
    assert torch.equal(out[0, 2], torch.tensor(0.0))
    torch.testing.assert_close(out, torch.tensor([[0.25, 0.75, 0.0]]))


def test_softmax_matches_torch_softmax_and_its_gradient():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(8, 4, 11, 11, generator=gen, requires_grad=True)
    adj = torch.rand(11, 11, generator=gen) < 0.3
    adj |= torch.eye(11, dtype=torch.bool)
    bias = attention_bias(adj)
    ours = softmax(x, bias)
    ref = torch.softmax(x + bias, -1)
    torch.testing.assert_close(ours, ref)
    assert torch.all(ours[..., ~adj] == 0)  # exactly zero off the mask, not 1e-35
    upstream = torch.randn(ours.shape, generator=gen)
    (g_ours,) = torch.autograd.grad(ours, x, upstream)
    (g_ref,) = torch.autograd.grad(ref, x, upstream)
    torch.testing.assert_close(g_ours, g_ref)


def test_softmax_without_bias_and_with_a_key_padding_bias():
    x = torch.randn(3, 2, 5, 7)
    torch.testing.assert_close(softmax(x), torch.softmax(x, -1))
    keep = torch.tensor([True, True, False, True, False, True, True])
    key_bias = torch.zeros(7).masked_fill(~keep, -math.inf)[None, None, None, :]
    out = softmax(x, key_bias)
    assert torch.all(out[..., ~keep] == 0)
    torch.testing.assert_close(out.sum(-1), torch.ones(3, 2, 5))


def test_softmax_of_very_peaked_rows_is_finite_and_correct():
    # Gaps far beyond EXP_FLOOR: the clamp must not change the (one-hot) result, and the
    # entries it clamps must stay far below float precision relative to the row's sum.
    x = torch.tensor([[0.0, -500.0, -90.0, -1e30]])
    out = softmax(x)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, torch.tensor([[1.0, 0.0, 0.0, 0.0]]), atol=1e-30, rtol=0)
    assert math.exp(EXP_FLOOR) > torch.finfo(torch.float32).tiny  # a normal float, no denormal
