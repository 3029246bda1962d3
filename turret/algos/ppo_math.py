"""The math of PPO as pure functions of tensors: GAE and the clipped surrogate loss.

Generalised advantage estimation (Schulman et al. 2016) with truncation and termination
kept apart, as in brax (``training/agents/ppo/losses.py``)::

    delta_t = r_t + gamma * (1 - terminated_t) * V(s_{t+1}) - V(s_t)
    A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1},      A_T = 0
    R_t     = A_t + V(s_t)

``V(s_{t+1})`` is the value of the observation *after* step ``t``. Where an episode was
truncated (time limit) at step ``t`` that is the real final observation, not the first
observation of the next episode, so the cut-off return is bootstrapped; where it
terminated, ``(1 - terminated_t)`` removes the bootstrap. ``done_t = terminated_t or
truncated_t`` stops the advantage from leaking across episode boundaries.

The clipped surrogate objective (Schulman et al. 2017), with CleanRL's conventions
(``cleanrl/ppo_continuous_action.py``)::

    ratio = exp(logp_new - logp_old)
    L_pi  = mean(max(-A * ratio, -A * clip(ratio, 1 - eps, 1 + eps)))
    L_V   = 0.5 * mean((V - R)^2)                     (optionally clipped around V_old)
    loss  = L_pi - ent_coef * mean(H) + vf_coef * L_V
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor


def compute_gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    dones: Tensor,
    gamma: float,
    lam: float,
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimates and value targets over a rollout.

    Args:
        rewards: ``[T, E]`` reward of step ``t`` (after any scaling).
        values: ``[T, E]`` ``V(s_t)``, the value of the observation acted on at step ``t``.
        next_values: ``[T, E]`` ``V(s_{t+1})``, the value of the observation after step
            ``t``: the real final observation where the episode ended at ``t``.
        terminated: ``[T, E]`` bool or 0/1: the episode reached a terminal state at ``t``
            (no bootstrap).
        dones: ``[T, E]`` bool or 0/1: the episode ended at ``t``, terminated or truncated
            (the advantage recursion is cut).
        gamma: Discount factor.
        lam: GAE lambda.

    Returns:
        ``(advantages, returns)``, both ``[T, E]`` with the dtype of ``values``;
        ``returns = advantages + values`` are the value-function targets.

    Shapes:
        All inputs ``[T, E]``; a rollout of ``T`` steps in ``E`` parallel envs.
    """
    if not (rewards.shape == values.shape == next_values.shape == terminated.shape == dones.shape):
        raise ValueError(
            "compute_gae needs tensors of one shape [T, E]; got rewards "
            f"{tuple(rewards.shape)}, values {tuple(values.shape)}, next_values "
            f"{tuple(next_values.shape)}, terminated {tuple(terminated.shape)}, "
            f"dones {tuple(dones.shape)}"
        )
    not_terminal = 1.0 - terminated.to(values.dtype)
    not_done = 1.0 - dones.to(values.dtype)
    deltas = rewards.to(values.dtype) + gamma * not_terminal * next_values - values
    advantages = torch.empty_like(values)
    running = torch.zeros_like(values[0])
    for t in range(values.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * lam * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values


class PPOLoss(NamedTuple):
    """The pieces of the PPO loss for one minibatch (all scalar tensors)."""

    loss: Tensor
    """The total loss to minimise (carries gradients)."""
    policy_loss: Tensor
    """Clipped surrogate loss ``L_pi``."""
    value_loss: Tensor
    """``0.5 * mean((V - R)^2)``, clipped if requested."""
    entropy: Tensor
    """Mean entropy of the action distribution."""
    approx_kl: Tensor
    """``mean((ratio - 1) - log ratio)``, an unbiased low-variance KL(old || new) estimate."""
    clipfrac: Tensor
    """Fraction of samples whose ratio left ``[1 - clip, 1 + clip]``."""


def normalize_advantages(advantages: Tensor, eps: float = 1e-8) -> Tensor:
    """Standardises ``advantages [B]`` to zero mean and unit std (sample std, as CleanRL)."""
    if advantages.numel() < 2:
        return advantages - advantages.mean()
    return (advantages - advantages.mean()) / (advantages.std() + eps)


def ppo_loss(
    new_logprob: Tensor,
    old_logprob: Tensor,
    advantages: Tensor,
    new_values: Tensor,
    returns: Tensor,
    entropy: Tensor,
    *,
    clip_coef: float,
    vf_coef: float,
    ent_coef: float,
    norm_adv: bool = True,
    old_values: Tensor | None = None,
    clip_vloss: bool = False,
) -> PPOLoss:
    """The clipped PPO loss of one minibatch.

    Args:
        new_logprob: ``[B]`` log-probability of the taken actions under the current policy.
        old_logprob: ``[B]`` the same under the policy that collected the rollout.
        advantages: ``[B]`` GAE advantages (normalised here if ``norm_adv``).
        new_values: ``[B]`` current value predictions.
        returns: ``[B]`` value targets from ``compute_gae``.
        entropy: ``[B]`` entropy of the current action distribution.
        clip_coef: Surrogate clipping range ``eps``.
        vf_coef: Weight of the value loss.
        ent_coef: Weight of the entropy bonus.
        norm_adv: Standardise the advantages within the minibatch.
        old_values: ``[B]`` values at collection time; needed if ``clip_vloss``.
        clip_vloss: Clip the value prediction to ``old_values +- clip_coef`` (CleanRL's
            option; PPO2's value clipping).

    Returns:
        ``PPOLoss``; ``loss`` carries the gradients, the diagnostics are detached.
    """
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    adv = normalize_advantages(advantages) if norm_adv else advantages
    policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - clip_coef, 1 + clip_coef)).mean()
    if clip_vloss:
        if old_values is None:
            raise ValueError("clip_vloss=True needs old_values")
        clipped = old_values + (new_values - old_values).clamp(-clip_coef, clip_coef)
        value_loss = 0.5 * torch.max((new_values - returns) ** 2, (clipped - returns) ** 2).mean()
    else:
        value_loss = 0.5 * ((new_values - returns) ** 2).mean()
    entropy_mean = entropy.mean()
    loss = policy_loss - ent_coef * entropy_mean + vf_coef * value_loss
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return PPOLoss(
        loss=loss,
        policy_loss=policy_loss.detach(),
        value_loss=value_loss.detach(),
        entropy=entropy_mean.detach(),
        approx_kl=approx_kl,
        clipfrac=clipfrac,
    )


