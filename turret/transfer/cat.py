"""CAT (You et al. 2022, "Cross-domain Adaptive Transfer Reinforcement Learning Based on
State-Action Correspondence"), method ``cat``: an MLP student taught by MLP teachers of
other robots through learned state and action correspondences.

For each teacher (source) ``i``, a frozen MLP ``ppo`` policy of another robot:

    e_i     = phi_i(x)                          state encoder: target state -> source state
    z_i^j   = W_i^j h_i^{j-1} + b_i^j           teacher i's hidden pre-activations on e_i
    h^j     = tanh(p_s^j (W^j h^{j-1} + b^j) + p_t^j sum_i w_i^j U_i^j z_i^j)
    mu      = W^out h^L + b^out                 the student's own output layer

``x`` is the student's normalised flat observation, ``e_i`` lives in teacher ``i``'s
normalised input space (its own normaliser is bypassed), ``(p_s^j, p_t^j) =
softmax(theta^j)`` with learnable logits initialised at (-0.1, 0.01) and ``w^j =
softmax(omega^j)`` over the teachers, initialised at (0.6, 0.4, 0.4, ...), both per hidden
layer; ``U_i^j`` are bias-free learned matrices (Glorot uniform). The critic has the same
structure over the teachers' value networks, with its own ``theta``, ``omega`` and ``U``.

Losses added to PPO's (``auxiliary_loss``), while the teachers are in use:

* cycle: ``cycle_coef * sum_i mean ||psi_i(phi_i(x)) - x||^2`` (``psi_i``: the reverse
  decoder, source state -> target state);
* dependency: ``-mean_j log p_s^j``, its weight ramped linearly from 0 at
  ``dependency_start`` to ``ps_coef`` (critic: ``vf_ps_coef``) at ``teacher_fraction``, so
  the student comes to rely on itself;
* teacher weights: ``w_coef * mean_j ||w^j - w*||^2``, where ``w* = softmax(R_i / T)`` and
  ``R_i`` is teacher ``i``'s return over ``eval_steps`` target steps, measured before
  every update by acting on the target through ``phi_i`` and the action encoder. Only this
  loss moves ``omega`` (CAT excludes the ``w`` logits from PPO's parameters);
* action encoder: ``action_coef * sum_i mean ||H_i(mu_i(phi_i(x))) - mu(x)||^2`` with both
  inputs detached: ``H_i`` (source action -> target action) learns to translate teacher
  ``i``'s actions into the student's.

After ``teacher_fraction`` of training the teachers are dropped: ``p_s = 1``, ``p_t = 0``,
no teacher runs, and the policy is the student MLP alone. Where this differs from CAT's
public code (TensorFlow, two teachers hard-wired) is in docs/baselines.md.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Annotated

import torch
import tyro
from torch import Tensor, nn
from torch.distributions import Normal

from turret.algos.mlp_policy import MLPConfig, MLPPolicy, mlp
from turret.algos.normalize import RunningNorm
from turret.algos.policy import EnvInfo, MethodSpec, register_method
from turret.errors import CheckpointError, ConfigError

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class CATConfig:
    """The ``cat`` method: an MLP student with lateral connections from MLP teachers."""

    sources: Annotated[tuple[str, ...], tyro.conf.Suppress] = ()
    """Teacher policies: run directories of ``turret train --method ppo`` or zoo names."""
    student: MLPConfig = dataclasses.field(default_factory=MLPConfig)
    """The student's actor and critic MLPs (as method ppo's; the teachers must have as many hidden layers)."""
    encoder_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths (tanh) of every correspondence network: state encoders phi_i, reverse decoders psi_i and action encoders H_i (CAT: 64, 64); () makes each one linear layer."""
    p_init: tuple[float, float] = (-0.1, 0.01)
    """Initial logits (student, teachers) of each layer's (p_s, p_t) = softmax (CAT's)."""
    w_init: tuple[float, ...] = ()
    """Initial logits of each layer's teacher weights w = softmax, one per teacher (default: CAT's 0.6 for the first, 0.4 for every other)."""
    teacher_fraction: float = 0.9
    """Fraction of training after which the teachers are dropped (p_s = 1)."""
    dependency_start: float = 0.45
    """Fraction of training at which the dependency loss -log p_s starts its linear ramp (reaching its weight at teacher_fraction)."""
    ps_coef: float = 1.0
    """Weight of the actor's dependency loss at the end of its ramp."""
    vf_ps_coef: float = 0.05
    """Weight of the critic's dependency loss at the end of its ramp."""
    cycle_coef: float = 1.0
    """Weight of the cycle loss ||psi_i(phi_i(x)) - x||^2."""
    action_coef: float = 1.0
    """Weight of the action encoders' regression onto the student's action means."""
    w_coef: float = 1.0
    """Weight of the loss pulling the teacher weights w toward softmax(R_i / T)."""
    eval_steps: int = 100
    """Target steps each teacher acts for, before every update, to measure its return R_i (CAT: 100)."""
    return_temperature: float = 100.0
    """T in w* = softmax(R_i / T) (T = eval_steps compares mean rewards per step)."""


