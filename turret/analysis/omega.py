"""Interpretability of a transfer run: which source the target listens to, state by state."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from turret.errors import CheckpointError


def rollout_omega(
    run: str | Path, seed: int = 0, max_steps: int = 1000, deterministic: bool = True
) -> tuple[np.ndarray, list[str], float]:
    """Rolls out one episode of a ``turret-transfer`` policy, recording omega per step.

    Omega is computed from the policy's own embeddings (or, for the ``performance``
    ablation, its last measured weights) whatever ``p`` is; the actions are the policy's
    at its saved ``p`` (1 after training: the target network alone).

    Returns:
        ``omega [T, S]``, the source names, and the episode's undiscounted return.
    """
    import turret
    from turret.experiments.checkpoint import load_policy
    from turret.transfer.policy import TransferPolicy

    policy, meta = load_policy(run)
    if not isinstance(policy, TransferPolicy):
        raise CheckpointError(
            f"{run} holds a {meta.get('method')!r} policy; `turret omega` needs a run of "
            "`turret transfer` (method turret-transfer)."
        )
    env = turret.make(meta["env"]["env_id"], obs_mode="graph", **meta["env"].get("env_kwargs", {}))
    obs, _ = env.reset(seed=seed)
    omegas, total = [], 0.0
    with torch.no_grad():
        for _ in range(max_steps):
            x = torch.from_numpy(obs).unsqueeze(0)
            omegas.append(policy.omega(x)[0].numpy())
            dist = policy.distribution(x)
            action = dist.mean if deterministic else dist.sample()
            obs, reward, terminated, truncated, _ = env.step(action[0].numpy())
            total += float(reward)
            if terminated or truncated:
                break
    env.close()
    return np.stack(omegas), list(policy.source_names), total
