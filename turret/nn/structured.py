"""TURRET's structured policy network (Yang et al., AAAI 2024, §"Structured Policy Network").

A robot's state is its morphology graph with node observations ``x_v`` (SPEC §2). The
network has four parts, named as in the paper:

    h_v^0      = F_in(x_v)                                   per-node MLP
    h_v^{k+1}  = ELU(sum_u alpha_vu^{k+1} W^{k+1} h_u^k),    P: K multi-head GAT layers
    s_emb      = F_read(H) = 1/k sum_k [DECODER(ENCODER(H))]_k   Set Transformer readout
    mu         = F_out(s_emb)                                MLP to all action means

``G = F_read . P . F_in`` is the *representation model*: it maps any robot's graph to one
``s_emb`` in a space shared by all robots, which the transfer (SPEC §4) compares across
source networks. The value network has the same structure and, in the ``paper`` preset,
its own parameters; the project's default ``lean`` preset feeds the value head from the
actor's ``G`` and puts ``F_read``'s PMA directly on ``P``'s output (``PRESETS``). The
action std is a trainable state-independent vector.

Deviations (SPEC §3): the readout masks padded rows out of attention (``readout_mask``;
False reproduces the paper's zero rows), and ``F_out``'s hidden pre-activations are
exposed and can be mixed (``lateral``) for the transfer.

API for transfer and for running on another robot's graph: see ``TurretPolicy`` and
``docs/structured_policy.md``.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal, NamedTuple

import torch
import tyro
from torch import Tensor, nn
from torch.distributions import Normal

from turret.algos.normalize import RunningNorm
from turret.algos.policy import EnvInfo, MethodSpec, register_method
from turret.algos.ppo_math import gaussian_log_prob_entropy
from turret.envs.morphology import Morphology
from turret.errors import ConfigError
from turret.nn.gat import (  # graph_bias: re-exported, part of the documented API
    Graph,
    NeighbourTable,
    Propagation,
    graph_bias,  # noqa: F401
    prepare_graph,
)
from turret.nn.mlp import MLP, Activation, LateralFn
from turret.nn.set_transformer import SetTransformerReadout

#: Names of ``StructuredConfig.preset``.
PRESET_NAMES = ("lean", "paper")

#: What each preset sets; every other field keeps its own default in both. ``paper`` is
#: SPEC §3's network exactly as it was before presets existed (the zoo's policies);
#: ``lean`` is the project default, the measured trade-off of docs/structured_policy.md:
#: one ``G`` for actor and critic and ``F_read``'s PMA straight on ``P``'s output.
PRESETS: dict[str, dict[str, object]] = {
    "lean": {"shared_representation": True, "readout_encoder_layers": 0},
    "paper": {"shared_representation": False, "readout_encoder_layers": 2},
}


@dataclasses.dataclass(frozen=True)
class StructuredConfig:
    """Sizes and choices of the structured network (``preset`` fills the fields left unset)."""

    preset: Literal["lean", "paper"] = "lean"
    """Network preset: lean (project default: one G shared by actor and critic, readout PMA directly on P's output; 1.9-3.3x faster to train) or paper (SPEC §3 exactly, as the zoo was trained). Explicit --model.* options override it."""
    shared_representation: bool | None = None
    """One G feeding both the actor's F_out and the value head (default: from preset; lean True, paper False)."""
    hidden: int = 64
    """Node width ``D``: output of ``F_in``, of every layer of ``P``, and of ``F_read``."""
    in_hidden: tuple[int, ...] = ()
    """Hidden widths of ``F_in`` (empty: one linear layer ``F -> D`` plus activation)."""
    propagation: Annotated[
        Literal["attention", "mean"], tyro.conf.arg(aliases=("--propagation",))
    ] = "attention"
    """``P``'s layer: GAT (TURRET) or mean aggregation (the "w/o attention" ablation)."""
    num_layers: int = 3
    """Number ``K`` of propagation layers."""
    heads: int = 4
    """Attention heads per GAT layer."""
    head_combine: Literal["mean", "concat"] = "concat"
    """Combine GAT heads by concat (each head ``D / heads`` wide; GAT's hidden-layer form, 4x cheaper) or by mean (each head ``D`` wide). SPEC §3 allows either."""
    negative_slope: float = 0.2
    """LeakyReLU slope of the GAT attention scores."""
    readout_heads: int = 4
    """Attention heads of every Set Transformer block in ``F_read``."""
    readout_encoder_layers: int | None = None
    """SABs in F_read's encoder; 0 puts the PMA directly on P's output (default: from preset; lean 0, paper 2)."""
    readout_seeds: int = 4
    """PMA seeds ``k``; ``s_emb`` is the mean over the ``k`` decoder outputs."""
    readout_decoder_layers: int = 1
    """SABs after the PMA in ``F_read``'s decoder."""
    readout_layer_norm: bool = True
    """LayerNorms inside the Set Transformer blocks (Lee et al.'s MAB equation)."""
    readout_mask: bool = True
    """Mask padded rows out of ``F_read`` (SPEC deviation); False feeds them as zero rows."""
    s_emb_dim: int = 64
    """Width of the state embedding ``s_emb``."""
    out_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of ``F_out`` and of the value head (lateral mixing acts on these)."""
    activation: Activation = "tanh"
    """Activation of ``F_in`` and of the hidden layers of ``F_out`` / value head."""
    log_std_init: float = 0.0
    """Initial value of the trainable log-std vector."""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ConfigError(
                f"unknown preset {self.preset!r}; choose one of {', '.join(PRESET_NAMES)} "
                "(--model.preset)"
            )
        # Fields left at None take the preset's value; the stored config is always concrete,
        # so config.json and checkpoints say exactly which network was built.
        for name, value in PRESETS[self.preset].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        if self.propagation not in ("attention", "mean"):
            raise ConfigError(
                f"propagation must be 'attention' or 'mean', got {self.propagation!r}"
            )
        if self.head_combine not in ("mean", "concat"):
            raise ConfigError(f"head_combine must be 'mean' or 'concat', got {self.head_combine!r}")
        if self.head_combine == "concat" and self.hidden % self.heads:
            raise ConfigError(
                f"head_combine='concat' needs hidden ({self.hidden}) divisible by heads "
                f"({self.heads}); change one of them or use head_combine='mean'."
            )
        if self.hidden % self.readout_heads:
            raise ConfigError(
                f"hidden ({self.hidden}) must be divisible by readout_heads ({self.readout_heads})."
            )
        if min(self.num_layers, self.heads, self.readout_seeds, self.hidden, self.s_emb_dim) < 1:
            raise ConfigError("num_layers, heads, readout_seeds, hidden and s_emb_dim must be >= 1")
        if min(self.readout_encoder_layers, self.readout_decoder_layers) < 0:
            raise ConfigError("readout_encoder_layers and readout_decoder_layers must be >= 0")

    @classmethod
    def from_preset(cls, name: str, **overrides: object) -> StructuredConfig:
        """The ``name`` preset with ``overrides`` applied (``--model.preset NAME --model.X``)."""
        return cls(preset=name, **overrides)

    @classmethod
    def legacy_defaults(cls) -> dict:
        """What a config written before presets existed stands for: ``paper`` in full.

        Every earlier run, checkpoint and zoo entry was SPEC §3's network; a key it lacks
        (``preset``, ``shared_representation``) means the paper's value, not today's default.
        """
        return dataclasses.asdict(cls(preset="paper"))

    @classmethod
    def upgrade_dict(cls, d: dict) -> dict:
        """A saved config in today's form: one written before presets gets ``legacy_defaults``."""
        return {**cls.legacy_defaults(), **d} if "preset" not in d else dict(d)

    @classmethod
    def from_dict(cls, d: dict) -> StructuredConfig:
        """Inverse of ``dataclasses.asdict`` (JSON lists become tuples); see ``upgrade_dict``."""
        d = cls.upgrade_dict(d)
        for key in ("in_hidden", "out_hidden"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


def adjacency_tensor(morphology: Morphology) -> Tensor:
    """Bool ``[N, N]`` neighbour mask of a robot, with self loops."""
    return torch.from_numpy(morphology.adjacency(self_loops=True))


class RepresentationModel(nn.Module):
    """``G = F_read . P . F_in``: node observations of any robot -> ``s_emb``.

    Args:
        feature_dim: Node feature width ``F`` (same for every robot, SPEC §2).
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
        out_channels: ``A`` for the actor, ``1`` for the critic.
        cfg: Network config.
        output_gain: Orthogonal-init gain of the head's output layer (0.01 actor, 1 critic).
        shared_G: Another net's ``G`` to read through instead of an own one
            (``shared_representation``): it is used, not owned, so its parameters appear
            once, under the owner, in ``parameters()`` and ``state_dict()``.

    Shapes: normalised ``x [B, N, F]`` -> ``[B, out_channels]``.
    """

    def __init__(
        self,
        feature_dim: int,
        out_channels: int,
        cfg: StructuredConfig,
        output_gain: float,
        shared_G: RepresentationModel | None = None,
    ):
        super().__init__()
        if shared_G is None:
            self.G = RepresentationModel(feature_dim, cfg)
        else:  # a plain attribute, not a submodule (see Args)
            object.__setattr__(self, "G", shared_G)
        self.F_out = MLP(
            cfg.s_emb_dim, cfg.out_hidden, out_channels, cfg.activation, output_gain=output_gain
        )

    def embed(self, x: Tensor, adjacency: Tensor, node_mask: Tensor | None = None) -> Tensor:
        """``s_emb = G(x)``, ``[B, s_emb_dim]``."""
        return self.G(x, adjacency, node_mask)

    def head(self, s_emb: Tensor, lateral: LateralFn | None = None) -> Tensor:
        """``F_out(s_emb)`` with optional lateral mixing of its hidden pre-activations."""
        return self.F_out(s_emb, lateral)

    def hidden_preactivations(self, s_emb: Tensor) -> list[Tensor]:
        """``[z^0, ..., z^{J-1}]`` of the head on ``s_emb`` (a source's ``z_i^j``)."""
        return self.F_out.hidden_preactivations(s_emb)

    def run(
        self,
        x: Tensor,
        adjacency: Tensor,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> NetOutput:
        """One pass returning output, ``s_emb`` and the head's pre-activations."""
        s_emb = self.G(x, adjacency, node_mask)
        out, hidden = self.F_out.forward_with_hidden(s_emb, lateral)
        return NetOutput(out, s_emb, hidden)

    def forward(
        self,
        x: Tensor,
        adjacency: Tensor,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> Tensor:
        return self.F_out(self.G(x, adjacency, node_mask), lateral)


class TurretPolicy(nn.Module):
    """The ``turret`` method: structured actor and critic, Gaussian actions (``Policy``).

    Every public method takes *raw* observations except ``embed`` (normalised, as the
    transfer applies each source's own normaliser first). ``adjacency`` / ``node_mask``
    default to the robot the policy was built for; pass another robot's
    ``adjacency_tensor(morphology)`` (and a node mask for padded batches) to read its
    graph. The actor's output width stays this robot's ``A``.

    Attributes:
        obs_normalizer: ``RunningNorm((F,))``, per feature slot, shared over nodes.
        actor: ``StructuredNet`` with ``out_channels = A`` (``actor.G``, ``actor.F_out``).
        critic: ``StructuredNet`` with ``out_channels = 1``: its own ``G``, or with
            ``cfg.shared_representation`` the actor's (``critic.G is actor.G``; its
            parameters are saved once, as ``actor.G.*``).
        log_std: ``[A]`` trainable log standard deviation.
        adjacency: Bool ``[N, N]`` buffer of the bound robot (not saved in state_dict).
    """

    def __init__(self, morphology: Morphology, action_dim: int, cfg: StructuredConfig):
        super().__init__()
        F_dim = morphology.feature_dim
        self.cfg = cfg
        self.morphology = morphology
        self.obs_normalizer = RunningNorm((F_dim,))
        self.actor = StructuredNet(F_dim, action_dim, cfg, output_gain=0.01)
        shared = self.actor.G if cfg.shared_representation else None
        self.critic = StructuredNet(F_dim, 1, cfg, output_gain=1.0, shared_G=shared)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(cfg.log_std_init)))
        adjacency = adjacency_tensor(morphology)
        self.register_buffer("adjacency", adjacency, persistent=False)
        # The bound robot's graph, prepared once (buffers, so that .to(device) moves it).
        graph = prepare_graph(adjacency)
        self.register_buffer("_bias", graph.bias, persistent=False)
        self.register_buffer("_nb_index", graph.table.index, persistent=False)
        self.register_buffer("_nb_bias", graph.table.bias, persistent=False)

    @property
    def shared_representation(self) -> bool:
        """True when actor and critic read one ``G`` (``critic.G is actor.G``)."""
        return self.critic.G is self.actor.G

    @property
    def graph(self) -> Graph:
        """The bound robot's prepared graph (``prepare_graph(self.adjacency)``)."""
        return Graph(self._bias, NeighbourTable(self._nb_index, self._nb_bias))

    def _graph(self, x: Tensor, adjacency: Tensor | None, node_mask: Tensor | None) -> Graph:
        """The ``P`` mask for a call: the cached one for the bound robot, else computed."""
        if adjacency is None:
            if x.shape[-2] != self.adjacency.shape[0]:
                raise ValueError(
                    f"observations have {x.shape[-2]} nodes but this policy was built for "
                    f"'{self.morphology.name}' with {self.adjacency.shape[0]}; to read another "
                    "robot pass adjacency=adjacency_tensor(its_morphology)."
                )
            if node_mask is None:
                return self.graph
            adjacency = self.adjacency
        return prepare_graph(adjacency, node_mask)

    def normalize(self, obs: Tensor) -> Tensor:
        """Raw ``[B, N, F]`` -> normalised with this policy's own statistics."""
        return self.obs_normalizer(obs)

    def embed(
        self, obs_norm: Tensor, adjacency: Tensor | None = None, node_mask: Tensor | None = None
    ) -> Tensor:
        """The actor's ``s_emb = G(x)`` ``[B, s_emb_dim]`` of normalised observations."""
        return self.actor.embed(obs_norm, self._graph(obs_norm, adjacency, node_mask), node_mask)

    def distribution(
        self,
        obs: Tensor,
        adjacency: Tensor | None = None,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> Normal:
        """``Normal(F_out(G(x)), exp(log_std))`` over ``[B, A]``."""
        mean = self.actor(
            self.normalize(obs), self._graph(obs, adjacency, node_mask), node_mask, lateral
        )
        return Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)

    def value(
        self,
        obs: Tensor,
        adjacency: Tensor | None = None,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> Tensor:
        """State values ``[B]``."""
        out = self.critic(
            self.normalize(obs), self._graph(obs, adjacency, node_mask), node_mask, lateral
        )
        return out.squeeze(-1)

    def evaluate_actions(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(log_prob, entropy, value)``, each ``[B]``, normalising ``obs`` once (PPO hook).

        Equals ``distribution(obs).log_prob(actions).sum(-1)``, ``.entropy().sum(-1)`` and
        ``value(obs)`` on the bound robot.
        """
        x = self.normalize(obs)
        s_emb = self.actor.embed(x, self.graph)
        mean = self.actor.head(s_emb)
        s_val = s_emb if self.shared_representation else self.critic.embed(x, self.graph)
        log_prob, entropy = gaussian_log_prob_entropy(mean, self.log_std, actions)
        return log_prob, entropy, self.critic.head(s_val).squeeze(-1)

    def actor_outputs(
        self,
        obs_norm: Tensor,
        adjacency: Tensor | None = None,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> NetOutput:
        """Actor pass on normalised obs: ``(mean [B, A], s_emb, F_out pre-activations)``."""
        return self.actor.run(
            obs_norm, self._graph(obs_norm, adjacency, node_mask), node_mask, lateral
        )

    def critic_outputs(
        self,
        obs_norm: Tensor,
        adjacency: Tensor | None = None,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
        actor_s_emb: Tensor | None = None,
    ) -> NetOutput:
        """Critic pass on normalised obs: ``(value [B, 1], critic s_emb, pre-activations)``.

        With a shared representation the critic's ``s_emb`` is the actor's: pass the
        actor's ``actor_s_emb`` of the same observations to skip computing it again.
        """
        if actor_s_emb is not None and self.shared_representation:
            out, hidden = self.critic.F_out.forward_with_hidden(actor_s_emb, lateral)
            return NetOutput(out, actor_s_emb, hidden)
        return self.critic.run(
            obs_norm, self._graph(obs_norm, adjacency, node_mask), node_mask, lateral
        )


def make_turret_policy(env_info: EnvInfo, cfg: StructuredConfig | None = None) -> TurretPolicy:
    """Factory of the ``turret`` method (``factory(env_info, model_config) -> Policy``)."""
    cfg = cfg or StructuredConfig()
    m = env_info.morphology
    if m is None:
        raise ConfigError(
            f"method 'turret' needs a robot graph, but {env_info.env_id} has no morphology; "
            "use a turret robot (turret.make) or an MJCF file with motor-driven hinges."
        )
    if tuple(env_info.obs_shape) != (m.num_nodes, m.feature_dim):
        raise ConfigError(
            f"method 'turret' needs graph observations of shape ({m.num_nodes}, "
            f"{m.feature_dim}) for {env_info.env_id}, got {tuple(env_info.obs_shape)}; "
            "create the env with obs_mode='graph'."
        )
    if env_info.action_dim != m.num_actuators:
        raise ConfigError(
            f"{env_info.env_id}: action_dim {env_info.action_dim} does not match the "
            f"morphology's {m.num_actuators} actuators."
        )
    return TurretPolicy(m, env_info.action_dim, cfg)


register_method(
    MethodSpec(
        name="turret",
        obs_mode="graph",
        config_cls=StructuredConfig,
        factory=make_turret_policy,
        description="TURRET structured policy: GAT propagation + Set Transformer readout "
        "(no transfer)",
    )
)