def _teacher_pre_activations(net: nn.Sequential, e: Tensor) -> tuple[list[Tensor], Tensor]:
    """Hidden pre-activations ``[B, H_j]`` of an MLP ``Linear, act, ..., Linear`` and its
    output ``[B, O]``."""
    layers = list(net)
    zs, h = [], e
    for k in range(0, len(layers) - 1, 2):
        z = layers[k](h)
        zs.append(z)
        h = layers[k + 1](z)
    return zs, layers[-1](h)


def _hidden_widths(net: nn.Sequential) -> list[int]:
    """Widths of the hidden layers of an MLP ``Linear, act, ..., Linear``."""
    return [m.out_features for m in list(net)[:-1:2]]


class _LateralMLP(nn.Module):
    """One student network (actor mean or value) with CAT's lateral connections.

    Shapes: ``forward(x [B, D], zs [S][L] of [B, H_teacher_j] or None) -> [B, O]``.
    """

    def __init__(self, net: nn.Sequential, teacher_widths: list[list[int]], cfg: CATConfig):
        super().__init__()
        self.net = net  # the plain MLP (method ppo's layers and initialisation)
        widths = _hidden_widths(net)
        self.U = nn.ModuleList()
        for j, width in enumerate(widths):
            row = nn.ModuleList()
            for tw in teacher_widths:
                u = nn.Linear(tw[j], width, bias=False)
                nn.init.xavier_uniform_(u.weight)
                row.append(u)
            self.U.append(row)
        S, L = len(teacher_widths), len(widths)
        w0 = cfg.w_init or (0.6,) + (0.4,) * (S - 1)
        self.p_logits = nn.Parameter(torch.tensor([list(cfg.p_init)] * L))
        self.w_logits = nn.Parameter(torch.tensor([list(w0)] * L))

    def mix(self) -> tuple[Tensor, Tensor]:
        """``(p [L, 2], w [L, S])``: each row a softmax (p: student, teachers)."""
        return torch.softmax(self.p_logits, -1), torch.softmax(self.w_logits, -1)

    def forward(self, x: Tensor, zs: list[list[Tensor]] | None) -> Tensor:
        layers = list(self.net)
        if zs is None:
            return self.net(x)
        p, w = self.mix()
        w = w.detach()  # only the return-matching loss moves w (CAT)
        h = x
        for j in range(len(self.U)):
            own = layers[2 * j](h)
            taught = sum(w[j, i] * self.U[j][i](z[j]) for i, z in enumerate(zs))
            h = layers[2 * j + 1](p[j, 0] * own + p[j, 1] * taught)
        return layers[-1](h)


