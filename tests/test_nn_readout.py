"""F_read and its Set Transformer blocks: equations, invariance, padding masks."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from turret.nn.set_transformer import MAB, PMA, SAB, SetTransformerReadout, key_padding_bias


def test_mab_matches_the_equation():
    """MAB(X, Y) = LN(H + rFF(H)), H = LN(X + Multihead(X, Y, Y)), written out by hand."""
    torch.manual_seed(0)
    d, h = 8, 2
    mab = MAB(d, h)
    for p in mab.parameters():  # non-trivial LayerNorm affine parameters too
        nn.init.normal_(p, std=0.5)
    X, Y = torch.randn(3, 4, d), torch.randn(3, 6, d)
    Wq, Wk, Wv = mab.in_proj.weight.split(d)
    bq, bk, bv = mab.in_proj.bias.split(d)
    heads = []
    for i in range(h):
        sl = slice(i * d // h, (i + 1) * d // h)
        q, k, v = (X @ Wq.T + bq)[..., sl], (Y @ Wk.T + bk)[..., sl], (Y @ Wv.T + bv)[..., sl]
        heads.append(torch.softmax(q @ k.transpose(1, 2) / math.sqrt(d // h), -1) @ v)
    multihead = mab.out_proj(torch.cat(heads, -1))
    H = mab.ln0(X + multihead)
    expected = mab.ln1(H + torch.relu(mab.rff(H)))
    torch.testing.assert_close(mab(X, Y), expected, atol=1e-5, rtol=1e-5)
    # SAB(X) = MAB(X, X) through the fused self-attention projection
    sab = SAB(d, h)
    sab.mab.load_state_dict(mab.state_dict())
    torch.testing.assert_close(sab(X), mab(X, X.clone()), atol=1e-5, rtol=1e-5)


def test_mab_without_layer_norm():
    mab = MAB(8, 4, layer_norm=False)
    X = torch.randn(2, 3, 8)
    H = X + mab.multihead(X, None)
    torch.testing.assert_close(mab(X), H + torch.relu(mab.rff(H)))


def test_mab_rejects_indivisible_heads():
    with pytest.raises(ValueError, match="divisible"):
        MAB(10, 4)


def test_sab_is_permutation_equivariant_and_pma_invariant():
    torch.manual_seed(1)
    sab, pma = SAB(16, 4), PMA(16, 4, num_seeds=3)
    X = torch.randn(2, 9, 16)
    perm = torch.randperm(9)
    torch.testing.assert_close(sab(X[:, perm]), sab(X)[:, perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pma(X[:, perm]), pma(X), atol=1e-5, rtol=1e-5)
    assert pma(X).shape == (2, 3, 16)


@pytest.mark.parametrize("mask_padding", [True, False])
def test_readout_is_permutation_invariant(mask_padding: bool):
    torch.manual_seed(2)
    F_read = SetTransformerReadout(16, 12, heads=4, num_seeds=4, mask_padding=mask_padding)
    H = torch.randn(3, 11, 16)
    perm = torch.randperm(11)
    s_emb = F_read(H)
    assert s_emb.shape == (3, 12)
    torch.testing.assert_close(F_read(H[:, perm]), s_emb, atol=1e-5, rtol=1e-5)


def test_masked_readout_ignores_padded_rows():
    torch.manual_seed(3)
    F_read = SetTransformerReadout(16, 8)
    H = torch.randn(2, 7, 16)
    ref = F_read(H)
    for extra in (1, 5):
        padded = torch.cat([H, 1e3 * torch.randn(2, extra, 16)], 1)
        mask = torch.zeros(7 + extra, dtype=torch.bool)
        mask[:7] = True
        torch.testing.assert_close(F_read(padded, mask), ref, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(F_read(padded, mask.expand(2, -1)), ref, atol=1e-5, rtol=1e-5)


def test_masked_readout_handles_a_batch_of_different_sizes():
    torch.manual_seed(4)
    F_read = SetTransformerReadout(16, 8)
    a, b = torch.randn(1, 3, 16), torch.randn(1, 6, 16)
    batch = torch.zeros(2, 6, 16)
    batch[0, :3], batch[1] = a[0], b[0]
    mask = torch.tensor([[True] * 3 + [False] * 3, [True] * 6])
    out = F_read(batch, mask)
    torch.testing.assert_close(out[0], F_read(a)[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[1], F_read(b)[0], atol=1e-5, rtol=1e-5)


def test_unmasked_readout_reproduces_the_papers_zero_rows():
    """mask_padding=False: padded rows count as zero rows (paper), so M matters."""
    torch.manual_seed(5)
    F_read = SetTransformerReadout(16, 8, mask_padding=False)
    H = torch.randn(2, 5, 16)
    padded = torch.cat([H, torch.randn(2, 3, 16)], 1)
    mask = torch.tensor([True] * 5 + [False] * 3)
    zero_rows = torch.cat([H, torch.zeros(2, 3, 16)], 1)
    torch.testing.assert_close(F_read(padded, mask), F_read(zero_rows), atol=1e-6, rtol=1e-6)
    assert not torch.allclose(F_read(padded, mask), F_read(H), atol=1e-4)


def test_s_emb_is_the_mean_over_seed_outputs():
    torch.manual_seed(6)
    F_read = SetTransformerReadout(16, 8, num_seeds=3)
    H = torch.randn(2, 5, 16)
    Z = H
    for sab in F_read.encoder:
        Z = sab(Z)
    seeds = F_read.pma(Z)
    for sab in F_read.decoder:
        seeds = sab(seeds)
    torch.testing.assert_close(F_read(H), F_read.lin(seeds).mean(1))


def test_key_padding_bias():
    assert key_padding_bias(None) is None
    bias = key_padding_bias(torch.tensor([[True, False]]))
    assert bias.shape == (1, 1, 1, 2) and bias[0, 0, 0, 0] == 0 and bias[0, 0, 0, 1] == -math.inf


def test_gradients_reach_every_parameter():
    torch.manual_seed(7)
    F_read = SetTransformerReadout(16, 8)
    mask = torch.tensor([True] * 4 + [False])
    F_read(torch.randn(3, 5, 16), mask).pow(2).sum().backward()
    for name, p in F_read.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
