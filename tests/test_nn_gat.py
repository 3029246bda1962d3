"""The propagation layers of P: dense GAT vs torch_geometric, masks, equivariance."""

from __future__ import annotations

import math

import pytest
import torch

from turret.nn.gat import DenseGATConv, MeanAggregation, attention_bias, neighbour_table

torch_geometric = pytest.importorskip("torch_geometric")  # test-only dependency
from torch_geometric.nn import GATConv  # noqa: E402


def random_tree_adjacency(n: int, gen: torch.Generator, self_loops: bool = True) -> torch.Tensor:
    """Bool ``[n, n]`` symmetric adjacency of a random tree (node i's parent is < i)."""
    adj = torch.zeros(n, n, dtype=torch.bool)
    for i in range(1, n):
        p = int(torch.randint(0, i, (1,), generator=gen))
        adj[i, p] = adj[p, i] = True
    if self_loops:
        adj |= torch.eye(n, dtype=torch.bool)
    return adj


def copy_from_pyg(dense: DenseGATConv, pyg: GATConv) -> None:
    with torch.no_grad():
        dense.lin.weight.copy_(pyg.lin.weight)
        dense.att_src.copy_(pyg.att_src)
        dense.att_dst.copy_(pyg.att_dst)
        if dense.bias is not None:
            dense.bias.copy_(pyg.bias)


@pytest.mark.parametrize("concat", [True, False])
@pytest.mark.parametrize("heads", [1, 4])
@pytest.mark.parametrize("bias", [True, False])
def test_dense_gat_matches_pyg_gatconv(concat: bool, heads: int, bias: bool):
    gen = torch.Generator().manual_seed(heads + 2 * concat + 4 * bias)
    torch.manual_seed(0)
    n, c_in, c_out = 13, 7, 5
    pyg = GATConv(c_in, c_out, heads=heads, concat=concat, bias=bias, add_self_loops=True)
    dense = DenseGATConv(c_in, c_out, heads=heads, concat=concat, bias=bias)
    copy_from_pyg(dense, pyg)
    graphs = [random_tree_adjacency(n, gen, self_loops=False) for _ in range(3)]
    x = torch.randn(3, n, c_in, generator=gen)
    adj = torch.stack(graphs) | torch.eye(n, dtype=torch.bool)  # [B, N, N], self loops
    out, alpha = dense(x, adj, return_attention_weights=True)
    for b, g in enumerate(graphs):
        dst, src = g.nonzero().t()  # adj[v, u]: u -> v; PyG edge_index = (source, target)
        ref, (ei, ref_alpha) = pyg(x[b], torch.stack([src, dst]), return_attention_weights=True)
        torch.testing.assert_close(out[b], ref, atol=1e-5, rtol=1e-5)
        dense_ref = torch.zeros(heads, n, n)
        dense_ref[:, ei[1], ei[0]] = ref_alpha.t()
        torch.testing.assert_close(alpha[b], dense_ref, atol=1e-6, rtol=1e-5)


def test_shared_adjacency_matches_per_sample_adjacency():
    gen = torch.Generator().manual_seed(1)
    layer = DenseGATConv(6, 4, heads=2)
    adj = random_tree_adjacency(10, gen)
    x = torch.randn(5, 10, 6, generator=gen)
    torch.testing.assert_close(layer(x, adj), layer(x, adj.expand(5, -1, -1)))
    torch.testing.assert_close(layer(x, adj), layer(x, attention_bias(adj)))


@pytest.mark.parametrize("layer_cls", ["gat", "mean"])
def test_attention_sums_to_one_over_neighbours_and_is_zero_elsewhere(layer_cls: str):
    gen = torch.Generator().manual_seed(2)
    layer = DenseGATConv(8, 4, heads=3) if layer_cls == "gat" else MeanAggregation(8, 4)
    adj = torch.stack([random_tree_adjacency(17, gen) for _ in range(4)])
    _, alpha = layer(torch.randn(4, 17, 8, generator=gen), adj, return_attention_weights=True)
    alpha = alpha.expand(4, -1, -1, -1)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(alpha.shape[:-1]))
    assert (alpha[~adj.unsqueeze(1).expand_as(alpha)] == 0).all()
    assert (alpha[adj.unsqueeze(1).expand_as(alpha)] > 0).all()


def test_mean_aggregation_is_the_neighbourhood_mean():
    layer = MeanAggregation(2, 2, bias=False)
    with torch.no_grad():
        layer.lin.weight.copy_(torch.eye(2))
    # path 0 - 1 - 2 with self loops
    adj = torch.tensor([[1, 1, 0], [1, 1, 1], [0, 1, 1]], dtype=torch.bool)
    x = torch.tensor([[[0.0, 3.0], [3.0, 6.0], [6.0, 0.0]]])
    expected = torch.tensor([[[1.5, 4.5], [3.0, 3.0], [4.5, 3.0]]])
    torch.testing.assert_close(layer(x, adj), expected)