def ppo_loss_grads(
    new_logprob: np.ndarray,
    old_logprob: np.ndarray,
    advantages: np.ndarray,
    new_values: np.ndarray,
    returns: np.ndarray,
    entropy: np.ndarray,
    *,
    clip_coef: float,
    vf_coef: float,
    ent_coef: float,
    norm_adv: bool = True,
    old_values: np.ndarray | None = None,
    clip_vloss: bool = False,
) -> tuple[PPOLoss, np.ndarray, np.ndarray, np.ndarray]:
    """``ppo_loss`` and its gradients in ``new_logprob``, ``new_values`` and ``entropy``.

    For a policy that backpropagates by hand (the MLP baseline does, to skip autograd's
    and torch's per-operation overhead on 64-sample minibatches); so it takes and returns
    numpy arrays of one float dtype. The values equal ``ppo_loss``'s and the gradients are
    the ones autograd computes for it (``tests/test_ppo_math.py`` checks both)::

        dL/dlogp_i = -A_i * ratio_i / B    where the unclipped surrogate is the max, else 0
        dL/dV_i    = vf_coef * (V_i - R_i) / B      (clipped form: through the larger term)
        dL/dH_i    = -ent_coef / B

    Args: as ``ppo_loss``, as ``[B]`` arrays.

    Returns:
        ``(loss pieces as numpy scalars, dL/dlogp [B], dL/dV [B], dL/dH [B])``.
    """
    # x.sum() / n is what x.mean() computes, without numpy's Python-level wrapper (~4 us,
    # most of the cost on 64 samples); likewise min/max for clip and the written-out std.
    n = new_logprob.shape[0]
    logratio = new_logprob - old_logprob
    ratio = np.exp(logratio)
    adv = advantages
    if norm_adv:  # as normalize_advantages: sample std, and no division for one sample
        adv = adv - adv.sum() / n
        if n > 1:
            adv = adv / (np.sqrt((adv * adv).sum() / (n - 1)) + adv.dtype.type(1e-8))
    surrogate = -adv * ratio
    clipped_surrogate = -adv * np.minimum(np.maximum(ratio, 1 - clip_coef), 1 + clip_coef)
    policy_loss = np.maximum(surrogate, clipped_surrogate).sum() / n
    d_logprob = np.where(surrogate >= clipped_surrogate, surrogate, 0) / n
    error = new_values - returns
    if clip_vloss:
        if old_values is None:
            raise ValueError("clip_vloss=True needs old_values")
        delta = new_values - old_values
        clipped_error = old_values + np.minimum(np.maximum(delta, -clip_coef), clip_coef) - returns
        use_plain = error * error >= clipped_error * clipped_error
        chosen = np.where(use_plain, error, clipped_error)
        value_loss = 0.5 * (chosen * chosen).sum() / n
        error = np.where(use_plain, error, clipped_error * (np.abs(delta) <= clip_coef))
    else:
        value_loss = 0.5 * (error * error).sum() / n
    d_value = vf_coef * error / n
    entropy_mean = entropy.sum() / n
    d_entropy = np.full_like(entropy, -ent_coef / n)
    out = PPOLoss(
        loss=policy_loss - ent_coef * entropy_mean + vf_coef * value_loss,
        policy_loss=policy_loss,
        value_loss=value_loss,
        entropy=entropy_mean,
        approx_kl=((ratio - 1) - logratio).sum() / n,
        clipfrac=(np.abs(ratio - 1) > clip_coef).sum(dtype=ratio.dtype) / n,
    )
    return out, d_logprob, d_value, d_entropy


