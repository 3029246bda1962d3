"""The MLP baseline, method ``ppo``: PPO (Schulman et al. 2017) with separate MLP actor and critic.

The network is the one of CleanRL's ``ppo_continuous_action.py`` and of the PPO baselines
that NerveNet and CAT compare against: a 64x64 tanh actor producing the action mean, a
64x64 tanh critic, a state-independent log-std vector (initial 0), orthogonal
initialisation (gain sqrt(2) for hidden layers, 0.01 for the actor output, 1 for the
critic output) and zero biases. It reads flat observations, normalised per dimension by
the ``RunningNorm`` it owns.

``ppo_gradients`` computes a PPO minibatch's gradients with the chain rule written out,
in numpy, instead of autograd: the same numbers (tested), in a fraction of the time.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Normal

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
        # (params, actor layer count, data pointers, numpy views); see _numpy_views.
        self._views: tuple | None = None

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
        chain rule written out and computed in numpy on views of the parameters and their
        gradients (no copies). Two small MLPs and a diagonal Gaussian are cheap to
        differentiate by hand, and on 64-sample minibatches the time of a PPO step on a
        CPU is mostly per-operation overhead: autograd's bookkeeping, then torch's own
        dispatch (~3 us per op against ~1 us for numpy). See docs/ppo.md.
        ``tests/test_ppo_train.py`` checks it against autograd. Matrix products round
        differently from torch's, so the log-probabilities agree with ``evaluate_actions``
        to float32 rounding (~1e-7), not bit for bit.

        Args:
            obs, actions, old_logprob, advantages, returns, old_values: The minibatch.
            ppo: A ``PPOConfig`` (clip_coef, vf_coef, ent_coef, norm_adv, clip_vloss).

        Returns:
            The loss pieces as 0-dim tensors.
        """
        actor, critic, log_std, log_std_grad = self._numpy_views()
        act, slope = _NP_ACTIVATIONS[self.cfg.activation], _NP_SLOPES[self.cfg.activation]
        x = self.obs_normalizer.normalize_numpy(obs.numpy()).reshape(obs.shape[0], -1)
        actor_hidden, mean = _mlp_forward(actor, act, x)
        critic_hidden, value = _mlp_forward(critic, act, x)
        inv_std = np.exp(-log_std)
        z = (actions.numpy() - mean) * inv_std
        log_norm = log_std.sum() + np.float32(0.5 * _LOG_2PI * log_std.size)
        log_prob = -0.5 * (z * z).sum(-1) - log_norm
        entropy = np.full(x.shape[0], (0.5 + 0.5 * _LOG_2PI + log_std).sum(), np.float32)
        out, d_logp, d_value, d_entropy = ppo_loss_grads(
            log_prob, old_logprob.numpy(), advantages.numpy(), value[:, 0], returns.numpy(),
            entropy, clip_coef=ppo.clip_coef, vf_coef=ppo.vf_coef, ent_coef=ppo.ent_coef,
            norm_adv=ppo.norm_adv, old_values=old_values.numpy(), clip_vloss=ppo.clip_vloss,
        )  # fmt: skip
        # log N(a; mu, sigma): d/dmu = z / sigma, d/dlog_sigma = z^2 - 1; dH/dlog_sigma = 1.
        d_logp = d_logp[:, None]
        log_std_grad += (d_logp * (z * z - 1)).sum(0) + d_entropy.sum()
        _mlp_backward(actor, slope, x, actor_hidden, d_logp * z * inv_std)
        _mlp_backward(critic, slope, x, critic_hidden, d_value[:, None])
        return PPOLoss(*torch.from_numpy(np.array(out, dtype=np.float32)).unbind())

    def _numpy_views(self) -> tuple:
        """Numpy views of the layers (weight, bias, weight.grad, bias.grad) and of log_std
        and its grad; rebuilt whenever a tensor moved or a ``.grad`` was replaced
        (``FlatAdam`` re-homes both, ``zero_grad`` may drop them)."""
        if self._views is None:
            layers = _linear_layers(self.actor_mean) + _linear_layers(self.critic)
            params = [q for layer in layers for q in layer] + [self.log_std]
            self._views = (params, len(_linear_layers(self.actor_mean)), None, None)
        params, split, key, views = self._views
        for q in params:
            if q.grad is None:
                q.grad = torch.zeros_like(q)
        tensors = [*params, *(q.grad for q in params)]
        new_key = [t.data_ptr() for t in tensors]
        if new_key != key:
            n = len(params)
            arrays = [t.detach().numpy() for t in tensors]
            layers = [(*arrays[i : i + 2], *arrays[n + i : n + i + 2]) for i in range(0, n - 1, 2)]
            views = (layers[:split], layers[split:], arrays[n - 1], arrays[2 * n - 1])
            self._views = (params, split, new_key, views)
        return views


def _np_elu(h: np.ndarray) -> np.ndarray:
    return np.where(h > 0, h, np.expm1(np.minimum(h, 0)))


_NP_ACTIVATIONS = {"tanh": np.tanh, "relu": lambda h: np.maximum(h, 0), "elu": _np_elu}
#: Derivative of each activation, written in terms of its output h.
_NP_SLOPES = {
    "tanh": lambda h: 1 - h * h,
    "relu": lambda h: (h > 0).astype(h.dtype),
    "elu": lambda h: np.where(h > 0, 1, h + 1),  # elu(z) = exp(z) - 1 for z <= 0
}


def _linear_layers(net: nn.Sequential) -> list[tuple[Tensor, Tensor]]:
    return [(m.weight, m.bias) for m in net if isinstance(m, nn.Linear)]


def _mlp_forward(layers: list[tuple], act, x: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """The MLP's output ``[B, out]`` and its hidden activations, for ``x [B, in]``."""
    hidden = []
    for weight, bias, _, _ in layers[:-1]:
        x = act(x @ weight.T + bias)
        hidden.append(x)
    weight, bias, _, _ = layers[-1]
    return hidden, x @ weight.T + bias


def _mlp_backward(layers, slope, x: np.ndarray, hidden: list[np.ndarray], grad: np.ndarray) -> None:
    """Adds the gradients of ``sum(grad * mlp(x))`` to the layers' gradient views."""
    inputs = [x, *hidden]
    for i in range(len(layers) - 1, -1, -1):
        weight, _, weight_grad, bias_grad = layers[i]
        weight_grad += grad.T @ inputs[i]
        bias_grad += grad.sum(0)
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
