"""TURRET's adaptive multi-source policy transfer (method ``turret-transfer``, docs/spec.md §4).

The target robot's policy is a ``TurretPolicy`` trained with PPO. N frozen source
``TurretPolicy``s, trained on other robots, read the *target's* graph (each through its own
normaliser) and give their state embeddings ``s_emb_i`` and their own ``F_out`` / value-head
pre-activations ``z_i^j``. Per state,

    omega = softmax(1 / (||s_emb - s_emb_i||^2 + eps))            (the target's actor G)
    z^j  <- p * z^j + (1 - p) * sum_i omega_i z_i^j                every hidden layer j

in the target's ``F_out`` and in its value head; output layers stay the target's own
(``mix_output`` mixes the action means too, an extension for the transfer study). ``p``
rises linearly from ``p_start`` to 1 over the first ``p_ramp_fraction`` of training; at
``p = 1`` the policy is exactly the target network and the sources are no longer run.

Choices the paper leaves open: ``omega`` is a measurement, so it is detached (the target's
``G`` is not trained through the weights); the value head mixes with the same ``omega`` as
the policy (one weight per state, the quantity ``turret omega`` plots), using each source's
own critic pre-activations (for a source with a shared representation, its value head
reads the ``s_emb_i`` of its one ``G``). Sources and target may be of either preset
(``lean`` / ``paper``): only the head widths must match. The sources' outputs for a
rollout batch are computed once and cached for the PPO epochs (``rollout_aux``): they are
fixed functions of the observation.

Options for the transfer study, all off in the paper's formula: ``lateral=
"additive"`` (``z + (1 - p) sum_i omega_i z_i``, so the target's own layers get full
gradients while p is small), ``adapters`` (learned ``U_i^j``, identity at the start, on
each source's hidden pre-activations) and ``learn_p`` (CAT/MIKT's learned independence,
floored by the schedule); see ``turret.transfer.weights``.

Kickstarting (``kickstart > 0``, the ``multi`` preset; Schmitt et al. 2018), beside a target
that acts alone (p = 1): PPO's loss gains ``beta * sum_i omega_i KL(pi_i || pi)`` toward the
sources' action means on the rollout's states, ``beta`` falling linearly to 0 over the first
``kickstart_fraction`` of training; ``omega`` is a softmax over the sources' standardised
returns on the target (measured once, before training), or per state that prior moved toward
the source whose value head expects most (``kickstart_omega="value"``). The sources' means
and values are computed once per rollout (``rollout_aux``) and the loss reuses the target
means of ``evaluate_actions``.

Ablations: ``weighting="performance"`` (paper's *w/o distance*) replaces omega with a
state-independent softmax over each source's mean return on the target (measured by
rolling out the target with only that source's lateral input, as CAT does);
``propagation="mean"`` in the target config (*w/o attention*) swaps GAT for mean
aggregation in the target.
"""

from __future__ import annotations

import logging
import math

import torch
from torch import Tensor, nn
from torch.distributions import Normal

from turret.algos.ppo_math import gaussian_log_prob_entropy
from turret.nn.structured import TurretPolicy
from turret.transfer.config import TransferConfig
from turret.transfer.weights import (
    adapt,
    distillation_loss,
    embedding_sq_distances,
    entropy,
    kickstart_weight,
    lateral_mix,
    learned_p,
    p_schedule,
    performance_weights,
    transfer_weights,
    value_weights,
)

log = logging.getLogger(__name__)


