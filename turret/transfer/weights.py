"""The math of TURRET's adaptive policy transfer (paper §"Adaptive Policy Transfer";
docs/spec.md §4).

Pure functions of tensors:

    d_i^2     = ||s_emb - s_emb_i||^2                                     embedding_sq_distances
    omega_i   = softmax_i( 1 / (tau * (d_i^2 + eps)) )                   transfer_weights
    z^j      <- p * z^j + (1 - p) * sum_i omega_i * z_i^j                lateral_mix
    p(t)      = p_start + (1 - p_start) * min(1, t / (ramp * T))          p_schedule

and the transfer study's alternatives to the paper's gradient path (all opt-in):

    z^j      <- z^j + (1 - p) * sum_i omega_i * z_i^j      lateral_mix(rule="additive")
    z_i^j    <- U_i^j z_i^j    (U_i^j learned, initialised to I)        adapt
    p         = max(p(t), softmax(theta)_0)   (theta learned)            learned_p

and the "w/o distance" ablation's weights, a softmax over each source's average return
on the target (CAT, You et al. 2022), standardised so that the weights do not depend on
the reward scale (``performance_weights``).

``tau`` is 1 in the paper (the default). It is an opt-in extension: when the embeddings
are far apart (``d^2`` of 100 or more, as in the demo) the logits ``1/d^2`` are all near 0
and omega is uniform whatever the distances; a ``tau`` of the order of ``1/d^2`` restores
the contrast. ``relative=True`` (also opt-in) is the scale-free alternative: each
``d_i^2`` is divided by its mean over the sources at the same state before inverting, so
omega depends only on how the distances compare, not on the embedding scale. See
docs/transfer.md.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def transfer_weights(
    s_emb: Tensor,
    s_emb_sources: Tensor,
    eps: float = 1e-8,
    temperature: float = 1.0,
    relative: bool = False,
) -> Tensor:
    """Per-state source weights from embedding distances.

    Args:
        s_emb: Target embeddings ``[B, D]``.
        s_emb_sources: Each source's embedding of the same states ``[S, B, D]``.
        eps: Keeps ``1 / d^2`` finite when a source's embedding equals the target's.
        temperature: ``tau`` (1 = the paper); smaller sharpens omega.
        relative: Use ``d_i^2 / mean_k d_k^2`` (per state) in place of ``d_i^2``: omega
            is then unchanged when all embeddings are scaled by a common factor. False is
            the paper.

    Returns:
        ``omega [B, S]``: non-negative, sums to 1 over sources; the nearest source gets the
        largest weight.
    """
    sq_dist = embedding_sq_distances(s_emb, s_emb_sources)
    if relative:
        # A state where every source coincides with the target (mean 0) gets 0 / eps = 0
        # for all sources, i.e. uniform weights, as the absolute form gives there.
        sq_dist = sq_dist / sq_dist.mean(0, keepdim=True).clamp_min(eps)
    return torch.softmax(1.0 / (temperature * (sq_dist + eps)), dim=0).transpose(0, 1)


def embedding_sq_distances(s_emb: Tensor, s_emb_sources: Tensor) -> Tensor:
    """``||s_emb - s_emb_i||^2`` as ``[S, B]``, for ``s_emb [B, D]`` and ``[S, B, D]``."""
    if s_emb_sources.dim() != 3 or s_emb_sources.shape[1:] != s_emb.shape:
        raise ValueError(
            f"s_emb_sources must be [S, B, D] with [B, D] = {tuple(s_emb.shape)}, got "
            f"{tuple(s_emb_sources.shape)}"
        )
    return (s_emb.unsqueeze(0) - s_emb_sources).pow(2).sum(-1)


def lateral_mix(
    z: Tensor, z_sources: Tensor, omega: Tensor, p: float | Tensor, rule: str = "convex"
) -> Tensor:
    """Mixes one hidden layer's pre-activations with the sources'.

    ``rule="convex"`` is the paper's ``p z + (1 - p) sum_i omega_i z_i``: while ``p`` is
    small the target's own ``z`` (and every target parameter below it) gets gradients
    scaled by ``p``. ``rule="additive"`` is ``z + (1 - p) sum_i omega_i z_i``: the target's
    path keeps its full gradient from the first update and the sources' input fades out
    as ``p`` rises (the lateral form of Progressive Networks, Rusu et al. 2016).

    Args:
        z: Target pre-activation ``z^j [B, ..., H]`` (``[B, A, H]`` for a per-joint head:
            every joint mixes with the same state's ``omega``).
        z_sources: Sources' own pre-activations ``z_i^j`` ``[S, B, ..., H]``.
        omega: Source weights ``[B, S]`` (rows sum to 1).
        p: Independence of the target, in ``[0, 1]`` (a float, or a 0-d tensor when it is
            learned); ``p = 1`` returns ``z`` itself.
        rule: ``convex`` (the paper) or ``additive``.

    Returns:
        ``p * z + (1 - p) * sum_i omega_i z_i^j``, shaped like ``z``.
    """
    if p >= 1.0:
        return z
    mixed = torch.einsum("bs,sb...->b...", omega, z_sources)
    if rule == "additive":
        return z + (1.0 - p) * mixed
    return p * z + (1.0 - p) * mixed


def adapt(z_sources: Tensor, U: Tensor) -> Tensor:
    """Learned lateral adapters: each source's pre-activations through its own matrix.

    Args:
        z_sources: ``z_i^j [S, B, ..., H]``.
        U: ``U_i^j [S, K, H]`` (identity at initialisation, so ``adapt`` starts as a no-op).

    Returns:
        ``U_i^j z_i^j [S, B, ..., K]``.
    """
    return torch.einsum("s...h,skh->s...k", z_sources, U)


def learned_p(scheduled: Tensor, logits: Tensor) -> Tensor:
    """CAT/MIKT-style learned independence, floored by the schedule.

    ``softmax(logits)[0]`` is the target's learned share (CAT initialises the logits at
    -0.1 for the student and 0.01 for the teachers: 0.47); the schedule ``scheduled``
    (a 0-d tensor) is a floor, so ``p`` still reaches 1 at the ramp's end, where the
    sources are removed. The gradient reaches ``logits`` only while the learned share is
    above the schedule.
    """
    return torch.maximum(scheduled, torch.softmax(logits, dim=0)[0])


def p_schedule(
    step: int, total_steps: int, p_start: float = 0.0, ramp_fraction: float = 0.5
) -> float:
    """The target's independence ``p`` after ``step`` of ``total_steps`` environment steps.

    Linear from ``p_start`` to 1 over the first ``ramp_fraction`` of training, then 1, at
    which point the sources are no longer evaluated (docs/spec.md §4). ``ramp_fraction = 0`` gives
    ``p = 1`` from the start (no transfer).
    """
    if ramp_fraction <= 0.0:
        return 1.0
    frac = min(1.0, max(0.0, step / (ramp_fraction * total_steps)))
    return p_start + (1.0 - p_start) * frac


def performance_weights(mean_returns: Tensor, temperature: float = 1.0) -> Tensor:
    """The "w/o distance" ablation: one weight per source from its return on the target.

    Args:
        mean_returns: ``[S]`` average episodic return of the target when it listens only
            to source ``i``.
        temperature: Softmax temperature over the *standardised* returns (z-scores), so a
            reward scale change does not turn the weights one-hot.

    Returns:
        ``omega [S]``, summing to 1; uniform when all returns are equal.
    """
    r = mean_returns.to(torch.float64)
    if r.numel() == 1:
        return torch.ones(1, dtype=mean_returns.dtype)
    std = r.std(unbiased=False)
    z = (r - r.mean()) / std if std > 0 else torch.zeros_like(r)
    return torch.softmax(z / temperature, dim=0).to(mean_returns.dtype)


def entropy(omega: Tensor) -> Tensor:
    """Entropy (nats) of weight rows ``[..., S]``; ``log S`` is uniform, 0 is one-hot."""
    return -(omega * torch.log(omega.clamp_min(1e-12))).sum(-1)


def max_entropy(num_sources: int) -> float:
    return math.log(num_sources)


def kickstart_weight(fraction: float, beta: float, kickstart_fraction: float) -> float:
    """The distillation weight after ``fraction`` of training: ``beta`` falling linearly to 0
    at ``kickstart_fraction`` (kickstarting's annealed teacher weight)."""
    return beta * max(0.0, 1.0 - fraction / kickstart_fraction)


def value_weights(prior: Tensor, source_values: Tensor, temperature: float = 1.0) -> Tensor:
    """Per-state source weights: ``softmax_i(log prior_i + z_i(s) / temperature)``, with
    ``z_i(s)`` source ``i``'s value of the state standardised over the sources (so that the
    value scale does not matter): the source that expects most of a state gains weight there.

    Args:
        prior: ``[S]`` state-independent weights (``performance_weights``), summing to 1.
        source_values: ``[S, B]`` each source's value estimate of the target's states.
        temperature: Softmax temperature of the standardised values.

    Returns:
        ``omega [B, S]``, rows summing to 1; ``prior`` where every source values a state alike.
    """
    v = source_values.transpose(0, 1)
    std = v.std(1, unbiased=False, keepdim=True)
    z = torch.where(std > 0, (v - v.mean(1, keepdim=True)) / std.clamp_min(1e-12), 0.0)
    return torch.softmax(prior.clamp_min(1e-12).log() + z / temperature, dim=1)


def distillation_loss(mean: Tensor, log_std: Tensor, source_means: Tensor, omega: Tensor) -> Tensor:
    """Kickstarting's loss toward the sources: ``mean_b sum_i omega_bi KL(pi_i || pi)``, where
    ``pi_i = N(mu_i, sigma)`` is source ``i``'s action mean at the target's std (detached), so
    ``KL = sum_a (mu_a - mu_ia)^2 / (2 sigma_a^2)``. Its minimum over ``mu`` is the
    omega-weighted mean of the sources' means.

    Args:
        mean: ``[B, A]`` the target's action means (with gradient).
        log_std: ``[A]`` the target's log-std (no gradient flows through it).
        source_means: ``[S, B, A]`` the sources' action means on the same states.
        omega: ``[B, S]`` source weights, rows summing to 1.

    Returns:
        A scalar.
    """
    inv_var = torch.exp(-2.0 * log_std.detach())
    kl = 0.5 * ((mean.unsqueeze(0) - source_means).pow(2) * inv_var).sum(-1)  # [S, B]
    return (omega.transpose(0, 1) * kl).sum(0).mean()
