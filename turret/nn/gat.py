"""The propagation layers of ``P``: a dense multi-head GAT layer and its mean ablation.

``DenseGATConv`` is the graph attention layer of Velickovic et al. (2018), "Graph Attention
Networks", in the form used by TURRET (paper eq. for ``alpha_vu^{k+1}``, docs/spec.md §3), computed
over a padded neighbour table: a robot graph has at most a few dozen nodes and every node
a handful of neighbours (at most 5 in every shipped robot), so the scores and their softmax
live in a small ``[B, H, N, D]`` tensor (``D`` = largest neighbourhood) and only the final
weighted sum uses a dense ``[B, H, N, N]`` matmul. On a CPU this beats both scatter-based
message passing and fully dense masked attention (see ``docs/structured_policy.md``). It
follows torch_geometric's ``GATConv`` conventions (argument names, parameter names
``lin``/``att_src``/``att_dst``/``bias``, glorot init) and matches it numerically
(``tests/test_nn_gat.py``). Subscript ``_i``/``v`` is the target
node, ``_j``/``u`` the source (neighbour) node.

``MeanAggregation`` is the "TURRET w/o attention" ablation (docs/spec.md §4): the same layer with
``alpha_vu = 1 / |N(v)|``, i.e. plain mean-aggregation message passing. ``Propagation``
stacks ``K`` of either, each followed by ELU: the paper's propagation model ``P``.

Masks: every layer takes ``adj``, either a bool ``[N, N]`` / ``[B, N, N]`` neighbour mask
(``adj[v, u]`` True when ``u`` sends to ``v``; it must contain self loops so no row is
empty) or the equivalent float additive mask from ``attention_bias(adj)`` (``0`` on edges,
``-inf`` elsewhere), which callers compute once per forward pass and pass to every layer.
``DenseGATConv`` also takes the ``NeighbourTable`` of such a mask (``Propagation`` builds it
once for all ``K`` layers), and every layer takes a ``Graph`` (``prepare_graph``: mask and
table together), which a policy bound to one robot computes once.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
from torch import Tensor, nn
from torch.nn import functional as F

EXP_FLOOR = -80.0
"""Lowest argument ``softmax`` passes to ``exp``: ``exp(-80) = 1.8e-35`` is still a normal
float, so nothing downstream meets denormals (see ``softmax``)."""


def softmax(x: Tensor, bias: Tensor | None = None) -> Tensor:
    """Masked softmax over the last dim: ``softmax(x + bias)`` with exact zeros where
    ``bias`` is ``-inf``.

    Same values as ``torch.softmax(x + bias, -1)`` to float rounding, computed so that the
    CPU never leaves its fast paths. Measured on this project's CPU build (one thread,
    ``[64, 4, 23, 23]``): ``exp`` takes 22 us on ordinary inputs but 360 us when entries
    are ``-inf`` and 5 ms when its results are denormal (inputs below -87.3, which a
    peaked attention row produces), and arithmetic on denormals is 20x slower again. So
    the shifted scores are clamped at ``EXP_FLOOR`` (weights below ``exp(-80)`` relative to
    the row's largest are far under float precision) and masked entries are zeroed by a
    multiply, not by ``exp(-inf)``. ``torch.softmax`` has the same slow paths.

    Args:
        x: Scores ``[..., N]``.
        bias: Additive mask broadcastable to ``x`` (``0`` keep, ``-inf`` drop), or None.
            Every row must keep at least one entry (self loops guarantee it in ``P``).
    """
    if bias is not None:
        x = x + bias
    z = x - x.detach().amax(-1, keepdim=True)
    e = z.clamp_min(EXP_FLOOR).exp()
    if bias is not None:
        e = e * (bias != -math.inf).to(e.dtype)
    return e / e.sum(-1, keepdim=True)


def attention_bias(adj: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """Additive attention mask: ``0`` where ``adj`` is True, ``-inf`` elsewhere.

    Args:
        adj: Bool ``[..., N, N]`` neighbour mask; a float tensor is returned unchanged.
    """
    if adj.dtype != torch.bool:
        return adj
    return torch.zeros(adj.shape, dtype=dtype, device=adj.device).masked_fill_(~adj, -math.inf)


def graph_bias(adjacency: Tensor, node_mask: Tensor | None = None) -> Tensor:
    """Additive attention mask for ``P``: ``0`` on edges (and self loops), ``-inf`` elsewhere.

    Padded nodes (``node_mask`` False) keep only their self loop, so they never send to or
    receive from real nodes and real nodes' features do not depend on the padding.

    Args:
        adjacency: Bool ``[N, N]`` or ``[B, N, N]``; ``adjacency[v, u]`` = ``u`` sends to ``v``.
            A float tensor is taken as an already computed bias and returned unchanged (it
            must then already include the node mask).
        node_mask: Bool ``[N]`` or ``[B, N]``, True for real nodes; None: all real.

    Returns:
        Float ``[N, N]`` or ``[B, N, N]``.
    """
    if adjacency.dtype != torch.bool:
        return adjacency  # already a bias
    adj = adjacency
    if node_mask is not None:
        adj = adj & node_mask.unsqueeze(-1) & node_mask.unsqueeze(-2)
    eye = torch.eye(adj.shape[-1], dtype=torch.bool, device=adj.device)
    return attention_bias(adj | eye)


class NeighbourTable(NamedTuple):
    """A neighbour mask as a padded table: row ``v`` lists the ``D`` senders ``u`` of ``v``.

    ``D`` is the largest number of senders (self loop included) of any node; shorter rows
    are padded with other node indices whose ``bias`` is ``-inf``.
    """

    index: Tensor
    """Long ``[N, D]`` (one graph for the batch) or ``[B, N, D]``: sender node indices."""
    bias: Tensor
    """Float, same shape: ``0`` for a real neighbour, ``-inf`` for padding."""


def neighbour_table(adj: Tensor) -> NeighbourTable:
    """The ``NeighbourTable`` of a bool ``[N, N]`` / ``[B, N, N]`` mask or its float bias."""
    keep = attention_bias(adj) == 0
    width = int(keep.sum(-1).max())
    # topk over 0/1 puts a row's neighbours first; the rest are padding (value 0).
    values, index = keep.to(torch.float32).topk(width, dim=-1)
    bias = torch.zeros_like(values).masked_fill_(values == 0, -math.inf)
    return NeighbourTable(index, bias)


class Graph(NamedTuple):
    """A graph as every layer of ``P`` wants it, computed once (``prepare_graph``)."""

    bias: Tensor
    """Float ``[N, N]`` / ``[B, N, N]`` additive mask (``graph_bias``)."""
    table: NeighbourTable
    """The same mask as a neighbour table (``DenseGATConv``'s form)."""


def prepare_graph(adjacency: Tensor | Graph, node_mask: Tensor | None = None) -> Graph:
    """``Graph(graph_bias(adjacency, node_mask), its neighbour table)``; a ``Graph`` passes.

    A policy bound to one robot computes this once, not on every forward pass: building the
    table is a ``topk`` and a host sync (``int(...)``), which also breaks ``torch.compile``
    graphs.
    """
    if isinstance(adjacency, Graph):
        return adjacency
    bias = graph_bias(adjacency, node_mask)
    return Graph(bias, neighbour_table(bias))


def _glorot(t: Tensor) -> None:
    """PyG's glorot: uniform in ``+-sqrt(6 / (fan_in + fan_out))`` over the last two dims."""
    bound = math.sqrt(6.0 / (t.size(-2) + t.size(-1)))
    nn.init.uniform_(t, -bound, bound)


class DenseGATConv(nn.Module):
    r"""Multi-head graph attention over a dense neighbour mask.

    .. math::
        e_{vu}^h = \mathrm{LeakyReLU}_{0.2}\big(a_{dst}^{h\top} W^h x_v + a_{src}^{h\top} W^h x_u\big)
        \qquad (= a^{h\top} [W^h x_v \,\|\, W^h x_u])

        \alpha_{vu}^h = \mathrm{softmax}_{u \in \mathcal{N}(v)}(e_{vu}^h)

        x_v' = \big\Vert_h \textstyle\sum_u \alpha_{vu}^h W^h x_u + b
        \quad\text{(concat)}\qquad\text{or}\qquad
        \tfrac{1}{H}\textstyle\sum_h \sum_u \alpha_{vu}^h W^h x_u + b \quad\text{(mean)}

    No nonlinearity is applied here (as in PyG); ``P`` applies ELU after each layer.
    All heads come from one matmul: ``a_src^h W^h`` and ``a_dst^h W^h`` are folded into
    the projection, so ``x`` is read once for features and both attention scores. Scores
    and softmax are computed only over each node's neighbours (``NeighbourTable``), then
    scattered into a dense ``alpha`` for one batched matmul with the messages.

    Args:
        in_channels: Width of the input node features.
        out_channels: Width of each head's output.
        heads: Number of attention heads ``H``.
        concat: Concatenate heads (output ``H * out_channels``) or average them
            (output ``out_channels``).
        negative_slope: LeakyReLU slope of the attention scores.
        bias: Add a learnable bias to the output.

    Shapes:
        - input: ``x [B, N, in_channels]``, ``adj [N, N]`` or ``[B, N, N]`` or its
          ``NeighbourTable`` (see module doc)
        - output: ``[B, N, H * out_channels]`` (concat) or ``[B, N, out_channels]``; with
          ``return_attention_weights`` also ``alpha [B, H, N, N]`` (``alpha[b, h, v, u]``,
          rows sum to 1 over neighbours, exactly 0 elsewhere).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        heads: int = 1,
        concat: bool = True,
        negative_slope: float = 0.2,
        bias: bool = True,
    ):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.heads = heads
        self.concat = concat
        self.negative_slope = negative_slope
        self.lin = nn.Linear(in_channels, heads * out_channels, bias=False)
        self.att_src = nn.Parameter(torch.empty(1, heads, out_channels))
        self.att_dst = nn.Parameter(torch.empty(1, heads, out_channels))
        width = heads * out_channels if concat else out_channels
        self.bias = nn.Parameter(torch.empty(width)) if bias else None
        self.reset_parameters()

    @property
    def out_width(self) -> int:
        """Width of the output node features."""
        return self.heads * self.out_channels if self.concat else self.out_channels

    def reset_parameters(self) -> None:
        _glorot(self.lin.weight)
        _glorot(self.att_src)
        _glorot(self.att_dst)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def forward(
        self,
        x: Tensor,
        adj: Tensor | NeighbourTable | Graph,
        return_attention_weights: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        B, N, _ = x.shape
        H, C = self.heads, self.out_channels
        w = self.lin.weight  # [H*C, in]
        w_heads = w.view(H, C, self.in_channels)
        w_src = torch.einsum("hc,hci->hi", self.att_src[0], w_heads)  # [H, in]
        w_dst = torch.einsum("hc,hci->hi", self.att_dst[0], w_heads)
        proj = F.linear(x, torch.cat([w, w_src, w_dst], 0))  # [B, N, H*C + 2H]
        x_j, a_src, a_dst = proj.split([H * C, H, H], dim=-1)
        x_j = x_j.view(B, N, H, C).transpose(1, 2)  # [B, H, N, C]
        a_src = a_src.transpose(1, 2)  # [B, H, N]: score of u as a source
        a_dst = a_dst.transpose(1, 2)  # [B, H, N]: score of v as a target
        if isinstance(adj, Graph):
            adj = adj.table
        index, bias = adj if isinstance(adj, NeighbourTable) else neighbour_table(adj)
        D = index.shape[-1]
        if index.dim() == 2:  # one graph for the whole batch
            a_src_nb = a_src[..., index]  # [B, H, N, D]: score of each sender of v
            scatter_index = index.expand(B, H, N, D)
        else:
            scatter_index = index.unsqueeze(1).expand(B, H, N, D)
            a_src_nb = a_src.unsqueeze(-2).expand(B, H, N, N).gather(-1, scatter_index)
            bias = bias.unsqueeze(1)
        e = F.leaky_relu(a_dst.unsqueeze(-1) + a_src_nb, self.negative_slope)
        alpha_nb = softmax(e, bias)  # [B, H, N(v), D]
        # scatter_add, not scatter: padding repeats indices with weight 0 and must not
        # overwrite a real neighbour's weight.
        alpha = x_j.new_zeros(B, H, N, N).scatter_add(-1, scatter_index, alpha_nb)
        out = torch.matmul(alpha, x_j)  # [B, H, N, C]
        out = out.transpose(1, 2).reshape(B, N, H * C) if self.concat else out.mean(1)
        if self.bias is not None:
            out = out + self.bias
        return (out, alpha) if return_attention_weights else out

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, "
            f"heads={self.heads}, concat={self.concat})"
        )


class MeanAggregation(nn.Module):
    r"""Mean-aggregation message passing ("TURRET w/o attention", docs/spec.md §4).

    .. math::
        x_v' = \frac{1}{|\mathcal{N}(v)|} \sum_{u \in \mathcal{N}(v)} W x_u + b

    over the neighbours of ``v`` including ``v`` itself (the mask's self loops). This is
    ``DenseGATConv`` with uniform attention, so the two are interchangeable in ``P``.

    Args:
        in_channels: Width of the input node features.
        out_channels: Width of the output node features.
        bias: Add a learnable bias to the output.

    Shapes:
        - input: ``x [B, N, in_channels]``, ``adj [N, N]`` or ``[B, N, N]``
        - output: ``[B, N, out_channels]``; with ``return_attention_weights`` also the
          uniform weights ``[B or 1, 1, N, N]``.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.lin = nn.Linear(in_channels, out_channels, bias=bias)
        self.reset_parameters()

    @property
    def out_width(self) -> int:
        return self.out_channels

    def reset_parameters(self) -> None:
        _glorot(self.lin.weight)
        if self.lin.bias is not None:
            nn.init.zeros_(self.lin.bias)

    def forward(
        self, x: Tensor, adj: Tensor, return_attention_weights: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        if isinstance(adj, Graph):
            adj = adj.bias
        keep = (attention_bias(adj, x.dtype) == 0).to(x.dtype)
        weights = keep / keep.sum(-1, keepdim=True)  # 1/|N(v)| on edges, exactly 0 elsewhere
        out = torch.matmul(weights, self.lin(x))
        if not return_attention_weights:
            return out
        return out, (weights.unsqueeze(-3) if weights.dim() == 3 else weights.expand(1, 1, -1, -1))

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.in_channels}, {self.out_channels})"


class Propagation(nn.Module):
    """``P``: ``K`` propagation layers of width ``D``, each followed by ELU.

    Args:
        channels: Node width ``D`` (input and output of every layer).
        num_layers: Number of layers ``K``.
        kind: ``"attention"`` (``DenseGATConv``) or ``"mean"`` (``MeanAggregation``).
        heads: Attention heads per layer.
        concat: Concatenate heads (each ``D / heads`` wide) or average them (each ``D``).
        negative_slope: LeakyReLU slope of the attention scores.

    Shapes: ``h [B, N, D]``, ``bias [N, N]`` or ``[B, N, N]`` (from ``graph_bias``), or a
    ``Graph`` (``prepare_graph``: no per-call neighbour table) ->
    ``[B, N, D]``; with ``return_attention_weights`` also a list of ``K`` ``[B, H, N, N]``.
    """

    def __init__(
        self,
        channels: int,
        num_layers: int,
        kind: Literal["attention", "mean"] = "attention",
        heads: int = 4,
        concat: bool = True,
        negative_slope: float = 0.2,
    ):
        super().__init__()
        D = channels

        def layer() -> nn.Module:
            if kind == "mean":
                return MeanAggregation(D, D)
            return DenseGATConv(D, D // heads if concat else D, heads, concat, negative_slope)

        self.layers = nn.ModuleList(layer() for _ in range(num_layers))

    def forward(
        self, h: Tensor, bias: Tensor, return_attention_weights: bool = False
    ) -> Tensor | tuple[Tensor, list[Tensor]]:
        alphas = []
        if isinstance(self.layers[0], DenseGATConv) and not isinstance(bias, Graph):
            bias = neighbour_table(bias)  # once for all K layers
        for layer in self.layers:
            if return_attention_weights:
                h, alpha = layer(h, bias, return_attention_weights=True)
                alphas.append(alpha)
            else:
                h = layer(h, bias)
            h = F.elu(h)
        return (h, alphas) if return_attention_weights else h