class TransferPolicy(nn.Module):
    """A target ``TurretPolicy`` with lateral connections from frozen sources (``Policy``).

    Args:
        target: The target robot's policy (trained).
        sources: Frozen source policies (any robots); their ``F_out`` and value-head hidden
            widths and ``s_emb`` width must equal the target's (checked by the factory).
        source_names: One label per source, for metrics and plots.
        cfg: Transfer settings (schedule, weighting).
        env_id: The target env id (used only by the performance weighting's rollouts).
        env_kwargs: The target env's constructor arguments (for the same rollouts).

    Shapes: raw observations ``[B, N, F]`` of the target robot.
    """

    def __init__(
        self,
        target: TurretPolicy,
        sources: list[TurretPolicy],
        source_names: list[str],
        cfg: TransferConfig,
        env_id: str,
        env_kwargs: dict | None = None,
    ):
        super().__init__()
        self.target = target
        self.sources = nn.ModuleList(sources)
        for param in self.sources.parameters():
            param.requires_grad_(False)
        self.sources.eval()
        self.source_names = list(source_names)
        self.cfg = cfg
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.obs_normalizer = target.obs_normalizer
        # Saved so that a resumed run continues exactly (p and the ablation's weights).
        self.register_buffer("p", torch.tensor(float(cfg.p_start)))
        self.register_buffer("perf_omega", torch.full((len(sources),), 1.0 / len(sources)))
        self.register_buffer("perf_evaluations", torch.tensor(0, dtype=torch.int64))
        self._eval_env = None
        self.init_report: dict | None = None
        """What ``TransferConfig.init_target`` copied into the target (``RUN/init_from.json``)."""
        self.changed_sources: list[str] = []
        """Sources whose weights on disk differ from the run's saved copies (see
        ``load_state_dict``)."""
        self._omega_sum = torch.zeros(len(sources), dtype=torch.float64)
        self._entropy_sum, self._omega_count = 0.0, 0
        # The transfer study's gradient-path options (TransferConfig.adapters / learn_p).
        S, hidden = len(sources), target.cfg.out_hidden
        eyes = lambda: nn.ParameterList(  # noqa: E731 (U_i^j = I: adapters start as no-ops)
            [nn.Parameter(torch.eye(h).repeat(S, 1, 1)) for h in hidden]
        )
        self.actor_adapters = eyes() if cfg.adapters else None
        self.critic_adapters = eyes() if cfg.adapters else None
        self.p_logits = nn.Parameter(torch.tensor([-0.1, 0.01])) if cfg.learn_p else None
        if cfg.kickstart:  # the distillation's weight and its per-source prior (saved)
            self.register_buffer("kick_beta", torch.tensor(float(cfg.kickstart)))
            self.register_buffer("kick_prior", torch.full((S,), 1.0 / S))
            self._kick_cache: tuple[Tensor, Tensor] | None = None
            self._distill_sum, self._distill_count = 0.0, 0

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict``, noting sources whose saved weights differ.

        A run's checkpoints hold its sources' weights, so a resumed run (and ``eval`` or
        ``omega`` of it) uses the sources it was trained with even if the source run
        directory or zoo entry has been retrained since. That keeps the run consistent,
        but a user who refreshed a source and reruns expecting the new one should hear of
        it: the names of such sources are kept in ``changed_sources`` and logged.
        """
        self.changed_sources = [
            name
            for i, (name, src) in enumerate(zip(self.cfg.sources, self.sources, strict=True))
            if any(
                (saved := state_dict.get(f"sources.{i}.{key}")) is not None
                and (saved.shape != value.shape or not torch.equal(saved, value))
                for key, value in src.state_dict().items()
            )
        ]
        if self.changed_sources:
            log.warning(
                "source(s) %s differ from the weights this run was trained with; it goes on "
                "with its saved copies. Use a new run directory to train with the current ones.",
                ", ".join(self.changed_sources),
            )
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def compile_for_training(self) -> int:
        """``--compile``: the target's and every source's ``G`` (see ``TurretPolicy``)."""
        return sum(p.compile_for_training() for p in [self.target, *self.sources])

    def initialise_from(self, source: nn.Module) -> dict:
        """``--init-from``: the target network starts from ``source``'s weights where they fit
        (the sources stay as loaded)."""
        return self.target.initialise_from(source)

    def value_parameters(self) -> list[nn.Parameter]:
        """The target's value network's own parameters (``--ppo.value-warmup``)."""
        return self.target.value_parameters()

    @property
    def graph(self):
        """The target robot's prepared graph, read by the target and by every source."""
        return self.target.graph

    # ------------------------------------------------------------------ schedule
    @property
    def independent(self) -> bool:
        """True once ``p = 1``: the policy is the plain target network."""
        return float(self.p) >= 1.0

    def set_training_progress(self, fraction: float) -> None:
        """PPO hook, called before each update with the fraction of training done."""
        self.p.fill_(p_schedule(fraction, 1.0, self.cfg.p_start, self.cfg.p_ramp_fraction))
        if self.cfg.kickstart:
            c = self.cfg
            self.kick_beta.fill_(kickstart_weight(fraction, c.kickstart, c.kickstart_fraction))
        if self.cfg.weighting == "performance" and not self.independent:
            self._measure_source_performance()

    def current_p(self) -> Tensor:
        """The independence the mixing uses: the schedule's ``p``, or with ``learn_p`` the
        larger of it and the learned share (a 0-d tensor that carries the gradient)."""
        if self.p_logits is None or self.independent:
            return self.p
        return learned_p(self.p, self.p_logits)

    def training_metrics(self) -> dict[str, float]:
        """PPO hook: p, each source's mean omega and omega's entropy over the last rollout."""
        row = {"transfer/p": float(self.current_p().detach())}
        if self.p_logits is not None:
            row["transfer/p_learned"] = float(torch.softmax(self.p_logits.detach(), 0)[0])
        n = max(self._omega_count, 1)
        for i, name in enumerate(self.source_names):
            value = float(self._omega_sum[i] / n) if self._omega_count else float("nan")
            row[f"transfer/omega_{i}_{name}"] = value
        row["transfer/omega_entropy"] = self._entropy_sum / n if self._omega_count else float("nan")
        if self.cfg.kickstart:
            row["transfer/kickstart_beta"] = float(self.kick_beta)
            m = max(self._distill_count, 1)
            row["losses/distillation"] = self._distill_sum / m if self._distill_count else 0.0
            self._distill_sum, self._distill_count = 0.0, 0
        self._omega_sum.zero_()
        self._entropy_sum, self._omega_count = 0.0, 0
        return row

    # ------------------------------------------------------------------ sources
    @torch.no_grad()
    def source_outputs(
        self, obs: Tensor, critic: bool = True
    ) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        """Every source on the target's graph, each through its own normaliser.

        Args:
            obs: ``[B, N, F]`` raw observations of the target robot.
            critic: Also run the sources' value networks (not needed for actions).

        Returns:
            ``s_emb_i [S, B, D]``, the actor pre-activations ``[S, B, H_j]`` per hidden
            layer ``j`` of ``F_out`` (``[S, B, A, H_j]`` per joint), with ``mix_output``
            followed by the sources' action means ``[S, B, A]``, and the value head's
            pre-activations likewise (``[]`` without ``critic``).
        """
        embs, actor_z, critic_z = [], [], []
        for src in self.sources:
            x = src.normalize(obs)
            a = src.actor.run(x, self.graph)
            embs.append(a.s_emb)
            actor_z.append([*a.hidden, a.out] if self.cfg.mix_output else a.hidden)
            if critic:  # a source with one shared G reads its value head from a.s_emb
                s_val = a.s_emb if src.shared_representation else src.critic.embed(x, self.graph)
                critic_z.append(src.critic.hidden_preactivations(s_val))
        stack = lambda zs: [torch.stack(layer) for layer in zip(*zs, strict=True)]  # noqa: E731
        return torch.stack(embs), stack(actor_z), stack(critic_z)

    def rollout_aux(self, obs: Tensor) -> Tensor | None:
        """PPO hook: the sources' outputs for a rollout batch, flat ``[B, K]``: their lateral
        inputs while p < 1, their action means and values while the distillation is on,
        else None."""
        if self.independent:
            return self._kick_aux(obs) if self.kicking else None
        embs, actor_z, critic_z = self.source_outputs(obs)
        parts = [embs, *actor_z, *critic_z]  # each [S, B, w]
        return torch.cat([t.transpose(0, 1).reshape(obs.shape[0], -1) for t in parts], dim=1)

    def _unpack_aux(self, aux: Tensor) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        S, B = len(self.sources), aux.shape[0]
        hidden = self.target.cfg.out_hidden
        # per joint, an actor pre-activation is [A, H_j] per sample: A = the target's joints
        A = self.target.log_std.numel()
        joints = (A,) if self.target.actor.per_joint else ()
        shapes = [(self.target.cfg.s_emb_dim,), *((*joints, h) for h in hidden)]
        shapes += [(A,)] if self.cfg.mix_output else []  # the sources' action means
        shapes += [(h,) for h in hidden]
        sizes = [S * math.prod(shape) for shape in shapes]
        chunks = aux.split(sizes, dim=1)
        parts = [
            c.reshape(B, S, *shape).transpose(0, 1) for c, shape in zip(chunks, shapes, strict=True)
        ]
        J = len(hidden) + int(self.cfg.mix_output)
        return parts[0], parts[1 : 1 + J], parts[1 + J :]

    # ------------------------------------------------------------------ mixing
    def _omega(
        self,
        s_emb: Tensor,
        s_emb_sources: Tensor,
        temperature: float | None = None,
        distance: str | None = None,
    ) -> Tensor:
        if self.cfg.weighting == "performance":
            return self.perf_omega.expand(s_emb.shape[0], -1)
        tau = self.cfg.omega_temperature if temperature is None else temperature
        relative = (self.cfg.omega_distance if distance is None else distance) == "relative"
        return transfer_weights(s_emb.detach(), s_emb_sources, self.cfg.eps, tau, relative)

    @torch.no_grad()
    def omega(
        self, obs: Tensor, temperature: float | None = None, distance: str | None = None
    ) -> tuple[Tensor, Tensor]:
        """Omega of raw observations whatever ``p`` is, and the embedding distances; with
        ``kickstart`` (and neither override) the distillation's omega, from the sources'
        returns (and, with ``kickstart_omega="value"``, their values of each state).

        Args:
            obs: ``[B, N, F]`` raw observations of the target robot.
            temperature: Compute the distance weighting at this ``tau`` instead of the
                run's ``omega_temperature`` (to see what another scale would weigh; the
                ``performance`` ablation's weights do not depend on it).
            distance: Likewise for ``omega_distance`` (``"absolute"`` or ``"relative"``).

        Returns:
            ``(omega [B, S], squared embedding distances ||s_emb - s_emb_i||^2 [B, S])``.
        """
        embs, _, _ = self.source_outputs(obs, critic=False)
        s_emb = self.target.actor.embed(self.target.normalize(obs), self.graph)
        sq_dist = embedding_sq_distances(s_emb, embs).transpose(0, 1)
        if self.cfg.kickstart and temperature is None and distance is None:
            return self.kickstart_omega(self.source_actions(obs)[1]), sq_dist
        return self._omega(s_emb, embs, temperature, distance), sq_dist

    def mixed_outputs(
        self,
        obs: Tensor,
        aux: Tensor | None = None,
        omega: Tensor | None = None,
        critic: bool = True,
    ) -> tuple[Tensor, Tensor | None, Tensor]:
        """``(action mean [B, A], value [B], omega [B, S])`` with lateral mixing.

        ``omega`` overrides the weights (the performance ablation's one-hot rollouts).
        ``critic=False`` skips every value network (target's and sources') and returns
        None for the value: a rollout step needs only the actions, and the value networks
        are half the work.
        """
        p = float(self.p) if self.p_logits is None else self.current_p()
        rule = self.cfg.lateral
        if aux is None:
            embs, actor_z, critic_z = self.source_outputs(obs, critic=critic)
        else:
            embs, actor_z, critic_z = self._unpack_aux(aux)
        x = self.target.normalize(obs)
        s_emb, head_in = self.target.actor.features(x, self.graph)
        omega = self._omega(s_emb, embs) if omega is None else omega
        actor_u, critic_u = self.actor_adapters, self.critic_adapters
        mean = self.target.actor.head(
            head_in,
            lambda j, z: lateral_mix(
                z, actor_z[j] if actor_u is None else adapt(actor_z[j], actor_u[j]), omega, p, rule
            ),
        )
        if self.cfg.mix_output:  # the output layer mixes like the hidden ones (its z is mu)
            mean = lateral_mix(mean, actor_z[-1], omega, p, rule)
        if not critic:
            return mean, None, omega
        shared = self.target.shared_representation
        s_val = s_emb if shared else self.target.critic.embed(x, self.graph)
        value = self.target.critic.head(
            s_val,
            lambda j, z: lateral_mix(
                z,
                critic_z[j] if critic_u is None else adapt(critic_z[j], critic_u[j]),
                omega,
                p,
                rule,
            ),
        )
        return mean, value.squeeze(-1), omega

    def distribution(self, obs: Tensor) -> Normal:
        if self.independent:
            return self.target.distribution(obs)
        mean, _, omega = self.mixed_outputs(obs, critic=False)
        if not self.training:  # rollout statistics for training_metrics
            self._omega_sum += omega.detach().sum(0).double().cpu()
            self._entropy_sum += float(entropy(omega.detach()).sum())
            self._omega_count += omega.shape[0]
        return Normal(mean, self.target.log_std.exp().expand_as(mean))

    def value(self, obs: Tensor) -> Tensor:
        if self.independent:
            return self.target.value(obs)
        return self.mixed_outputs(obs)[1]

    def evaluate_actions(
        self, obs: Tensor, actions: Tensor, aux: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(log_prob, entropy, value)`` ``[B]`` each; ``aux`` from ``rollout_aux``."""
        if self.independent and self.kicking:  # keep the means for auxiliary_loss
            log_prob, ent, value, mean = self.target.evaluate_actions_and_mean(obs, actions)
            self._kick_cache = (obs, mean)
            return log_prob, ent, value
        if self.independent:
            return self.target.evaluate_actions(obs, actions)
        mean, value, _ = self.mixed_outputs(obs, aux)
        log_std = self.target.log_std
        log_prob, ent = gaussian_log_prob_entropy(mean, log_std, actions)
        return log_prob, ent, value

    # ------------------------------------------------------------------ kickstarting
    @property
    def kicking(self) -> bool:
        """True while the distillation toward the sources is on (``TransferConfig.kickstart``)."""
        return bool(self.cfg.kickstart) and float(self.kick_beta) > 0.0

    def set_source_returns(self, returns: list[float]) -> None:
        """The distillation's per-source weights from the sources' returns on the target
        (``performance_weights`` at ``perf_temperature``)."""
        r = torch.tensor(returns, dtype=torch.float32)
        self.kick_prior.copy_(performance_weights(r, self.cfg.perf_temperature))

    @torch.no_grad()
    def source_actions(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Every source's action means ``[S, B, A]`` and values ``[S, B]`` on the target's
        graph (each through its own normaliser), for ``obs [B, N, F]``."""
        means, values = [], []
        for src in self.sources:
            x = src.normalize(obs)
            a = src.actor.run(x, self.graph)
            s_val = a.s_emb if src.shared_representation else src.critic.embed(x, self.graph)
            means.append(a.out)
            values.append(src.critic.head(s_val).squeeze(-1))
        return torch.stack(means), torch.stack(values)

    def kickstart_omega(self, source_values: Tensor) -> Tensor:
        """The distillation's ``omega [B, S]`` for the sources' values ``[S, B]``."""
        if self.cfg.kickstart_omega == "value":
            return value_weights(self.kick_prior, source_values, self.cfg.perf_temperature)
        return self.kick_prior.expand(source_values.shape[1], -1)

    def _kick_aux(self, obs: Tensor) -> Tensor:
        """``rollout_aux`` while distilling: ``[B, S * A + S]`` (the means, then the values);
        the rollout's omega goes to ``training_metrics``."""
        means, values = self.source_actions(obs)
        omega = self.kickstart_omega(values)
        self._omega_sum += omega.sum(0).double().cpu()
        self._entropy_sum += float(entropy(omega).sum())
        self._omega_count += omega.shape[0]
        B = obs.shape[0]
        return torch.cat([means.transpose(0, 1).reshape(B, -1), values.transpose(0, 1)], dim=1)

    def auxiliary_loss(self, obs: Tensor, aux: Tensor | None = None) -> Tensor | None:
        """PPO hook: ``beta * distillation_loss`` toward the sources on a minibatch (None
        when the distillation is off). Reuses the action means ``evaluate_actions`` just
        computed for ``obs``."""
        if not self.kicking or aux is None:
            return None
        cache, self._kick_cache = self._kick_cache, None
        mean = cache[1] if cache is not None and cache[0] is obs else self.target.action_mean(obs)
        S, (B, A) = len(self.sources), mean.shape
        means = aux[:, : S * A].reshape(B, S, A).transpose(0, 1)
        omega = self.kickstart_omega(aux[:, S * A :].transpose(0, 1))
        loss = distillation_loss(mean, self.target.log_std, means, omega)
        self._distill_sum += float(loss.detach())
        self._distill_count += 1
        return self.kick_beta * loss

    # ------------------------------------------------------------------ w/o distance
    @torch.no_grad()
    def _measure_source_performance(self) -> None:
        """Sets ``perf_omega`` from each source's return when the target hears only it."""
        import turret

        if self._eval_env is None:
            self._eval_env = turret.make(self.env_id, obs_mode="graph", **self.env_kwargs)
        returns = []
        S, device = len(self.sources), self.p.device
        for i in range(S):
            one_hot = torch.zeros(1, S, device=device)
            one_hot[0, i] = 1.0
            total = 0.0
            for e in range(self.cfg.perf_episodes):
                seed = int(self.perf_evaluations) * 1000 + i * self.cfg.perf_episodes + e
                obs, _ = self._eval_env.reset(seed=seed)
                for _ in range(self.cfg.perf_max_steps):
                    x = torch.from_numpy(obs).unsqueeze(0).to(device)
                    mean, _, _ = self.mixed_outputs(x, omega=one_hot, critic=False)
                    obs, r, term, trunc, _ = self._eval_env.step(mean[0].cpu().numpy())
                    total += float(r)
                    if term or trunc:
                        break
            returns.append(total / self.cfg.perf_episodes)
        self.perf_omega.copy_(performance_weights(torch.tensor(returns), self.cfg.perf_temperature))
        self.perf_evaluations += 1
        log.debug("source returns on the target %s -> omega %s", returns, self.perf_omega.tolist())
