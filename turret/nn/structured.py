"""TURRET's structured policy network (Yang et al., AAAI 2024, §"Structured Policy Network").

A robot's state is its morphology graph with node observations ``x_v`` (docs/spec.md §2). The
network has four parts, named as in the paper:

    h_v^0      = F_in(x_v)                                   per-node MLP
    h_v^{k+1}  = ELU(sum_u alpha_vu^{k+1} W^{k+1} h_u^k),    P: K multi-head GAT layers
    s_emb      = F_read(H) = 1/k sum_k [DECODER(ENCODER(H))]_k   Set Transformer readout
    mu         = F_out(s_emb)                                MLP to all action means

``G = F_read . P . F_in`` is the *representation model*: it maps any robot's graph to one
``s_emb`` in a space shared by all robots, which the transfer (docs/spec.md §4) compares across
source networks. The value network has the same structure and, in the ``paper`` preset,
its own parameters; the project's default ``lean`` preset feeds the value head from the
actor's ``G`` and puts ``F_read``'s PMA directly on ``P``'s output (``PRESETS``). The
action std is a trainable state-independent vector.

Deviations (docs/spec.md §3): the readout masks padded rows out of attention (``readout_mask``;
False reproduces the paper's zero rows), and ``F_out``'s hidden pre-activations are
exposed and can be mixed (``lateral``) for the transfer.

The parts (``RepresentationModel`` = ``G``, ``StructuredNet`` = ``G`` + head) are built in
``turret.nn.structured_net`` and re-exported here; this module composes them into
``TurretPolicy``, the ``turret`` method on one robot (``turret.nn.turret_method`` registers
the method). API for transfer and for running on another robot's graph: see
``TurretPolicy`` and ``docs/structured_policy.md``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.distributions import Normal

from turret.algos.normalize import RunningNorm
from turret.algos.policy import EnvInfo
from turret.algos.ppo_math import gaussian_log_prob_entropy
from turret.envs.features import feature_set_mismatch
from turret.envs.morphology import Morphology
from turret.errors import ConfigError
from turret.nn.config import PRESET_NAMES, PRESETS, StructuredConfig  # noqa: F401 (re-exported)
from turret.nn.gat import (  # graph_bias: re-exported, part of the documented API
    Graph,
    NeighbourTable,
    graph_bias,  # noqa: F401
    prepare_graph,
)
from turret.nn.mlp import LateralFn

# The network's parts live in structured_net; re-exported here, where the API always was.
from turret.nn.structured_net import (
    NetOutput,
    RepresentationModel,
    StructuredNet,
    adjacency_tensor,
)


class TurretPolicy(nn.Module):
    """The ``turret`` method: structured actor and critic, Gaussian actions (``Policy``).

    Every public method takes *raw* observations except ``embed`` (normalised, as the
    transfer applies each source's own normaliser first). ``adjacency`` / ``node_mask``
    default to the robot the policy was built for; pass another robot's
    ``adjacency_tensor(morphology)`` (and a node mask for padded batches) to read its
    graph. The actor's output width stays this robot's ``A``, except with the per-joint
    decoders (``action_decoder="per_joint"`` or ``"per_joint_local"``), which give one action
    per joint of the graph it reads (``action_mean``).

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
        self.actor = StructuredNet(
            F_dim, action_dim, cfg, output_gain=0.01,
            per_joint=cfg.action_decoder != "global",
            joint_context=cfg.action_decoder == "per_joint",
        )  # fmt: skip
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

    def for_morphology(self, morphology: Morphology) -> TurretPolicy:
        """This policy's weights on another robot, for a zero-shot evaluation: a new policy
        for ``morphology`` initialised from this one (``turret.nn.init_from``); with a
        per-joint ``action_decoder`` every weight transfers.

        Raises:
            ConfigError: ``morphology`` has another node feature set, or something would
                stay freshly initialised (the global decoder's output layer for another
                number of actions): not this policy any more.
        """
        from turret.errors import ConfigError

        problem = feature_set_mismatch(self.morphology, morphology)
        if problem is not None:
            raise ConfigError(f"this policy cannot act on {morphology.name!r}: {problem}")

        other = TurretPolicy(morphology, morphology.num_actuators, self.cfg).to(self._bias.device)
        report = other.initialise_from(self)
        if report["fresh"]:
            raise ConfigError(
                f"this policy cannot act on {morphology.name!r} as it is: {report['fresh'][:3]} "
                "would be freshly initialised (the global action decoder has one output per "
                "action of its own robot); a policy trained with --model.action-decoder "
                "per_joint drives any robot (so does per_joint_local)"
            )
        return other

    def compile_for_training(self) -> int:
        """``--compile``: ``torch.compile`` this policy's representation models ``G`` in
        place (the same math; PyTorch compiles on the first call of each input shape).
        Returns how many were compiled."""
        models = {id(m): m for m in self.modules() if isinstance(m, RepresentationModel)}
        for m in models.values():
            m.compile()
        return len(models)

    def initialise_from(self, source: nn.Module, parts: str = "all") -> dict:
        """``--init-from``: copies ``source``'s weights where they fit (``turret.nn.init_from``;
        ``parts="G"``: only the representation models and the normaliser; ``"std"``: only
        the log-std)."""
        from turret.nn.init_from import initialise_from

        return initialise_from(self, source, parts)

    def value_parameters(self) -> list[nn.Parameter]:
        """The value network's own parameters: its head, and its ``G`` where it has one
        (``--ppo.value-warmup`` trains only these)."""
        own = list(self.critic.F_out.parameters())
        return own if self.shared_representation else own + list(self.critic.G.parameters())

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
        """``Normal(F_out(G(x)), exp(log_std))`` over ``[B, A]``.

        Raises:
            ValueError: a per-joint decoder read a graph with another number of joints than
                this robot's ``A`` (its std is this robot's): use ``action_mean`` there.
        """
        mean = self.action_mean(obs, adjacency, node_mask, lateral)
        if mean.shape[-1] != self.log_std.numel():
            raise ValueError(
                f"this graph has {mean.shape[-1]} joints, but the policy's std is that of "
                f"'{self.morphology.name}' ({self.log_std.numel()} actions); on another robot "
                "use action_mean(obs, adjacency=...) and a std of your choice."
            )
        return Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)

    def action_mean(
        self,
        obs: Tensor,
        adjacency: Tensor | None = None,
        node_mask: Tensor | None = None,
        lateral: LateralFn | None = None,
    ) -> Tensor:
        """``F_out(G(x))``: ``[B, A]`` action means; with a per-joint ``action_decoder``
        ``[B, N - 1]`` on any robot's graph (one per joint node; ignore padded ones)."""
        return self.actor(
            self.normalize(obs), self._graph(obs, adjacency, node_mask), node_mask, lateral
        )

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
        return self.evaluate_actions_and_mean(obs, actions)[:3]

    def evaluate_actions_and_mean(
        self, obs: Tensor, actions: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``evaluate_actions`` plus the action means ``[B, A]`` it computed (for a loss on
        them, as a transfer's distillation toward its sources)."""
        x = self.normalize(obs)
        s_emb, head_in = self.actor.features(x, self.graph)
        mean = self.actor.head(head_in)
        s_val = s_emb if self.shared_representation else self.critic.embed(x, self.graph)
        log_prob, entropy = gaussian_log_prob_entropy(mean, self.log_std, actions)
        return log_prob, entropy, self.critic.head(s_val).squeeze(-1), mean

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
    """The ``turret`` method's policy for one robot (``turret.nn.turret_method``)."""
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