@pytest.mark.parametrize("layer_cls", ["gat_concat", "gat_mean", "mean"])
def test_layers_are_permutation_equivariant(layer_cls: str):
    gen = torch.Generator().manual_seed(3)
    layer = {
        "gat_concat": DenseGATConv(8, 4, heads=4, concat=True),
        "gat_mean": DenseGATConv(8, 4, heads=4, concat=False),
        "mean": MeanAggregation(8, 16),
    }[layer_cls]
    n = 12
    adj = random_tree_adjacency(n, gen)
    x = torch.randn(3, n, 8, generator=gen)
    perm = torch.randperm(n, generator=gen)
    out = layer(x, adj)
    out_perm = layer(x[:, perm], adj[perm][:, perm])
    torch.testing.assert_close(out_perm, out[:, perm], atol=1e-6, rtol=1e-5)


def test_attention_is_not_uniform():
    """GAT learns different weights for different neighbours (the paper's point)."""
    gen = torch.Generator().manual_seed(4)
    layer = DenseGATConv(8, 4, heads=2)
    adj = torch.ones(6, 6, dtype=torch.bool)
    _, alpha = layer(torch.randn(1, 6, 8, generator=gen), adj, return_attention_weights=True)
    assert alpha.std() > 1e-3


@pytest.mark.parametrize("n", [2, 3, 40])
def test_graph_sizes(n: int):
    gen = torch.Generator().manual_seed(n)
    layer = DenseGATConv(5, 3, heads=2)
    out = layer(torch.randn(2, n, 5, generator=gen), random_tree_adjacency(n, gen))
    assert out.shape == (2, n, 6)
    assert torch.isfinite(out).all()


def test_padded_nodes_do_not_change_real_nodes():
    gen = torch.Generator().manual_seed(5)
    layer = DenseGATConv(6, 4, heads=2)
    adj = random_tree_adjacency(7, gen)
    x = torch.randn(2, 7, 6, generator=gen)
    padded_adj = torch.eye(10, dtype=torch.bool)
    padded_adj[:7, :7] = adj
    padded_x = torch.cat([x, 100 * torch.randn(2, 3, 6, generator=gen)], 1)
    torch.testing.assert_close(layer(padded_x, padded_adj)[:, :7], layer(x, adj))


def test_gradients_reach_every_parameter():
    gen = torch.Generator().manual_seed(6)
    layer = DenseGATConv(6, 4, heads=2)
    out = layer(torch.randn(2, 8, 6, generator=gen), random_tree_adjacency(8, gen))
    out.pow(2).sum().backward()
    for name, p in layer.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_attention_bias_values():
    adj = torch.tensor([[True, False], [True, True]])
    bias = attention_bias(adj)
    assert bias[0, 0] == 0 and bias[0, 1] == -math.inf and bias.dtype == torch.float32
    assert attention_bias(bias) is bias


def test_repr_and_reset():
    layer = DenseGATConv(6, 4, heads=2, concat=False)
    assert repr(layer) == "DenseGATConv(6, 4, heads=2, concat=False)"
    assert layer.out_width == 4 and DenseGATConv(6, 4, heads=2).out_width == 8
    layer.reset_parameters()
    assert layer.bias is not None and (layer.bias == 0).all()
    assert repr(MeanAggregation(3, 5)) == "MeanAggregation(3, 5)"


def test_neighbour_table_of_a_hand_made_graph():
    # path 0-1-2 plus self loops: node 1 has three senders, nodes 0 and 2 two each
    adj = torch.tensor([[1, 1, 0], [1, 1, 1], [0, 1, 1]], dtype=torch.bool)
    table = neighbour_table(adj)
    assert table.index.shape == (3, 3) and table.bias.shape == (3, 3)
    for v in range(3):
        real = {int(u) for u, b in zip(table.index[v], table.bias[v], strict=True) if b == 0}
        assert real == set(torch.nonzero(adj[v]).flatten().tolist())
        assert (table.bias[v] == -math.inf).sum() == 3 - adj[v].sum()
    assert torch.equal(neighbour_table(attention_bias(adj)).bias, table.bias)  # float mask too


def test_gat_on_a_table_equals_gat_on_the_mask_for_different_graphs_per_sample():
    gen = torch.Generator().manual_seed(3)
    conv = DenseGATConv(6, 4, heads=2)
    x = torch.randn(3, 7, 6, generator=gen)
    adj = torch.stack([random_tree_adjacency(7, gen) for _ in range(3)])  # [B, N, N]
    out, alpha = conv(x, adj, return_attention_weights=True)
    table_out, table_alpha = conv(x, neighbour_table(adj), return_attention_weights=True)
    torch.testing.assert_close(table_out, out)
    torch.testing.assert_close(table_alpha, alpha)
    for b in range(3):  # each sample on its own graph gives the same rows
        torch.testing.assert_close(conv(x[b : b + 1], adj[b]), out[b : b + 1])
    assert torch.all(alpha.transpose(0, 1)[:, ~adj] == 0)
