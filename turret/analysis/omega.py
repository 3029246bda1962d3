"""Interpretability of a transfer run: which source the target listens to, state by state."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from turret.errors import CheckpointError, ConfigError


class OmegaRollout(NamedTuple):
    """One episode of a transfer policy, as ``rollout_omega`` records it."""

    omega: np.ndarray
    """``[T, S]`` source weights per step."""
    sq_dist: np.ndarray
    """``[T, S]`` squared distances ``||s_emb - s_emb_i||^2`` they come from."""
    source_names: list[str]
    episode_return: float
    """Undiscounted return of the episode."""


def rollout_omega(
    run: str | Path,
    seed: int = 0,
    max_steps: int = 1000,
    deterministic: bool = True,
    temperature: float | None = None,
    distance: str | None = None,
) -> OmegaRollout:
    """Rolls out one episode of a ``turret-transfer`` policy, recording omega per step.

    Omega is computed from the policy's own embeddings (or, for the ``performance``
    ablation, its last measured weights) whatever ``p`` is; the actions are the policy's
    at its saved ``p`` (1 after training: the target network alone), so ``temperature``
    and ``distance`` (see ``TransferPolicy.omega``) change the recorded weights, not the
    episode.
    """
    import turret
    from turret.algos.loading import load_policy
    from turret.transfer.config import OMEGA_DISTANCES
    from turret.transfer.policy import TransferPolicy

    policy, meta = load_policy(run)
    if not isinstance(policy, TransferPolicy):
        raise CheckpointError(
            f"{run} holds a {meta.get('method')!r} policy; `turret omega` needs a run of "
            "`turret transfer` (method turret-transfer)."
        )
    if temperature is not None and not temperature > 0:
        raise ConfigError(f"--temperature must be positive, got {temperature}")
    if distance is not None and distance not in OMEGA_DISTANCES:
        raise ConfigError(f"--distance must be 'absolute' or 'relative', got {distance!r}")
    env = turret.make(meta["env"]["env_id"], obs_mode="graph", **meta["env"].get("env_kwargs", {}))
    obs, _ = env.reset(seed=seed)
    omegas, distances, total = [], [], 0.0
    with torch.no_grad():
        for _ in range(max_steps):
            x = torch.from_numpy(obs).unsqueeze(0)
            omega, sq_dist = policy.omega(x, temperature, distance)
            omegas.append(omega[0].numpy())
            distances.append(sq_dist[0].numpy())
            dist = policy.distribution(x)
            action = dist.mean if deterministic else dist.sample()
            obs, reward, terminated, truncated, _ = env.step(action[0].numpy())
            total += float(reward)
            if terminated or truncated:
                break
    env.close()
    return OmegaRollout(np.stack(omegas), np.stack(distances), list(policy.source_names), total)
