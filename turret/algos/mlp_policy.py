"""The MLP baseline, method ``ppo``: PPO (Schulman et al. 2017) with separate MLP actor and critic.

The network is the one of CleanRL's ``ppo_continuous_action.py`` and of the PPO baselines
that NerveNet and CAT compare against: a 64x64 tanh actor producing the action mean, a
64x64 tanh critic, a state-independent log-std vector (initial 0), orthogonal
initialisation (gain sqrt(2) for hidden layers, 0.01 for the actor output, 1 for the
critic output) and zero biases. It reads flat observations, normalised per dimension by
the ``RunningNorm`` it owns.

``ppo_gradients`` computes a PPO minibatch's gradients with the chain rule written out
instead of autograd: the same numbers (tested), in about half the time on this CPU.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import torch
from torch import Tensor, nn
from torch.distributions import Normal
from torch.nn import functional as F

from turret.algos.normalize import RunningNorm
from turret.algos.policy import EnvInfo, MethodSpec, register_method
from turret.algos.ppo_math import PPOLoss, gaussian_log_prob_entropy, ppo_loss_grads

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
_LOG_2PI = math.log(2 * math.pi)


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """Hyperparameters of the MLP actor-critic."""

    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the hidden layers, the same for actor and critic."""
    activation: Literal["tanh", "relu", "elu"] = "tanh"
    """Hidden-layer nonlinearity."""
    init_log_std: float = 0.0
    """Initial value of every entry of the state-independent log-std."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to ``[-obs_clip, obs_clip]``."""


def _layer(in_features: int, out_features: int, gain: float) -> nn.Linear:
    layer = nn.Linear(in_features, out_features)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(
    in_features: int, hidden: tuple[int, ...], out_features: int, activation: str, out_gain: float
) -> nn.Sequential:
    """``Linear -> act -> ... -> Linear`` with CleanRL's orthogonal initialisation."""
    layers: list[nn.Module] = []
    width = in_features
    for h in hidden:
        layers += [_layer(width, h, math.sqrt(2)), _ACTIVATIONS[activation]()]
        width = h
    layers.append(_layer(width, out_features, out_gain))
    return nn.Sequential(*layers)


