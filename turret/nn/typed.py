"""Typed layers: one weight set per node or edge type, applied to every item in one call.

NerveNet keeps its weights per type (``nn.ModuleDict`` keyed by type, so that one policy
drives any robot whose types it knows). Applying them type by type costs one small kernel
per type per layer, and at NerveNet's sizes (64 units, a handful of nodes) much of the
time goes to PyTorch's per-call overhead (docs/baselines.md, "Typed layers"). These
functions stack the types' weights once per call and gather them per item, so a layer is
one batched matmul whatever the number of types; the results are the per-type ones (up to
float summation order).

Inputs are *item-major*, ``[M, B, D]`` (``M`` nodes or edges, then the batch), so that each
layer is one ``bmm`` on contiguous memory. ``gather_*`` take ``idx [M]``, the type (position
in the module list) of each item; gather once per forward pass, apply at every step.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

Gathered = list["tuple[Tensor, Tensor] | nn.Module"]
"""Per-item weights of a typed MLP: ``(W^T [M, in, out], b [M, out])`` per linear layer, the
activation module itself between them (``gather_mlp``)."""


def _gather(weights: list[Tensor], biases: list[Tensor], idx: Tensor) -> tuple[Tensor, Tensor]:
    """Per-type ``weights [out, in]`` and ``biases [out]`` -> ``(W^T [M, in, out], b [M, out])``."""
    return torch.stack(weights)[idx].transpose(1, 2), torch.stack(biases)[idx]


def _apply(x: Tensor, W_t: Tensor, b: Tensor) -> Tensor:
    """``x [M, B, in]``, ``W_t [M, in, out]``, ``b [M, out]`` -> ``[M, B, out]``."""
    return torch.baddbmm(b.unsqueeze(1), x, W_t)


def gather_mlp(mlps: Sequence[nn.Sequential], idx: Tensor) -> Gathered:
    """Each item's weights of MLPs of one shape (``Linear``, activation, ..., ``Linear``).

    Args:
        mlps: One ``nn.Sequential`` per type, all with the same layers.
        idx: ``[M]`` long, each item's type.
    """
    return [
        _gather([m[k].weight for m in mlps], [m[k].bias for m in mlps], idx)
        if isinstance(module, nn.Linear)
        else module
        for k, module in enumerate(mlps[0])
    ]


def typed_mlp(x: Tensor, gathered: Gathered) -> Tensor:
    """``y[m] = mlps[idx[m]](x[m])`` for every item ``m`` (weights from ``gather_mlp``).

    Args:
        x: ``[M, B, in]``.
        gathered: ``gather_mlp(mlps, idx)``.

    Returns:
        ``[M, B, out]``.
    """
    for layer in gathered:
        x = _apply(x, *layer) if isinstance(layer, tuple) else layer(x)
    return x


def gather_gru(cells: Sequence[nn.GRUCell], idx: Tensor) -> tuple[Tensor, ...]:
    """Each item's ``(W_ih^T, b_ih, W_hh^T, b_hh)`` of one ``nn.GRUCell`` per type."""
    ih = _gather([c.weight_ih for c in cells], [c.bias_ih for c in cells], idx)
    hh = _gather([c.weight_hh for c in cells], [c.bias_hh for c in cells], idx)
    return (*ih, *hh)


def typed_gru(x: Tensor, h: Tensor, gathered: tuple[Tensor, ...]) -> Tensor:
    """``h'[m] = cells[idx[m]](x[m], h[m])``, PyTorch's ``GRUCell`` equations::

        r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
        z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
        n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
        h' = (1 - z) * n + z * h

    Args:
        x: Inputs ``[M, B, I]``.
        h: Hidden states ``[M, B, H]``.
        gathered: ``gather_gru(cells, idx)``.

    Returns:
        ``[M, B, H]``.
    """
    W_ih, b_ih, W_hh, b_hh = gathered
    i_r, i_z, i_n = _apply(x, W_ih, b_ih).chunk(3, dim=-1)
    h_r, h_z, h_n = _apply(h, W_hh, b_hh).chunk(3, dim=-1)
    r = torch.sigmoid(i_r + h_r)
    z = torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    return n + z * (h - n)  # = (1 - z) * n + z * h
