"""One structured policy for several robots at once: the ``turret`` method on a robot set.

Every weight of ``TurretPolicy`` with a per-joint action decoder reads any robot's graph,
so one network serves a whole set (``turret.envs.robot_set``). ``MultiRobotPolicy`` reads
the set's padded observations ``[B, N + 1, F]`` (nodes, then the header naming each
sample's robot), gives each sample its robot's graph and node mask, and masks the padded
actions out of every log-probability and entropy (``MaskedNormal``): a sample's actions,
values and gradients are exactly those of its robot's own ``TurretPolicy``
(``tests/test_multi_robot.py``). Shared by all robots: ``G``, both heads and the
observation normaliser (one mean and variance per feature slot, updated with the real
nodes only). Each robot keeps its own ``log_std`` row, as each single-robot run has its
own: ``log_std [K, A]``.

Without ``adjacency`` the methods read the set's padded observations; with another robot's
``adjacency`` (a transfer reading a target) they behave as ``TurretPolicy``'s.
``for_morphology`` (and ``--init-from``) give the plain policy of one robot, with that
robot's std if it is in the set and the mean of every robot's otherwise (``log_std_for``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.distributions import Normal

from turret.algos.ppo_math import masked_gaussian_log_prob_entropy
from turret.envs.morphology import Morphology
from turret.envs.robot_set import RobotSet, split_header
from turret.errors import ConfigError
from turret.nn.config import StructuredConfig
from turret.nn.gat import Graph, NeighbourTable, prepare_graph
from turret.nn.mlp import LateralFn
from turret.nn.structured import TurretPolicy


class MaskedNormal(Normal):
    """A diagonal Gaussian over padded actions: a padded action adds nothing to
    ``log_prob`` or ``entropy`` (their sums over the last dim are the real actions')."""

    def __init__(self, loc: Tensor, scale: Tensor, mask: Tensor):
        super().__init__(loc, scale, validate_args=False)
        self.mask = mask.to(loc.dtype)

    def log_prob(self, value: Tensor) -> Tensor:
        return super().log_prob(value) * self.mask

    def entropy(self) -> Tensor:
        return super().entropy() * self.mask


class MultiRobotPolicy(TurretPolicy):
    """``TurretPolicy`` on a ``RobotSet``'s padded batches (see the module docstring).

    Attributes:
        robots: The set.
        log_std: ``[K, A]`` each robot's log-std (entries beyond a robot's ``A_k`` unused).
    """

    def __init__(self, robots: RobotSet, cfg: StructuredConfig):
        if cfg.action_decoder == "global":
            raise ConfigError(
                "training on several robots needs a per-joint action decoder (one head for "
                "every joint of any graph): add --model.action-decoder per_joint_local (or "
                "per_joint)"
            )
        if not cfg.readout_mask:
            raise ConfigError(
                "training on several robots needs the readout to mask padded nodes (their "
                "zero rows would enter every smaller robot's s_emb): drop "
                "--model.no-readout-mask"
            )
        first = robots.morphologies[0]
        super().__init__(first, first.num_actuators, cfg)
        self.robots = robots
        self.log_std = nn.Parameter(
            torch.full((robots.num_robots, robots.max_actions), float(cfg.log_std_init))
        )
        node_mask = torch.from_numpy(robots.node_mask())
        graph = prepare_graph(torch.from_numpy(robots.adjacency()), node_mask)
        self.register_buffer("_set_node_mask", node_mask, persistent=False)
        self.register_buffer(
            "_set_action_mask", torch.from_numpy(robots.action_mask()), persistent=False
        )
        self.register_buffer("_set_bias", graph.bias, persistent=False)
        self.register_buffer("_set_nb_index", graph.table.index, persistent=False)
        self.register_buffer("_set_nb_bias", graph.table.bias, persistent=False)

    # ----------------------------------------------------------------- the padded batch

    def _unpack(self, obs: Tensor) -> tuple[Tensor, Tensor, Graph, Tensor]:
        """``(nodes [B, N, F], robot [B], each sample's Graph, node mask [B, N])``."""
        nodes, index = split_header(obs)
        if nodes.shape[-2] != self.robots.max_nodes:
            raise ValueError(
                f"observations have {obs.shape[-2]} rows, but the padded observations of "
                f"{'+'.join(self.robots.names)} have {self.robots.max_nodes + 1}; to read "
                "another robot pass adjacency=adjacency_tensor(its_morphology)."
            )
        robot = index.long()
        table = NeighbourTable(self._set_nb_index[robot], self._set_nb_bias[robot])
        return nodes, robot, Graph(self._set_bias[robot], table), self._set_node_mask[robot]

    def update_obs_normalizer(self, obs: Tensor) -> None:
        """PPO's normaliser update: the real nodes of a padded batch ``[..., N + 1, F]``."""
        nodes, _, _, mask = self._unpack(obs.reshape(-1, *obs.shape[-2:]))
        self.obs_normalizer.update(nodes[mask])

    def _padded_mean(self, obs: Tensor, lateral: LateralFn | None) -> tuple[Tensor, Tensor]:
        """``(action means [B, A] with padded ones 0, robot [B])``."""
        nodes, robot, graph, mask = self._unpack(obs)
        mean = self.actor(self.normalize(nodes), graph, mask, lateral)
        return mean * self._set_action_mask[robot], robot

    def distribution(self, obs, adjacency=None, node_mask=None, lateral=None) -> Normal:
        """``MaskedNormal`` over ``[B, A]`` (padded actions: mean 0, std 1, no log-prob)."""
        if adjacency is not None:
            return super().distribution(obs, adjacency, node_mask, lateral)
        mean, robot = self._padded_mean(obs, lateral)
        action_mask = self._set_action_mask[robot]
        log_std = self.log_std[robot] * action_mask
        return MaskedNormal(mean, log_std.exp(), action_mask)

    def action_mean(self, obs, adjacency=None, node_mask=None, lateral=None) -> Tensor:
        if adjacency is not None:
            return super().action_mean(obs, adjacency, node_mask, lateral)
        return self._padded_mean(obs, lateral)[0]

    def value(self, obs, adjacency=None, node_mask=None, lateral=None) -> Tensor:
        if adjacency is not None:
            return super().value(obs, adjacency, node_mask, lateral)
        nodes, _, graph, mask = self._unpack(obs)
        return self.critic(self.normalize(nodes), graph, mask, lateral).squeeze(-1)

    def evaluate_actions_and_mean(
        self, obs: Tensor, actions: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(log_prob [B], entropy [B], value [B], means [B, A])`` over each sample's own
        actions (the padded ones count for nothing)."""
        nodes, robot, graph, mask = self._unpack(obs)
        x = self.normalize(nodes)
        s_emb, head_in = self.actor.features(x, graph, mask)
        action_mask = self._set_action_mask[robot]
        mean = self.actor.head(head_in) * action_mask
        s_val = s_emb if self.shared_representation else self.critic.embed(x, graph, mask)
        log_prob, entropy = masked_gaussian_log_prob_entropy(
            mean, self.log_std[robot], actions, action_mask
        )
        return log_prob, entropy, self.critic.head(s_val).squeeze(-1), mean

    # ----------------------------------------------------------------- one robot

    def log_std_for(self, morphology: Morphology) -> Tensor:
        """``[A_m]`` the log-std a policy of one robot starts with: its row where the robot
        is in the set, else the mean over every robot's real actions."""
        k = self.robots.index(morphology.name)
        if k is not None and self.robots.morphologies[k].num_actuators == morphology.num_actuators:
            return self.log_std[k, : morphology.num_actuators].detach().clone()
        real = self.log_std.detach()[self._set_action_mask]
        return torch.full((morphology.num_actuators,), float(real.mean()))
