"""NerveNet (Wang et al. 2018) and Snowflake (Blake et al. 2021): methods ``nervenet`` and
``snowflake``, graph baselines under the project's PPO.

NerveNet reads the robot as a graph with typed nodes and edges. With ``x_v`` node v's
(normalised) features, ``tau(v)`` its node type and ``e = (tau, dir)`` an edge's type
(the sender's node type and whether the message runs down the tree, parent to child, or
up)::

    h_v^0     = [ tanh(W_in^{tau(v)} x_v + b) , emb(tau(v)) ]          F_in, 32 + 32
    m_uv^t    = M^{e(u, v)}(h_u^{t-1})                                   message MLPs
    a_v^t     = mean_{u in N(v)} m_uv^t                                  aggregation
    h_v^t     = GRU^{tau(v)}(a_v^t, h_v^{t-1}),   t = 1..T              update
    mu_a      = F_out^{tau(v_a)}(h_{v_a}^T)                              per actuated node

with ``T = 4``, an action std ``exp(log_std)`` independent of the state (init 0), and a
value function that is an MLP on the flattened observation (NerveNet's default). Sizes
follow NerveNet's public code (``network/gated_graph_policy_network.py``): input 32 plus
a 32-wide type embedding, message MLPs 64-64-64, output MLPs 64-64-1.

**Snowflake** is the same network with ``F_in``, the type embeddings, the message MLPs and
``F_out`` frozen at their random initialisation; only the GRUs train (and the log-std and
the MLP value function, which are not part of the graph network); its frozen ``F_out``
ends at gain 1, not PPO's 0.01 (``output_gain``). Its paper trained with
PPO clip 0.1, 10 epochs, minibatch 256: pass ``--ppo.clip-coef 0.1 --ppo.num-minibatches 8``.

**Node types**, derived from the kinematic tree of any MJCF (``node_types``): ``root``; a
joint with two or more child joints is ``branch`` (Centipede's torso hinges, Humanoid's
abdomen); any other joint is ``limb<d>``, ``d`` joints below the nearest branch or the
root (Centipede's and Ant's hips ``limb1`` and ankles ``limb2``; Hopper's thigh, leg and
foot ``limb1..3``), capped at ``limb4``. The rule uses only the tree, not joint names,
so every robot gets types and robots of one family share them: a policy's weights are
per type, so one NerveNet drives any robot whose types it knows (``for_morphology``).
NerveNet's own code types nodes by hand-written name tables; that is the deviation.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Normal

from turret.algos.mlp_policy import mlp
from turret.algos.normalize import RunningNorm
from turret.algos.policy import EnvInfo, MethodSpec, register_method
from turret.algos.ppo_math import gaussian_log_prob_entropy
from turret.envs.features import feature_set_mismatch
from turret.envs.morphology import Morphology
from turret.errors import CheckpointError, ConfigError
from turret.nn.typed import gather_gru, gather_mlp, typed_gru, typed_mlp

MAX_LIMB_DEPTH = 4


@dataclasses.dataclass(frozen=True)
class NerveNetConfig:
    """Hyperparameters of NerveNet (defaults: NerveNet's public code)."""

    input_dim: int = 32
    """Width of each node type's input layer ``F_in``."""
    type_embedding_dim: int = 32
    """Width of the learned node-type embedding concatenated to ``F_in``'s output."""
    message_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of each edge type's message MLP (its output is the state width)."""
    propagation_steps: int = 4
    """GRU message-passing steps ``T``."""
    output_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of each actuated node type's output MLP (to one action mean)."""
    value_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the value MLP on the flattened observation."""
    log_std_init: float = 0.0
    """Initial log-std of every action."""
    output_gain: float | None = None
    """Orthogonal-init gain of F_out's last layer; default 0.01 when F_out trains (NerveNet), 1.0 when frozen (Snowflake: at 0.01 a frozen F_out bounds every action mean near 0.08)."""
    frozen: bool = False
    """Snowflake: keep F_in, the type embeddings, message and output MLPs at their random initialisation; only the GRUs (and log-std and value MLP) train."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to ``[-obs_clip, obs_clip]``."""

    def __post_init__(self) -> None:
        if self.propagation_steps < 1 or self.input_dim < 1 or self.type_embedding_dim < 0:
            raise ConfigError("propagation_steps and input_dim must be >= 1")

    @classmethod
    def legacy_defaults(cls) -> dict:
        """What a saved config without ``output_gain`` (saved before it existed) stands for: a
        trained ``F_out`` at 0.01 is today's default, a frozen one at 0.01 is not (so a
        Snowflake run of then is not resumed as if it had today's gain)."""
        d = dataclasses.asdict(cls())
        del d["output_gain"]
        return cls.upgrade_dict(d)

    @classmethod
    def upgrade_dict(cls, d: dict) -> dict:
        """A saved config in today's form (``turret.persist.config.from_dict``)."""
        if "output_gain" in d:
            return dict(d)
        frozen = d.get("frozen", cls.frozen)
        return {**d, "output_gain": 0.01 if frozen else None}


@dataclasses.dataclass(frozen=True)
class SnowflakeConfig(NerveNetConfig):
    """Snowflake: NerveNet with everything but the GRU updates frozen.

    Only the default of ``frozen`` differs, so on the command line its options are
    NerveNet's (``turret train --method snowflake --nervenet.*``).
    """

    frozen: bool = True
    """Keep F_in, the type embeddings, message and output MLPs at their random initialisation (Snowflake); False is NerveNet."""


def output_gain(cfg: NerveNetConfig) -> float:
    """Gain of ``F_out``'s last layer: PPO's 0.01 for a trained output layer, so that the
    first actions are near 0 and the policy learns their scale; 1.0 for a frozen one,
    which can never learn it: its mean is ``w . tanh(...)`` with ``|w|_2`` the gain, so at
    0.01 no GRU state moves an action mean past ``0.01 * sqrt(64)``, a twelfth of
    the action range (Snowflake's Hopper at 0.01: return 30 after 300k steps)."""
    if cfg.output_gain is not None:
        return cfg.output_gain
    return 1.0 if cfg.frozen else 0.01


def node_types(morphology: Morphology) -> list[str]:
    """Each node's type from the kinematic tree (see the module docstring)."""
    n = morphology.num_nodes
    parent = np.full(n, -1)
    children = np.zeros(n, dtype=int)
    for p, c in morphology.edges:
        parent[c] = p
        children[p] += 1
    types = ["root"] + [""] * (n - 1)
    for v in range(1, n):
        if children[v] >= 2:
            types[v] = "branch"
            continue
        depth, u = 1, parent[v]
        while u > 0 and children[u] < 2:
            depth, u = depth + 1, parent[u]
        types[v] = f"limb{min(depth, MAX_LIMB_DEPTH)}"
    return types


def edge_lists(morphology: Morphology, types: list[str]) -> dict[str, tuple[list[int], list[int]]]:
    """``{edge type: (senders, receivers)}``; an edge type is ``down:<sender type>``
    (parent to child) or ``up:<sender type>``."""
    out: dict[str, tuple[list[int], list[int]]] = {}
    for p, c in morphology.edges.tolist():
        for kind, u, v in (("down", p, c), ("up", c, p)):
            senders, receivers = out.setdefault(f"{kind}:{types[u]}", ([], []))
            senders.append(u)
            receivers.append(v)
    return out


class NerveNetPolicy(nn.Module):
    """NerveNet / Snowflake actor (graph) with an MLP critic (implements ``Policy``).

    Weights are per node type and edge type (``nn.ModuleDict`` keyed by type), so the
    same modules serve any robot with those types; ``for_morphology`` binds them to
    another robot.

    Shapes:
        obs: ``[B, N, F]`` raw graph observations of the bound robot;
        ``distribution(obs)``: Normal with mean/std ``[B, A]``; ``value(obs)``: ``[B]``.
    """

    def __init__(self, info: EnvInfo, cfg: NerveNetConfig):
        super().__init__()
        if info.morphology is None or len(info.obs_shape) != 2:
            raise ConfigError(f"NerveNet needs a robot graph; {info.env_id!r} has none")
        self.cfg, self.info = cfg, info
        N, F = info.obs_shape
        H = cfg.input_dim + cfg.type_embedding_dim
        self.obs_normalizer = RunningNorm((F,), clip=cfg.obs_clip)
        types = node_types(info.morphology)
        edges = edge_lists(info.morphology, types)
        node_t = sorted(set(types))
        actuated = sorted({types[v] for v in range(1, N)})
        self.F_in = nn.ModuleDict(
            {t: mlp(F, (), cfg.input_dim, "tanh", math.sqrt(2)) for t in node_t}
        )
        self.type_embedding = nn.ParameterDict(
            {t: nn.Parameter(torch.randn(cfg.type_embedding_dim) * 0.1) for t in node_t}
        )
        self.messages = nn.ModuleDict(
            {e: mlp(H, cfg.message_hidden, H, "tanh", math.sqrt(2)) for e in sorted(edges)}
        )
        self.gru = nn.ModuleDict({t: nn.GRUCell(H, H) for t in node_t})
        self.F_out = nn.ModuleDict(
            {t: mlp(H, cfg.output_hidden, 1, "tanh", output_gain(cfg)) for t in actuated}
        )
        self.critic = mlp(N * F, cfg.value_hidden, 1, "tanh", 1.0)
        self.log_std = nn.Parameter(torch.full((info.action_dim,), float(cfg.log_std_init)))
        if cfg.frozen:  # Snowflake: only the GRUs (and the non-graph log-std and critic) train
            for part in (self.F_in, self.type_embedding, self.messages, self.F_out):
                part.requires_grad_(False)
        self._bind(info.morphology, types, edges)

    def _bind(self, morphology: Morphology, types: list[str], edges: dict) -> None:
        """Index tensors of one robot: each node's, edge's and action's type.

        A type is a position in this policy's module dicts (``F_in`` / ``gru`` for nodes,
        ``messages`` for edges, ``F_out`` for actions), whose keys may be more than this
        robot's types (``for_morphology``). Plain attributes, not buffers: they follow from
        the morphology, which the checkpoint's metadata holds; ``_indices`` moves them to
        the observations' device.
        """
        self.morphology, self.types = morphology, types
        self.node_of_action = morphology.action_nodes
        as_tensor = lambda xs: torch.tensor(xs, dtype=torch.long)  # noqa: E731
        position = lambda keys: {k: i for i, k in enumerate(keys)}  # noqa: E731
        node_pos, edge_pos, out_pos = (
            position(self.gru),
            position(self.messages),
            position(self.F_out),
        )
        self.node_type = as_tensor([node_pos[t] for t in types])  # [N]
        senders, receivers, edge_type = [], [], []
        for e, (s, r) in edges.items():
            senders += s
            receivers += r
            edge_type += [edge_pos[e]] * len(s)
        self.senders, self.receivers = as_tensor(senders), as_tensor(receivers)  # [E]
        self.edge_type = as_tensor(edge_type)  # [E]
        self.action_node = as_tensor(list(self.node_of_action))  # [A]
        self.action_type = as_tensor([out_pos[types[v]] for v in self.node_of_action])  # [A]
        in_degree = torch.zeros(morphology.num_nodes)
        in_degree.index_add_(0, self.receivers, torch.ones(len(receivers)))
        self.in_degree = in_degree.clamp_min(1.0)  # a node without neighbours aggregates 0
        self._device = torch.device("cpu")

    _INDICES = ("node_type", "senders", "receivers", "edge_type", "action_node", "action_type")

    def _indices(self, device: torch.device) -> None:
        if device != self._device:
            for name in (*self._INDICES, "in_degree"):
                setattr(self, name, getattr(self, name).to(device))
            self._device = device

    def for_morphology(self, morphology: Morphology) -> NerveNetPolicy:
        """The same weights bound to another robot (its node and edge types must be known).

        The critic is an MLP on this robot's flat observation: it is kept only for a robot
        of the same observation size. The log-std of each new joint is the mean over this
        robot's joints of the same type (over all joints for a type it lacks).

        Raises:
            ConfigError: the robot has node or edge types these weights lack, or another
                node feature set.
        """
        problem = feature_set_mismatch(self.morphology, morphology)
        if problem is not None:
            raise ConfigError(f"this NerveNet cannot act on {morphology.name!r}: {problem}")
        types = node_types(morphology)
        edges = edge_lists(morphology, types)
        missing = sorted({*types} - set(self.gru)) + sorted(set(edges) - set(self.messages))
        missing += sorted({types[v] for v in range(1, len(types))} - set(self.F_out))
        if missing:
            raise ConfigError(
                f"{morphology.name!r} has node/edge types {missing} that this NerveNet "
                f"(trained on {self.morphology.name!r}) has no weights for"
            )
        clone = object.__new__(type(self))
        nn.Module.__init__(clone)
        n, f = morphology.num_nodes, morphology.feature_dim
        clone.cfg = self.cfg
        clone.info = EnvInfo(morphology.name, (n, f), morphology.num_actuators, morphology)
        for name in (
            "obs_normalizer",
            "F_in",
            "type_embedding",
            "messages",
            "gru",
            "F_out",
            "critic",
        ):
            setattr(clone, name, getattr(self, name))
        from turret.nn.nervenet_init import log_std_by_type

        clone._bind(morphology, types, edges)
        clone.log_std = nn.Parameter(log_std_by_type(self, clone))
        return clone

    # ------------------------------------------------------------------ forward
    def node_states(self, obs: Tensor) -> Tensor:
        """``h^T [B, N, H]`` after ``T`` propagation steps (``obs`` already normalised).

        Every layer runs once for all nodes or edges with each one's type's weights
        (``turret.nn.typed``), not once per type, on node-major ``[N, B, H]`` states.
        """
        return self._node_states(obs.transpose(0, 1)).transpose(0, 1)

    def _node_states(self, x: Tensor) -> Tensor:
        """``node_states`` node-major: ``x [N, B, F]`` -> ``h^T [N, B, H]``."""
        N, B, _ = x.shape
        self._indices(x.device)
        h = torch.tanh(typed_mlp(x, gather_mlp(list(self.F_in.values()), self.node_type)))
        emb = torch.stack(list(self.type_embedding.values()))[self.node_type]  # [N, 32]
        h = torch.cat([h, emb.unsqueeze(1).expand(N, B, -1)], dim=-1)
        gru = gather_gru(list(self.gru.values()), self.node_type)
        edges = len(self.senders) > 0  # a one-node robot has no messages
        messages = gather_mlp(list(self.messages.values()), self.edge_type) if edges else None
        for _ in range(self.cfg.propagation_steps):
            agg = torch.zeros_like(h)
            if messages is not None:
                agg = agg.index_add(0, self.receivers, typed_mlp(h[self.senders], messages))
            h = typed_gru(agg / self.in_degree.view(N, 1, 1), h, gru)
        return h

    def action_mean(self, x: Tensor) -> Tensor:
        """``mu [B, A]`` from normalised observations ``x [B, N, F]``."""
        h = self._node_states(x.transpose(0, 1))[self.action_node]  # [A, B, H]
        out = typed_mlp(h, gather_mlp(list(self.F_out.values()), self.action_type))
        return out.squeeze(-1).T

    def distribution(self, obs: Tensor) -> Normal:
        mean = self.action_mean(self.obs_normalizer(obs))
        return Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)

    def value(self, obs: Tensor) -> Tensor:
        return self.critic(self.obs_normalizer(obs).flatten(1)).squeeze(-1)

    def evaluate_actions(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(log_prob, entropy, value)`` ``[B]`` each, normalising once."""
        x = self.obs_normalizer(obs)
        log_prob, ent = gaussian_log_prob_entropy(self.action_mean(x), self.log_std, actions)
        return log_prob, ent, self.critic(x.flatten(1)).squeeze(-1)

    def initialise_from(self, source: nn.Module) -> dict[str, Any]:
        """``--init-from``: copies every weight of a NerveNet/Snowflake ``source`` whose role
        exists here (see ``turret.nn.nervenet_init``).

        Raises:
            CheckpointError: ``source`` is another method's policy, or nothing fits.
        """
        from turret.nn.nervenet_init import initialise_from

        if not isinstance(source, NerveNetPolicy):
            raise CheckpointError(
                f"--init-from: the source is a {type(source).__name__}, not a NerveNet or "
                "Snowflake policy; fine-tune from a run of --method nervenet or snowflake"
            )
        return initialise_from(self, source)


register_method(
    MethodSpec(
        name="nervenet",
        obs_mode="graph",
        config_cls=NerveNetConfig,
        factory=NerveNetPolicy,
        description="NerveNet: typed message passing with GRU updates (Wang et al. 2018)",
    )
)
register_method(
    MethodSpec(
        name="snowflake",
        obs_mode="graph",
        config_cls=SnowflakeConfig,
        factory=NerveNetPolicy,
        description="Snowflake: NerveNet with all but the GRUs frozen (Blake et al. 2021)",
    )
)
