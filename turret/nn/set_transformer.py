"""Set Transformer blocks and TURRET's readout ``F_read``.

One class per equation of Lee et al. (2019), "Set Transformer" (ICML), §3:

    Multihead(Q, K, V) = concat(head_1, ..., head_h) W^O,
        head_i = softmax(Q W_i^Q (K W_i^K)^T / sqrt(d / h)) V W_i^V
    MAB(X, Y) = LayerNorm(H + rFF(H)),   H = LayerNorm(X + Multihead(X, Y, Y))
    SAB(X)    = MAB(X, X)
    PMA_k(Z)  = MAB(S, rFF(Z)),          S: k learnable seed vectors

and the readout of TURRET (paper eq. for ``S_emb``; Buterez et al. 2022; docs/spec.md §3):

    s_emb = F_read(H) = 1/k sum_k [Linear(SAB(PMA_k(SAB(SAB(H)))))]_k

``rFF`` is a row-wise ``Linear + ReLU``. **Deviation (docs/spec.md §3)**: padded rows are
excluded from attention by a key padding mask, so ``s_emb`` does not depend on how far a
graph is padded. ``SetTransformerReadout(mask_padding=False)`` reproduces the paper: padded
rows are set to zero and attended to like real nodes.

Masks: ``mask [B, N]`` bool, True for real rows (keys); ``None`` means all rows are real.
Padded query rows of an SAB still produce (finite, unused) outputs.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def key_padding_bias(mask: Tensor | None, dtype: torch.dtype = torch.float32) -> Tensor | None:
    """``mask [B, N]`` (True = real) -> additive bias ``[B, 1, 1, N]`` (0 / -inf), or None."""
    if mask is None:
        return None
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(~mask, -math.inf)
    return bias[:, None, None, :]


class MAB(nn.Module):
    """Multihead attention block ``MAB(X, Y) = LN(H + rFF(H)), H = LN(X + Multihead(X, Y, Y))``.

    Args:
        dim: Width ``d`` of ``X``, ``Y`` and the output.
        heads: Number of attention heads ``h`` (``d`` must be divisible by ``h``).
        layer_norm: Apply the two LayerNorms of the equation (Lee et al.'s code makes
            them optional; off gives ``H + rFF(H)``).

    Shapes:
        - input: ``X [B or 1, Nq, d]``, ``Y [B, Nk, d]``, optional ``key_bias [B, 1, 1, Nk]``
        - output: ``[B, Nq, d]``
    """

    def __init__(self, dim: int, heads: int, layer_norm: bool = True):
        super().__init__()
        if dim % heads:
            raise ValueError(f"MAB width {dim} is not divisible by heads={heads}")
        self.dim = dim
        self.heads = heads
        self.in_proj = nn.Linear(dim, 3 * dim)  # [W^Q; W^K; W^V], all heads fused
        self.out_proj = nn.Linear(dim, dim)  # W^O
        self.rff = nn.Linear(dim, dim)
        self.ln0 = nn.LayerNorm(dim) if layer_norm else nn.Identity()
        self.ln1 = nn.LayerNorm(dim) if layer_norm else nn.Identity()

    def _heads(self, t: Tensor, n: int) -> tuple[Tensor, ...]:
        """``[B, N, n*d] -> n`` strided views ``[B, h, N, d/h]`` (no copy).

        ``split`` + ``view`` + ``transpose``: its backward is one ``cat`` of the ``n``
        gradients, 1.45x faster than the strided copy behind ``permute(...).unbind``.
        """
        B, N, _ = t.shape
        h, dh = self.heads, self.dim // self.heads
        return tuple(z.view(B, N, h, dh).transpose(1, 2) for z in t.split(self.dim, -1))

    def multihead(self, X: Tensor, Y: Tensor | None, key_bias: Tensor | None = None) -> Tensor:
        """``Multihead(X, Y, Y)``; ``Y=None`` means self-attention (one fused projection).

        The attention itself is ``scaled_dot_product_attention`` (the same
        ``softmax(q k^T / sqrt(d/h) + key_bias) v``): its fused CPU kernel never stores the
        ``[B, h, Nq, Nk]`` scores and reads the strided head views directly, 1.6x faster
        forward+backward than matmul-softmax-matmul at ``[64, 4, 23, 16]``.
        """
        d = self.dim
        w, b = self.in_proj.weight, self.in_proj.bias
        if Y is None:
            q, k, v = self._heads(F.linear(X, w, b), 3)
        else:
            (q,) = self._heads(F.linear(X, w[:d], b[:d]), 1)
            k, v = self._heads(F.linear(Y, w[d:], b[d:]), 2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=key_bias)  # [B, h, Nq, d/h]
        B, _, Nq, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(B, Nq, d))

    def forward(self, X: Tensor, Y: Tensor | None = None, key_bias: Tensor | None = None) -> Tensor:
        H = self.ln0(X + self.multihead(X, Y, key_bias))
        return self.ln1(H + torch.relu(self.rff(H)))

    def extra_repr(self) -> str:
        return f"dim={self.dim}, heads={self.heads}"


class SAB(nn.Module):
    """Set attention block ``SAB(X) = MAB(X, X)`` (permutation equivariant).

    Shapes: ``X [B, N, d]``, ``key_bias [B, 1, 1, N]`` or None -> ``[B, N, d]``.
    """

    def __init__(self, dim: int, heads: int, layer_norm: bool = True):
        super().__init__()
        self.mab = MAB(dim, heads, layer_norm)

    def forward(self, X: Tensor, key_bias: Tensor | None = None) -> Tensor:
        return self.mab(X, None, key_bias)


class PMA(nn.Module):
    """Pooling by multihead attention ``PMA_k(Z) = MAB(S, rFF(Z))`` (permutation invariant).

    Args:
        dim: Width ``d``.
        heads: Attention heads.
        num_seeds: Number ``k`` of learnable seed vectors ``S [k, d]``.
        layer_norm: As in ``MAB``.

    Shapes: ``Z [B, N, d]``, ``key_bias [B, 1, 1, N]`` or None -> ``[B, k, d]``.
    """

    def __init__(self, dim: int, heads: int, num_seeds: int, layer_norm: bool = True):
        super().__init__()
        self.S = nn.Parameter(torch.empty(1, num_seeds, dim))
        self.rff = nn.Linear(dim, dim)
        self.mab = MAB(dim, heads, layer_norm)
        nn.init.xavier_uniform_(self.S)

    def forward(self, Z: Tensor, key_bias: Tensor | None = None) -> Tensor:
        S = self.S.expand(Z.shape[0], -1, -1)
        return self.mab(S, torch.relu(self.rff(Z)), key_bias)


class SetTransformerReadout(nn.Module):
    """``F_read``: node matrix ``H [B, N, d]`` -> state embedding ``s_emb [B, out_channels]``.

    Encoder ``encoder_layers`` x SAB; decoder PMA with ``num_seeds`` seeds, then
    ``decoder_layers`` x SAB over the seeds, then a linear map; ``s_emb`` is the mean of
    the ``num_seeds`` outputs (the paper's ``1/K sum_k [DECODER(ENCODER(H))]_k``).

    Args:
        dim: Node width ``d``.
        out_channels: Width of ``s_emb``.
        heads: Attention heads of every block.
        num_seeds: PMA seeds ``k``.
        encoder_layers: Number of SABs in the encoder.
        decoder_layers: Number of SABs after the PMA.
        layer_norm: LayerNorms inside every MAB.
        mask_padding: True (default, a deviation from the paper, docs/spec.md §3): padded
            rows are masked out of attention. False (paper): padded rows are zeroed and attended to.

    Shapes:
        - input: ``H [B, N, d]``, ``mask [B, N]`` / ``[N]`` (True = real node) or None
        - output: ``s_emb [B, out_channels]``
    """

    def __init__(
        self,
        dim: int,
        out_channels: int,
        heads: int = 4,
        num_seeds: int = 4,
        encoder_layers: int = 2,
        decoder_layers: int = 1,
        layer_norm: bool = True,
        mask_padding: bool = True,
    ):
        super().__init__()
        self.mask_padding = mask_padding
        self.encoder = nn.ModuleList(SAB(dim, heads, layer_norm) for _ in range(encoder_layers))
        self.pma = PMA(dim, heads, num_seeds, layer_norm)
        self.decoder = nn.ModuleList(SAB(dim, heads, layer_norm) for _ in range(decoder_layers))
        self.lin = nn.Linear(dim, out_channels)

    def forward(self, H: Tensor, mask: Tensor | None = None) -> Tensor:
        key_bias = None
        if mask is not None:
            mask = mask.expand(H.shape[0], -1) if mask.dim() == 1 else mask
            if self.mask_padding:
                key_bias = key_padding_bias(mask, H.dtype)
            else:  # paper: zero rows for padded nodes, attended to like real ones
                H = H * mask.unsqueeze(-1).to(H.dtype)
        for sab in self.encoder:
            H = sab(H, key_bias)
        out = self.pma(H, key_bias)  # [B, k, d]
        for sab in self.decoder:
            out = sab(out)
        return self.lin(out).mean(1)
