"""SWAT (Hong et al. 2022, "Structure-Aware Transformer Policy"): method ``swat``, under the
project's PPO (the original trains with TD3).

Every node of the robot graph is a token. With ``x_v`` node v's normalised features::

    e_v     = sqrt(d) * W_enc x_v + [ E_pre(pre(v)), E_in(in(v)), E_post(post(v)) ]
    bias_h  = Linear_{3 -> heads}([ PPR_0.9, L_sym, SP / N ])   [N, N, heads], layer 1 only
    z       = Transformer(e, attention bias)        3 post-norm layers, 2 heads, d 128, FF 256
    mu_a    = W_dec [ z_{v_a}, x_{v_a} ]            one decoder shared by every joint

``pre``, ``in`` and ``post`` are a node's positions in the pre-order traversal of the
kinematic tree and in the in-order and post-order traversals of its left-child
right-sibling binary tree (children in node order), each embedded in ``d / 3`` dimensions
(the last takes the remainder). The relation features: personalised PageRank with damping
0.9 on the random walk with self-loops (``PPR[i, j]``: from i, at j), the symmetric
normalised Laplacian ``D^-1/2 (D - A) D^-1/2``, and hop distance over the node count.
Facts from SWAT's public code (``StructureActor.py``, ``utils.py``).

Choices of this port: the action mean is the decoder's output (SWAT bounds it with tanh
for TD3; the project's Gaussian policies leave it unbounded, the envs clip actions); the
action std is ``exp(log_std)``, one per action, state-independent; the value is a second
network of the same structure, its per-node outputs averaged (SWAT's critic is a per-node
Q function). Dropout is 0. All weights but ``log_std`` are independent of the robot's size,
so ``--init-from`` moves a SWAT policy to any robot (``initialise_from``).

SWAT trained with Adam at 1e-4 (``--lr`` in its ``arguments.py``). Under docs/spec.md §5's PPO rate
of 3e-4 this network's first update moves the action means by tens of stds on Centipede-4
(approx. KL up to 8568) and a seed can stay saturated; pass ``--ppo.learning-rate 1e-4``
(the ``baselines`` grid's ``swat-lr1e-4`` arm; docs/baselines.md).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Normal
from torch.nn import functional as F

from turret.algos.normalize import RunningNorm
from turret.algos.policy import EnvInfo, MethodSpec, register_method
from turret.algos.ppo_math import gaussian_log_prob_entropy
from turret.envs.morphology import Morphology
from turret.errors import CheckpointError, ConfigError


@dataclasses.dataclass(frozen=True)
class SWATConfig:
    """Hyperparameters of SWAT (defaults: SWAT's public code)."""

    d_model: int = 128
    """Token width ``d``."""
    heads: int = 2
    """Attention heads."""
    layers: int = 3
    """Transformer encoder layers."""
    feedforward: int = 256
    """Hidden width of each layer's feed-forward block."""
    ppr_damping: float = 0.9
    """Damping of the personalised PageRank relation feature."""
    max_nodes: int = 64
    """Size of the traversal embedding tables: the largest robot (in nodes) it can read."""
    log_std_init: float = 0.0
    """Initial log-std of every action."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to ``[-obs_clip, obs_clip]``."""

    def __post_init__(self) -> None:
        if self.d_model % self.heads or self.d_model < 3:
            raise ConfigError(
                f"d_model ({self.d_model}) must be >= 3 and divisible by heads ({self.heads})"
            )


# --------------------------------------------------------------------------- the graph
def children_of(morphology: Morphology) -> list[list[int]]:
    """Each node's child nodes, in node order."""
    children: list[list[int]] = [[] for _ in range(morphology.num_nodes)]
    for p, c in sorted(morphology.edges.tolist(), key=lambda e: e[1]):
        children[p].append(c)
    return children


def traversal_positions(children: list[list[int]]) -> np.ndarray:
    """``[3, N]``: each node's position in the pre-order traversal of the tree, and in the
    in-order and post-order traversals of its left-child right-sibling tree."""
    n = len(children)
    left = [c[0] if c else -1 for c in children]  # LCRS: first child, next sibling
    right = [-1] * n
    for c in children:
        for a, b in itertools.pairwise(c):
            right[a] = b
    pre: list[int] = []
    inorder: list[int] = []
    post: list[int] = []

    def visit_pre(v: int) -> None:
        pre.append(v)
        for c in children[v]:
            visit_pre(c)

    def visit_in(v: int) -> None:
        if v < 0:
            return
        visit_in(left[v])
        inorder.append(v)
        visit_in(right[v])

    def visit_post(v: int) -> None:
        if v < 0:
            return
        visit_post(left[v])
        visit_post(right[v])
        post.append(v)

    visit_pre(0)
    visit_in(0)
    visit_post(0)
    positions = np.empty((3, n), dtype=np.int64)
    for row, order in enumerate((pre, inorder, post)):
        positions[row, order] = np.arange(n)
    return positions


def relation_features(morphology: Morphology, damping: float = 0.9) -> np.ndarray:
    """``[N, N, 3]``: personalised PageRank, symmetric normalised Laplacian, hop distance / N."""
    n = morphology.num_nodes
    adj = np.zeros((n, n))
    for p, c in morphology.edges.tolist():
        adj[p, c] = adj[c, p] = 1.0
    walk = adj + np.eye(n)
    transition = (walk / walk.sum(1, keepdims=True)).T
    # column i of (1 - damping) (I - damping T)^-1 is the PPR vector restarting at i
    ppr = ((1.0 - damping) * np.linalg.inv(np.eye(n) - damping * transition)).T
    degree = adj.sum(1)
    inv_sqrt = np.diag(degree**-0.5)
    sym_lap = inv_sqrt @ (np.diag(degree) - adj) @ inv_sqrt
    hops = np.full((n, n), -1.0)
    for s in range(n):  # breadth-first search from every node
        hops[s, s], frontier = 0.0, [s]
        while frontier:
            nxt = []
            for v in frontier:
                for u in np.nonzero(adj[v])[0]:
                    if hops[s, u] < 0:
                        hops[s, u] = hops[s, v] + 1
                        nxt.append(int(u))
            frontier = nxt
    return np.stack([ppr, sym_lap, hops / n], axis=-1)


# --------------------------------------------------------------------------- network
class SWATLayer(nn.Module):
    """A post-norm transformer encoder layer (``nn.TransformerEncoderLayer``'s layout, with
    ReLU and no dropout) whose attention takes an additive bias per head.

    Written out because ``nn.TransformerEncoderLayer``'s inference fast path returns NaN
    for a per-head float mask (seen with torch 2.13 in eval mode).
    """

    def __init__(self, d: int, heads: int, feedforward: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, feedforward), nn.ReLU(), nn.Linear(feedforward, d))

    def forward(self, z: Tensor, bias: Tensor | None) -> Tensor:
        """``z [B, N, d]``, ``bias [B or 1, heads, N, N]`` or None -> ``[B, N, d]``."""
        B, N, d = z.shape
        q, k, v = self.qkv(z).view(B, N, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # [B, heads, N, d/h]
        z = self.norm1(z + self.out(att.transpose(1, 2).reshape(B, N, d)))
        return self.norm2(z + self.ff(z))


class SWATEncoder(nn.Module):
    """Tokens -> structure-aware transformer -> per-node outputs ``[B, N, out]``."""

    def __init__(self, feature_dim: int, out_dim: int, cfg: SWATConfig):
        super().__init__()
        d = cfg.d_model
        self.d = d
        self.encoder = nn.Linear(feature_dim, d)
        widths = [d // 3, d // 3, d - 2 * (d // 3)]
        self.traversal = nn.ModuleList([nn.Embedding(cfg.max_nodes, w) for w in widths])
        self.relation = nn.Linear(3, cfg.heads)
        self.layers = nn.ModuleList(
            [SWATLayer(d, cfg.heads, cfg.feedforward) for _ in range(cfg.layers)]
        )
        self.norm = nn.LayerNorm(d)
        self.decoder = nn.Linear(d + feature_dim, out_dim)
        for w in (self.encoder.weight, self.decoder.weight):  # SWAT's init_weights
            nn.init.uniform_(w, -0.1, 0.1)
        nn.init.zeros_(self.decoder.bias)

    def forward(self, x: Tensor, positions: Tensor, relation: Tensor) -> Tensor:
        """``x [B, N, F]``, ``positions [3, N]``, ``relation [N, N, 3]`` -> ``[B, N, out]``."""
        pos = torch.cat([emb(positions[i]) for i, emb in enumerate(self.traversal)], dim=-1)
        z = self.encoder(x) * math.sqrt(self.d) + pos
        bias = self.relation(relation).permute(2, 0, 1).unsqueeze(0)  # [1, heads, N, N]
        for i, layer in enumerate(self.layers):
            z = layer(z, bias if i == 0 else None)
        return self.decoder(torch.cat([self.norm(z), x], dim=-1))


class SWATPolicy(nn.Module):
    """SWAT actor and a same-structure critic (implements ``Policy``).

    Shapes:
        obs: ``[B, N, F]`` raw graph observations; ``distribution``: mean/std ``[B, A]``;
        ``value``: ``[B]``.
    """

    def __init__(self, info: EnvInfo, cfg: SWATConfig):
        super().__init__()
        m = info.morphology
        if m is None or len(info.obs_shape) != 2:
            raise ConfigError(f"SWAT needs a robot graph; {info.env_id!r} has none")
        if m.num_nodes > cfg.max_nodes:
            raise ConfigError(
                f"{m.name!r} has {m.num_nodes} nodes, more than max_nodes={cfg.max_nodes}; "
                "raise --swat.max-nodes"
            )
        self.cfg, self.morphology = cfg, m
        F = info.obs_shape[1]
        self.obs_normalizer = RunningNorm((F,), clip=cfg.obs_clip)
        self.actor = SWATEncoder(F, 1, cfg)
        self.critic = SWATEncoder(F, 1, cfg)
        self.log_std = nn.Parameter(torch.full((info.action_dim,), float(cfg.log_std_init)))
        node_of_action = m.action_nodes
        positions = traversal_positions(children_of(m))
        relation = relation_features(m, cfg.ppr_damping).astype(np.float32)
        # Buffers (they move with .to(device)); not saved, since the morphology rebuilds them.
        self.register_buffer("positions", torch.from_numpy(positions), persistent=False)
        self.register_buffer("relation", torch.from_numpy(relation), persistent=False)
        self.register_buffer("node_of_action", torch.tensor(node_of_action), persistent=False)

    def _mean(self, x: Tensor) -> Tensor:
        out = self.actor(x, self.positions, self.relation).squeeze(-1)  # [B, N]
        return out[:, self.node_of_action]

    def _value(self, x: Tensor) -> Tensor:
        return self.critic(x, self.positions, self.relation).squeeze(-1).mean(-1)

    def distribution(self, obs: Tensor) -> Normal:
        mean = self._mean(self.obs_normalizer(obs))
        return Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)

    def value(self, obs: Tensor) -> Tensor:
        return self._value(self.obs_normalizer(obs))

    def evaluate_actions(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x = self.obs_normalizer(obs)
        log_prob, ent = gaussian_log_prob_entropy(self._mean(x), self.log_std, actions)
        return log_prob, ent, self._value(x)

    def initialise_from(self, source: nn.Module) -> dict[str, Any]:
        """``--init-from``: every weight of a SWAT ``source`` (they do not depend on the
        robot); ``log_std`` too for the same number of actions, else the source's mean.

        Raises:
            CheckpointError: ``source`` is not a SWAT policy, or its sizes differ.
        """
        if not isinstance(source, SWATPolicy):
            raise CheckpointError(
                f"--init-from: the source is a {type(source).__name__}, not a SWAT policy"
            )
        src, dst = source.state_dict(), self.state_dict()
        bad = [k for k in dst if k != "log_std" and (k not in src or src[k].shape != dst[k].shape)]
        if bad:
            raise CheckpointError(
                f"--init-from: the SWAT source has other sizes ({bad[:3]}...); use the same --swat.* options"
            )
        with torch.no_grad():
            for k, v in dst.items():
                if k == "log_std" and src[k].shape != v.shape:
                    v.fill_(float(src[k].mean()))
                else:
                    v.copy_(src[k])
        return {"copied": list(dst), "fresh": []}


register_method(
    MethodSpec(
        name="swat",
        obs_mode="graph",
        config_cls=SWATConfig,
        factory=SWATPolicy,
        description="SWAT: structure-aware transformer (Hong et al. 2022)",
    )
)
