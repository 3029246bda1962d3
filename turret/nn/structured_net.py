"""The structured network's parts: ``G = F_read . P . F_in`` and an MLP head on it.

Equations (Yang et al., AAAI 2024, §"Structured Policy Network"; docs/spec.md §3):

    h_v^0      = F_in(x_v)                                   per-node MLP
    h_v^{k+1}  = ELU(sum_u alpha_vu^{k+1} W^{k+1} h_u^k),    P: K multi-head GAT layers
    s_emb      = F_read(H) = 1/k sum_k [DECODER(ENCODER(H))]_k   Set Transformer readout
    out        = F_out(s_emb)          or, per joint v:  F_out([h_v^K || s_emb])

``RepresentationModel`` is ``G``; ``StructuredNet`` is ``G`` plus the head (``F_out`` for
the actor, the value head for the critic), with the head's hidden pre-activations exposed
for the transfer's lateral mixing. ``turret.nn.structured.TurretPolicy`` composes two of
them into the ``turret`` method.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from turret.envs.morphology import Morphology
from turret.nn.config import StructuredConfig
from turret.nn.decoder import joint_inputs
from turret.nn.gat import Graph, Propagation, prepare_graph
from turret.nn.mlp import MLP, LateralFn
from turret.nn.set_transformer import SetTransformerReadout


def adjacency_tensor(morphology: Morphology) -> Tensor:
    """Bool ``[N, N]`` neighbour mask of a robot, with self loops."""
    return torch.from_numpy(morphology.adjacency(self_loops=True))


class RepresentationModel(nn.Module):
    """``G = F_read . P . F_in``: node observations of any robot -> ``s_emb``.

    Args:
        feature_dim: Node feature width ``F`` (same for every robot, docs/spec.md §2).
        cfg: Network config.

    Shapes:
        - input: normalised ``x [B, N, F]``, ``adjacency`` bool ``[N, N]`` / ``[B, N, N]``
          or a precomputed ``graph_bias`` or ``prepare_graph``, ``node_mask [N]`` /
          ``[B, N]`` or None
        - output: ``s_emb [B, s_emb_dim]``
    """

    def __init__(self, feature_dim: int, cfg: StructuredConfig):
        super().__init__()
        self.feature_dim = feature_dim
        self.F_in = MLP(
            feature_dim, cfg.in_hidden, cfg.hidden, cfg.activation, activate_output=True
        )
        self.P = Propagation(
            cfg.hidden,
            cfg.num_layers,
            cfg.propagation,
            cfg.heads,
            cfg.head_combine == "concat",
            cfg.negative_slope,
        )
        self.F_read = SetTransformerReadout(
            cfg.hidden,
            cfg.s_emb_dim,
            heads=cfg.readout_heads,
            num_seeds=cfg.readout_seeds,
            encoder_layers=cfg.readout_encoder_layers,
            decoder_layers=cfg.readout_decoder_layers,
            layer_norm=cfg.readout_layer_norm,
            mask_padding=cfg.readout_mask,
        )

    def node_embeddings(
        self, x: Tensor, adjacency: Tensor | Graph, node_mask: Tensor | None = None
    ) -> Tensor:
        """``H = P(F_in(x))``: ``[B, N, D]`` final node representations."""
        if x.shape[-1] != self.feature_dim:
            raise ValueError(
                f"node features have width {x.shape[-1]}, the network expects {self.feature_dim}"
            )
        return self.P(self.F_in(x), prepare_graph(adjacency, node_mask))

    def forward(
        self, x: Tensor, adjacency: Tensor | Graph, node_mask: Tensor | None = None
    ) -> Tensor:
        """``s_emb [B, s_emb_dim]``."""
        return self.F_read(self.node_embeddings(x, adjacency, node_mask), node_mask)


class NetOutput(NamedTuple):
    """Everything the transfer needs from one ``StructuredNet`` pass."""

    out: Tensor
    """``[B, out_channels]``: action means or value."""
    s_emb: Tensor
    """``[B, s_emb_dim]``: the state embedding ``G(x)``."""
    hidden: list[Tensor]
    """Pre-activations ``z^j [B, H_j]`` of the head's hidden layers, before mixing."""


