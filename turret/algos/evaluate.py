"""Evaluation of a trained policy: undiscounted returns of whole episodes on fresh envs."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
from torch import nn

from turret.algos.vec_env import VecEnv, make_env
from turret.errors import ConfigError


def evaluate(
    policy: nn.Module,
    env_id: str,
    obs_mode: str,
    episodes: int,
    seed: int = 0,
    deterministic: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> np.ndarray:
    """Undiscounted returns ``[episodes]``: one episode in each of ``episodes`` batched envs.

    Args:
        deterministic: Act with the distribution's mean instead of sampling.
        env_kwargs: Env constructor arguments (as in training; see ``RunConfig.env_kwargs``).
    """
    if episodes < 1:
        raise ConfigError(f"--episodes must be positive, got {episodes}")
    envs = VecEnv([functools.partial(make_env, env_id, obs_mode, env_kwargs)] * episodes, seed=seed)
    obs = torch.from_numpy(envs.reset())
    returns = np.full(episodes, np.nan)
    running = np.zeros(episodes)
    policy.eval()
    with torch.no_grad():
        while np.isnan(returns).any():
            dist = policy.distribution(obs)
            step = envs.step((dist.mean if deterministic else dist.sample()).numpy())
            running += step.rewards
            first_end = (step.terminated | step.truncated) & np.isnan(returns)
            returns[first_end] = running[first_end]
    envs.close()
    return returns