def scheduled_learning_rate(
    lr: float, update: int, num_updates: int, anneal: bool = True, warmup: int = 0
) -> float:
    """PPO's learning rate for update ``update`` (0-based) of ``num_updates``.

    ``lr * (1 - update / num_updates)`` with ``anneal`` (else ``lr``), times
    ``min(1, (update + 1) / warmup)`` over the first ``warmup`` updates: a linear warm-up
    (``--ppo.lr-warmup``; measured for fine-tuning in docs/transfer_study.md).
    """
    rate = lr * (1.0 - update / num_updates) if anneal else lr
    if warmup > 0:
        rate *= min(1.0, (update + 1) / warmup)
    return rate


def adapt_learning_rate(
    lr: float, kl: float, target: float, low: float, high: float, factor: float = 1.5
) -> float:
    """The KL-adaptive learning rate (rl_games, legged_gym) after a step whose approx. KL
    was ``kl``: ``lr / factor`` if ``kl > 2 target``, ``lr * factor`` if ``kl < target / 2``,
    else ``lr``; clamped to ``[low, high]``."""
    if kl > 2.0 * target:
        lr /= factor
    elif kl < target / 2.0:
        lr *= factor
    return min(max(lr, low), high)


def explained_variance(predictions: Tensor, targets: Tensor) -> float:
    """``1 - Var[targets - predictions] / Var[targets]``; NaN if the targets are constant."""
    var = targets.var()
    if var == 0:
        return float("nan")
    return float(1.0 - (targets - predictions).var() / var)


def gaussian_log_prob_entropy(
    mean: Tensor, log_std: Tensor, actions: Tensor
) -> tuple[Tensor, Tensor]:
    """Log-probability and entropy of a diagonal Gaussian with state-independent std.

    Equal to ``Normal(mean, log_std.exp()).log_prob(actions).sum(-1)`` and
    ``.entropy().sum(-1)``, without building a distribution (PPO evaluates it per
    minibatch).

    Args:
        mean: ``[B, A]``.
        log_std: ``[A]``.
        actions: ``[B, A]``.

    Returns:
        ``(log_prob [B], entropy [B])``.
    """
    z = (actions - mean) * torch.exp(-log_std)
    log_norm = log_std.sum() + 0.5 * math.log(2 * math.pi) * log_std.numel()
    log_prob = -0.5 * z.pow(2).sum(-1) - log_norm
    entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum().expand(mean.shape[0])
    return log_prob, entropy


def masked_gaussian_log_prob_entropy(
    mean: Tensor, log_std: Tensor, actions: Tensor, mask: Tensor
) -> tuple[Tensor, Tensor]:
    """``gaussian_log_prob_entropy`` over each sample's real actions only (a multi-robot
    batch, whose samples have their own std and padded actions).

    Args:
        mean: ``[B, A]``.
        log_std: ``[B, A]`` (each sample's robot's).
        actions: ``[B, A]``.
        mask: Bool ``[B, A]``: True for a real action.

    Returns:
        ``(log_prob [B], entropy [B])``, sums over the real actions.
    """
    keep = mask.to(mean.dtype)
    z = (actions - mean) * torch.exp(-log_std)
    log_prob = ((-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)) * keep).sum(-1)
    entropy = ((0.5 + 0.5 * math.log(2 * math.pi) + log_std) * keep).sum(-1)
    return log_prob, entropy
