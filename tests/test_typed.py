"""Typed layers (``turret.nn.typed``): one batched call equals each item's own module,
in value and in every weight's gradient."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from turret.algos.mlp_policy import mlp
from turret.nn.typed import gather_gru, gather_mlp, typed_gru, typed_mlp

IDX = torch.tensor([2, 0, 2, 1, 0, 2, 2])  # 7 items of 3 types, unsorted, one type once


def _grads(modules: list[nn.Module]) -> list[torch.Tensor]:
    return [p.grad.clone() for m in modules for p in m.parameters()]


def _zero(modules: list[nn.Module]) -> None:
    for m in modules:
        m.zero_grad()


@pytest.mark.parametrize("hidden", [(), (6, 5)])
def test_typed_mlp_is_each_items_own_mlp(hidden):
    torch.manual_seed(0)
    mlps = [mlp(4, hidden, 3, "tanh", 1.0) for _ in range(3)]
    for m in mlps:  # non-zero biases, so that a bias taken from the wrong type shows
        for layer in m:
            if isinstance(layer, nn.Linear):
                nn.init.normal_(layer.bias)
    x = torch.randn(7, 5, 4)  # [M, B, in]
    out = typed_mlp(x, gather_mlp(mlps, IDX))
    assert out.shape == (7, 5, 3)
    (out**2).sum().backward()
    batched = _grads(mlps)
    _zero(mlps)
    by_item = torch.stack([mlps[int(t)](x[m]) for m, t in enumerate(IDX)])
    torch.testing.assert_close(out, by_item)
    (by_item**2).sum().backward()
    for a, b in zip(batched, _grads(mlps), strict=True):
        torch.testing.assert_close(a, b)


def test_typed_gru_is_each_items_own_gru_cell():
    torch.manual_seed(1)
    cells = [nn.GRUCell(4, 6) for _ in range(3)]
    x, h = torch.randn(7, 5, 4), torch.randn(7, 5, 6, requires_grad=True)
    out = typed_gru(x, h, gather_gru(cells, IDX))
    (out.sin()).sum().backward()
    batched, h_grad = _grads(cells), h.grad.clone()
    _zero(cells)
    h.grad = None
    by_item = torch.stack([cells[int(t)](x[m], h[m]) for m, t in enumerate(IDX)])
    torch.testing.assert_close(out, by_item)
    (by_item.sin()).sum().backward()
    for a, b in zip(batched, _grads(cells), strict=True):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(h_grad, h.grad)


def test_frozen_types_get_no_gradient():
    cells = [nn.GRUCell(2, 2) for _ in range(3)]
    cells[1].requires_grad_(False)
    x, h = torch.randn(7, 3, 2), torch.randn(7, 3, 2)
    typed_gru(x, h, gather_gru(cells, IDX)).sum().backward()
    assert all(p.grad is None for p in cells[1].parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in cells[0].parameters())