class StructuredNet(nn.Module):
    """``G`` followed by an MLP head: ``F_out`` (actor) or the value head (critic).

    Args:
        feature_dim: Node feature width ``F``.
        out_channels: ``A`` for the actor, ``1`` for the critic (ignored with ``per_joint``:
            the graph decides the number of outputs).
        cfg: Network config.
        output_gain: Orthogonal-init gain of the head's output layer (0.01 actor, 1 critic).
        shared_G: Another net's ``G`` to read through instead of an own one
            (``shared_representation``): it is used, not owned, so its parameters appear
            once, under the owner, in ``parameters()`` and ``state_dict()``.
        per_joint: Decode one output per joint node with one head shared by all joints
            (``turret.nn.decoder``), instead of ``out_channels`` outputs from ``s_emb``.
        joint_context: With ``per_joint``, whether the head reads ``s_emb`` beside each
            joint's ``h_v`` (``per_joint``) or ``h_v`` alone (``per_joint_local``).

    Shapes: normalised ``x [B, N, F]`` -> ``[B, out_channels]`` (``[B, N - 1]`` per joint).
    The head's input is ``s_emb [B, S]``, or ``[B, N - 1, D + S]`` per joint (``[B, N - 1, D]``
    without ``joint_context``), and its hidden pre-activations are ``[B, H_j]`` or
    ``[B, N - 1, H_j]``.
    """

    def __init__(
        self,
        feature_dim: int,
        out_channels: int,
        cfg: StructuredConfig,
        output_gain: float,
        shared_G: RepresentationModel | None = None,
        per_joint: bool = False,
        joint_context: bool = True,
    ):
        super().__init__()
        if shared_G is None:
            self.G = RepresentationModel(feature_dim, cfg)
        else:  # a plain attribute, not a submodule (see Args)
            object.__setattr__(self, "G", shared_G)
        self.per_joint = per_joint
        self.joint_context = joint_context
        if per_joint:
            in_width = cfg.hidden + (cfg.s_emb_dim if joint_context else 0)
        else:
            in_width = cfg.s_emb_dim
        self.F_out = MLP(
            in_width, cfg.out_hidden, 1 if per_joint else out_channels, cfg.activation,
            output_gain=output_gain,
        )  # fmt: skip

    def embed(self, x: Tensor, adjacency: Tensor, node_mask: Tensor | None = None) -> Tensor:
        """``s_emb = G(x)``, ``[B, s_emb_dim]``."""
        return self.G(x, adjacency, node_mask)

    def features(
        self, x: Tensor, adjacency: Tensor | Graph, node_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """``(s_emb, the head's input)``: ``s_emb`` itself, or per joint ``[h_v || s_emb]``
        (``h_v`` alone without ``joint_context``; ``s_emb`` is still returned, for omega)."""
        if not self.per_joint:
            s_emb = self.G(x, adjacency, node_mask)
            return s_emb, s_emb
        H = self.G.node_embeddings(x, adjacency, node_mask)
        s_emb = self.G.F_read(H, node_mask)
        return s_emb, joint_inputs(H, s_emb if self.joint_context else None)

    def head(self, head_in: Tensor, lateral: LateralFn | None = None) -> Tensor:
        """``F_out`` on its input (see ``features``), optionally mixing its pre-activations."""
        out = self.F_out(head_in, lateral)
        return out.squeeze(-1) if self.per_joint else out

    def hidden_preactivations(self, head_in: Tensor) -> list[Tensor]:
        """``[z^0, ..., z^{J-1}]`` of the head on its input (a source's ``z_i^j``)."""
        return self.F_out.hidden_preactivations(head_in)

    def run(
        self,
        x: Tensor,
        adjacency: Tensor,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> NetOutput:
        """One pass returning output, ``s_emb`` and the head's pre-activations."""
        s_emb, head_in = self.features(x, adjacency, node_mask)
        out, hidden = self.F_out.forward_with_hidden(head_in, lateral)
        return NetOutput(out.squeeze(-1) if self.per_joint else out, s_emb, hidden)

    def forward(
        self,
        x: Tensor,
        adjacency: Tensor,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> Tensor:
        return self.head(self.features(x, adjacency, node_mask)[1], lateral)