class CATPolicy(nn.Module):
    """CAT's student (implements ``Policy``) over raw flat observations ``[B, D]``."""

    def __init__(
        self,
        env_info: EnvInfo,
        teachers: list[MLPPolicy],
        names: list[str],
        cfg: CATConfig,
    ):
        super().__init__()
        self.cfg, self.teacher_names = cfg, names
        self.env_id, self.env_kwargs = env_info.env_id, env_info.env_kwargs
        D, A = math.prod(env_info.obs_shape), env_info.action_dim
        s = cfg.student
        self.obs_normalizer = RunningNorm(tuple(env_info.obs_shape), clip=s.obs_clip)
        self.teachers = nn.ModuleList(teachers)
        for param in self.teachers.parameters():
            param.requires_grad_(False)
        self.teachers.eval()
        t_in = [t.obs_normalizer.mean.numel() for t in teachers]
        t_act = [t.log_std.numel() for t in teachers]

        def coder(i: int, o: int) -> nn.Sequential:
            return mlp(i, cfg.encoder_hidden, o, "tanh", 1.0)

        self.phi = nn.ModuleList(coder(D, d) for d in t_in)
        self.psi = nn.ModuleList(coder(d, D) for d in t_in)
        self.act_encoder = nn.ModuleList(coder(a, A) for a in t_act)

        actor = mlp(D, s.hidden_sizes, A, s.activation, 0.01)
        critic = mlp(D, s.hidden_sizes, 1, s.activation, 1.0)
        self.actor = _LateralMLP(actor, [_hidden_widths(t.actor_mean) for t in teachers], cfg)
        self.critic = _LateralMLP(critic, [_hidden_widths(t.critic) for t in teachers], cfg)
        self.log_std = nn.Parameter(torch.full((A,), float(s.init_log_std)))
        self.register_buffer("progress", torch.tensor(0.0, dtype=torch.float64))  # exact fractions
        self.register_buffer("teacher_returns", torch.zeros(len(teachers)))
        self.register_buffer("w_target", torch.softmax(self.actor.w_logits[0].detach(), 0))
        self._eval_env = None
        # (obs, x, mean, es) of the last forward, for auxiliary_loss
        self._cache: tuple[Tensor, Tensor, Tensor, list[Tensor]] | None = None

    # ------------------------------------------------------------------ schedule
    @property
    def teachers_active(self) -> bool:
        """False once ``teacher_fraction`` of training is done: the student acts alone."""
        return float(self.progress) < self.cfg.teacher_fraction

    def dependency_weight(self) -> float:
        """The dependency loss's ramp in [0, 1] at the current progress."""
        start, end = self.cfg.dependency_start, self.cfg.teacher_fraction
        return min(max((float(self.progress) - start) / max(end - start, 1e-12), 0.0), 1.0)

    def set_training_progress(self, fraction: float) -> None:
        """PPO hook, before each update: progress, and the teachers' returns on the target."""
        self.progress.fill_(fraction)
        if self.teachers_active:
            self._measure_teachers()

    def training_metrics(self) -> dict[str, float]:
        """PPO hook: p_s, p_t and w per layer (actor and critic), the teachers' returns."""
        row: dict[str, float] = {"cat/teachers_active": float(self.teachers_active)}
        for part, net in (("actor", self.actor), ("critic", self.critic)):
            p, w = (m.detach() for m in net.mix())
            for j in range(p.shape[0]):
                on = self.teachers_active
                row[f"cat/{part}_p_s_{j}"] = float(p[j, 0]) if on else 1.0
                row[f"cat/{part}_p_t_{j}"] = float(p[j, 1]) if on else 0.0
                for i, name in enumerate(self.teacher_names):
                    row[f"cat/{part}_w_{j}_{i}_{name}"] = float(w[j, i])
        for i, name in enumerate(self.teacher_names):
            row[f"cat/return_{i}_{name}"] = float(self.teacher_returns[i])
            row[f"cat/w_target_{i}_{name}"] = float(self.w_target[i])
        return row

    # ------------------------------------------------------------------ networks
    def _teachers(self, x: Tensor, critic: bool) -> tuple[list[Tensor], list, list]:
        """Encoded states ``[S] of [B, D_i]`` and the teachers' actor (and critic)
        pre-activations ``[S][L] of [B, H]``; the gradient reaches ``phi`` only."""
        es = [phi(x) for phi in self.phi]
        za = [
            _teacher_pre_activations(t.actor_mean, e)[0]
            for t, e in zip(self.teachers, es, strict=True)
        ]
        zc = (
            [
                _teacher_pre_activations(t.critic, e)[0]
                for t, e in zip(self.teachers, es, strict=True)
            ]
            if critic
            else []
        )
        return es, za, zc

    def _heads(self, obs: Tensor, critic: bool = True) -> tuple[Tensor, Tensor | None]:
        x = self.obs_normalizer(obs).flatten(1)
        es, za, zc = self._teachers(x, critic) if self.teachers_active else (None, None, None)
        mean = self.actor(x, za)
        value = self.critic(x, zc).squeeze(-1) if critic else None
        self._cache = (obs, x, mean, es)  # for auxiliary_loss on the same minibatch
        return mean, value

    def distribution(self, obs: Tensor) -> Normal:
        """``N(mu(obs), exp(log_std))``, mean and std ``[B, A]``."""
        mean, _ = self._heads(obs, critic=False)
        return Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)

    def value(self, obs: Tensor) -> Tensor:
        """State values ``[B]``."""
        x = self.obs_normalizer(obs).flatten(1)
        zc = self._teachers(x, critic=True)[2] if self.teachers_active else None
        return self.critic(x, zc).squeeze(-1)

    def evaluate_actions(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(log_prob, entropy, value)``, each ``[B]``, running the teachers once."""
        mean, value = self._heads(obs)
        dist = Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), value

    # ------------------------------------------------------------------ extra losses
    def auxiliary_loss(self, obs: Tensor, aux: Tensor | None = None) -> Tensor | None:
        """PPO hook: CAT's extra losses on a minibatch ``obs [B, D]`` (None once the
        teachers are dropped; ``aux`` is unused). Reuses the forward pass ``evaluate_actions``
        just made."""
        if not self.teachers_active:
            return None
        if self._cache is None or self._cache[0] is not obs:
            self._heads(obs, critic=False)  # not called right after evaluate_actions(obs)
        _, x, mean, es = self._cache
        self._cache = None
        c = self.cfg
        loss = torch.zeros((), device=x.device)
        for i, (e, teacher) in enumerate(zip(es, self.teachers, strict=True)):
            loss = loss + c.cycle_coef * (self.psi[i](e) - x).pow(2).mean()
            taught = _teacher_pre_activations(teacher.actor_mean, e.detach())[1]
            translated = self.act_encoder[i](taught)
            loss = loss + c.action_coef * (translated - mean.detach()).pow(2).mean()
        ramp = self.dependency_weight()
        for net, coef in ((self.actor, c.ps_coef), (self.critic, c.vf_ps_coef)):
            p, w = net.mix()
            loss = loss - ramp * coef * p[:, 0].log().mean()
            loss = loss + c.w_coef * (w - self.w_target).pow(2).sum(-1).mean()
        return loss

    @torch.no_grad()
    def _measure_teachers(self) -> None:
        """Sets ``teacher_returns`` and ``w_target`` from each teacher acting on the target
        (``eval_steps`` steps from resets seeded by the progress, so that a resumed run, and
        the jumpstart before the first update, measure what the run itself does)."""
        import turret

        if self._eval_env is None:
            self._eval_env = turret.make(self.env_id, obs_mode="flat", **self.env_kwargs)
        env, device = self._eval_env, self.progress.device
        returns = []
        for i, teacher in enumerate(self.teachers):
            seed = round(float(self.progress) * 1_000_000) * 1000 + i * self.cfg.eval_steps
            obs, _ = env.reset(seed=seed)
            total = 0.0
            for t in range(self.cfg.eval_steps):
                raw = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
                x = self.obs_normalizer(raw)
                mu_i = _teacher_pre_activations(teacher.actor_mean, self.phi[i](x.flatten(1)))[1]
                action = self.act_encoder[i](mu_i)[0].cpu().numpy()
                obs, r, term, trunc, _ = env.step(action)
                total += float(r)
                if term or trunc:
                    obs, _ = env.reset(seed=seed + t + 1)
            returns.append(total)
        self.teacher_returns.copy_(torch.tensor(returns))
        self.w_target.copy_(torch.softmax(self.teacher_returns / self.cfg.return_temperature, 0))


def load_teacher(source: str) -> tuple[MLPPolicy, dict]:
    """A frozen MLP teacher; returns ``(policy, meta)``.

    Raises:
        CheckpointError: missing/corrupt checkpoint, or not an MLP ``ppo`` policy.
    """
    from turret.algos.loading import load_policy, resolve_source

    policy, meta = load_policy(resolve_source(source))
    if not isinstance(policy, MLPPolicy):
        raise CheckpointError(
            f"source {source!r} is a {meta.get('method')!r} policy; CAT's teachers are MLP "
            "policies on the flat observation (`turret train --method ppo`). For structured "
            "sources use `turret transfer` with its default method (turret-transfer)."
        )
    return policy, meta


def make_cat_policy(env_info: EnvInfo, cfg: CATConfig) -> CATPolicy:
    """Factory of ``cat``: the student plus its loaded, checked teachers."""
    if not cfg.sources:
        raise ConfigError("cat needs at least one teacher: --source RUN_DIR_OR_ZOO_NAME")
    if cfg.w_init and len(cfg.w_init) != len(cfg.sources):
        raise ConfigError(
            f"--cat.w-init has {len(cfg.w_init)} logits for {len(cfg.sources)} teachers; give "
            "one per --source or leave it empty (CAT's 0.6, 0.4, ...)"
        )
    if not 0.0 <= cfg.dependency_start <= cfg.teacher_fraction <= 1.0:
        raise ConfigError("cat needs 0 <= dependency_start <= teacher_fraction <= 1")
    if cfg.eval_steps < 1 or cfg.return_temperature <= 0:
        raise ConfigError("cat needs eval_steps >= 1 and return_temperature > 0")
    if len(env_info.obs_shape) != 1:
        raise ConfigError(f"cat reads flat observations; got shape {env_info.obs_shape}")
    teachers, names = [], []
    for src in cfg.sources:
        teacher, meta = load_teacher(src)
        layers = len(teacher.cfg.hidden_sizes)
        if layers != len(cfg.student.hidden_sizes):
            raise CheckpointError(
                f"teacher {src!r} has {layers} hidden layers, the student "
                f"{len(cfg.student.hidden_sizes)}; lateral connections pair them layer by "
                "layer: set --cat.student.hidden-sizes to as many widths"
            )
        teachers.append(teacher)
        names.append(meta["env"]["env_id"])
    return CATPolicy(env_info, teachers, names, cfg)


register_method(
    MethodSpec(
        name="cat",
        obs_mode="flat",
        config_cls=CATConfig,
        factory=make_cat_policy,
        description="CAT: an MLP student with lateral connections from MLP teachers of other robots",
    )
)