class MLPPolicy(nn.Module):
    """Gaussian MLP actor-critic on flat observations (implements ``Policy``).

    Shapes:
        obs: ``[B, *obs_shape]`` raw observations (flattened after normalisation);
        ``distribution(obs)``: Normal with mean/std ``[B, A]``; ``value(obs)``: ``[B]``.
    """

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, cfg: MLPConfig = MLPConfig()):
        super().__init__()
        self.cfg = cfg
        in_features = math.prod(obs_shape)
        self.obs_normalizer = RunningNorm(tuple(obs_shape), clip=cfg.obs_clip)
        self.actor_mean = mlp(in_features, cfg.hidden_sizes, action_dim, cfg.activation, 0.01)
        self.critic = mlp(in_features, cfg.hidden_sizes, 1, cfg.activation, 1.0)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(cfg.init_log_std)))
        # (actor, critic) lists of (weight, bias), built on the first ppo_gradients call.
        self._hand_layers: tuple | None = None

    def _features(self, obs: Tensor) -> Tensor:
        return self.obs_normalizer(obs).flatten(1)

    def distribution(self, obs: Tensor) -> Normal:
        """Action distribution ``N(mu(obs), exp(log_std))`` with mean/std ``[B, A]``."""
        mean = self.actor_mean(self._features(obs))
        return Normal(mean, self.log_std.exp().expand_as(mean), validate_args=False)

    def value(self, obs: Tensor) -> Tensor:
        """State values ``[B]``."""
        return self.critic(self._features(obs)).squeeze(-1)

    def evaluate_actions(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(log_prob, entropy, value)``, each ``[B]``, normalising ``obs`` once.

        Equals ``distribution(obs).log_prob(actions).sum(-1)``, ``.entropy().sum(-1)`` and
        ``value(obs)``; written out because it runs once per rollout for the whole batch.
        """
        x = self._features(obs)
        mean = self.actor_mean(x)
        log_std = self.log_std
        log_prob, entropy = gaussian_log_prob_entropy(mean, log_std, actions)
        return log_prob, entropy, self.critic(x).squeeze(-1)

    # ------------------------------------------------------------ hand-derived backward

    @torch.no_grad()
    def ppo_gradients(
        self,
        obs: Tensor,
        actions: Tensor,
        old_logprob: Tensor,
        advantages: Tensor,
        returns: Tensor,
        old_values: Tensor,
        ppo: Any,
    ) -> PPOLoss:
        """One minibatch of PPO: the loss pieces, with the loss's gradients added to ``.grad``.

        The same numbers as ``ppo_loss(*evaluate_actions(...)).loss.backward()``, with the
        chain rule written out: two small MLPs and a diagonal Gaussian are cheap to
        differentiate by hand, and autograd's bookkeeping is most of the cost of a PPO
        minibatch step on a CPU (see docs/ppo.md). ``tests/test_ppo_train.py`` checks it
        against autograd.

        Args:
            obs, actions, old_logprob, advantages, returns, old_values: The minibatch.
            ppo: A ``PPOConfig`` (clip_coef, vf_coef, ent_coef, norm_adv, clip_vloss).
        """
        if self._hand_layers is None:
            self._hand_layers = (_linear_layers(self.actor_mean), _linear_layers(self.critic))
        actor, critic = self._hand_layers
        act, slope = _ACTIVATION_FNS[self.cfg.activation], _SLOPES[self.cfg.activation]
        x = self._features(obs)
        actor_hidden, mean = _mlp_forward(actor, act, x)
        critic_hidden, value = _mlp_forward(critic, act, x)
        log_std = self.log_std
        inv_std = torch.exp(-log_std)
        z = (actions - mean) * inv_std
        log_prob = -0.5 * z.pow(2).sum(-1) - (log_std.sum() + 0.5 * _LOG_2PI * log_std.numel())
        entropy = (0.5 + 0.5 * _LOG_2PI + log_std).sum().expand(obs.shape[0])
        out, d_logp, d_value, d_entropy = ppo_loss_grads(
            log_prob, old_logprob, advantages, value.squeeze(-1), returns, entropy,
            clip_coef=ppo.clip_coef, vf_coef=ppo.vf_coef, ent_coef=ppo.ent_coef,
            norm_adv=ppo.norm_adv, old_values=old_values, clip_vloss=ppo.clip_vloss,
        )  # fmt: skip
        # log N(a; mu, sigma): d/dmu = z / sigma, d/dlog_sigma = z^2 - 1; dH/dlog_sigma = 1.
        d_logp = d_logp[:, None]
        _grad(log_std).add_((d_logp * (z * z - 1)).sum(0) + d_entropy.sum())
        _mlp_backward(actor, slope, x, actor_hidden, d_logp * z * inv_std)
        _mlp_backward(critic, slope, x, critic_hidden, d_value[:, None])
        return out


_ACTIVATION_FNS = {"tanh": torch.tanh, "relu": torch.relu, "elu": F.elu}
#: Derivative of each activation, written in terms of its output h.
_SLOPES = {
    "tanh": lambda h: 1 - h * h,
    "relu": lambda h: (h > 0).to(h.dtype),
    "elu": lambda h: torch.where(h > 0, 1.0, h + 1),  # elu(z) = exp(z) - 1 for z <= 0
}


def _linear_layers(net: nn.Sequential) -> list[tuple[Tensor, Tensor]]:
    return [(m.weight, m.bias) for m in net if isinstance(m, nn.Linear)]


def _grad(param: Tensor) -> Tensor:
    if param.grad is None:
        param.grad = torch.zeros_like(param)
    return param.grad


def _mlp_forward(
    layers: list[tuple[Tensor, Tensor]], act, x: Tensor
) -> tuple[list[Tensor], Tensor]:
    """The MLP's output and its hidden activations (the same arithmetic as nn.Linear)."""
    hidden = []
    for weight, bias in layers[:-1]:
        x = act(torch.addmm(bias, x, weight.t()))
        hidden.append(x)
    weight, bias = layers[-1]
    return hidden, torch.addmm(bias, x, weight.t())


def _mlp_backward(layers, slope, x: Tensor, hidden: list[Tensor], grad: Tensor) -> None:
    """Adds the gradients of ``sum(grad * mlp(x))`` to the layers' ``.grad``."""
    inputs = [x, *hidden]
    for i in range(len(layers) - 1, -1, -1):
        weight, bias = layers[i]
        _grad(weight).addmm_(grad.t(), inputs[i])
        _grad(bias).add_(grad.sum(0))
        if i:
            grad = (grad @ weight) * slope(inputs[i])


def make_mlp_policy(env_info: EnvInfo, cfg: MLPConfig) -> MLPPolicy:
    """Factory of method ``ppo``."""
    return MLPPolicy(env_info.obs_shape, env_info.action_dim, cfg)


register_method(
    MethodSpec(
        name="ppo",
        obs_mode="flat",
        config_cls=MLPConfig,
        factory=make_mlp_policy,
        description="PPO from scratch with a 64x64 tanh MLP actor and critic on flat observations",
    )
)
