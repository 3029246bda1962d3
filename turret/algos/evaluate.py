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
    out = evaluate_episodes(policy, env_id, obs_mode, episodes, seed, deterministic, env_kwargs)
    return out["return"]


def evaluate_episodes(
    policy: nn.Module,
    env_id: str,
    obs_mode: str,
    episodes: int,
    seed: int = 0,
    deterministic: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """``evaluate`` with each episode's length and reward terms: ``{"return", "length",
    "reward_forward", ...}``, each ``[episodes]``.

    The reward terms are the env's ``info["reward_*"]`` summed over the episode (the
    turret robots report forward, survive, ctrl and contact). They tell walking from
    standing: on the Centipedes, 1 per step alive is most of the return of a policy that
    stands still.
    """
    if episodes < 1:
        raise ConfigError(f"--episodes must be positive, got {episodes}")
    envs = VecEnv([functools.partial(make_env, env_id, obs_mode, env_kwargs)] * episodes, seed=seed)
    device = next(policy.parameters()).device
    obs = torch.from_numpy(envs.reset()).to(device)
    returns, lengths = np.full(episodes, np.nan), np.zeros(episodes)
    running, terms = np.zeros(episodes), {}
    policy.eval()
    with torch.no_grad():
        while np.isnan(returns).any():
            open_ = np.isnan(returns)
            dist = policy.distribution(obs)
            step = envs.step((dist.mean if deterministic else dist.sample()).cpu().numpy())
            obs = torch.from_numpy(step.obs).to(device)
            running += step.rewards
            lengths += open_
            for i in np.flatnonzero(open_):
                for key, value in envs.infos[i].items():
                    if key.startswith("reward_"):
                        terms.setdefault(key, np.zeros(episodes))[i] += float(value)
            first_end = (step.terminated | step.truncated) & open_
            returns[first_end] = running[first_end]
    envs.close()
    return {"return": returns, "length": lengths, **terms}


#: Offset of the jumpstart's env seeds from the run's seed (training's envs use the seed).
JUMPSTART_SEED_OFFSET = 1_000_003


def measure_jumpstart(
    policy: nn.Module,
    env_id: str,
    obs_mode: str,
    episodes: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Returns of the initial policy on whole episodes: ``RUN/jumpstart.json``.

    Actions are sampled, as in the first rollout, so the number is what training starts
    from. The envs are fresh and the torch RNG is forked, so a run with the measurement
    trains exactly like one without it (``tests/test_jumpstart.py``).

    Returns:
        ``{"episodes", "mean", "std", "returns", "terms", "deterministic", "seed"}``;
        ``terms``: the mean episode length and reward terms (``evaluate_episodes``).
    """
    device = next(policy.parameters()).device
    eval_seed = seed + JUMPSTART_SEED_OFFSET
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(eval_seed)
        result = evaluate_episodes(
            policy,
            env_id,
            obs_mode,
            episodes,
            eval_seed,
            deterministic=False,
            env_kwargs=env_kwargs,
        )
    returns = result["return"]
    return {
        "episodes": episodes,
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "returns": [float(r) for r in returns],
        "terms": {k: float(v.mean()) for k, v in result.items() if k != "return"},
        "deterministic": False,
        "seed": eval_seed,
    }


def measure_robots(
    policy: nn.Module,
    robots: Any,
    episodes: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``measure_jumpstart`` on every robot of a multi-robot policy's set, each with its own
    plain policy (``for_morphology``): ``{"mean": the robots' mean, "std", "episodes",
    "robots": {name: that robot's measure_jumpstart}}``."""
    per = {
        name: measure_jumpstart(
            policy.for_morphology(m), name, "graph", episodes, seed, env_kwargs
        )
        for name, m in zip(robots.names, robots.morphologies, strict=True)
    }  # fmt: skip
    means = [r["mean"] for r in per.values()]
    return {
        "episodes": episodes,
        "mean": float(np.mean(means)),
        "std": float(np.std(means)),
        "robots": per,
        "deterministic": False,
        "seed": seed + JUMPSTART_SEED_OFFSET,
    }


def start_observations(
    policy: nn.Module,
    env_id: str,
    obs_mode: str,
    steps: int,
    num_envs: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
) -> torch.Tensor:
    """``[S, *obs_shape]`` raw observations (``S`` = ``steps`` rounded up to whole steps of
    ``num_envs`` envs) that the policy's sampled actions reach on fresh envs, under a forked
    torch RNG: what a start sees of a robot before it trains on it."""
    envs = VecEnv([functools.partial(make_env, env_id, obs_mode, env_kwargs)] * num_envs, seed=seed)
    device = next(policy.parameters()).device
    seen = []
    policy.eval()
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []), torch.no_grad():
        torch.manual_seed(seed)
        obs = envs.reset()
        for _ in range(-(-steps // num_envs)):
            seen.append(torch.from_numpy(obs.copy()))
            action = policy.distribution(torch.from_numpy(obs).to(device)).sample()
            obs = envs.step(action.cpu().numpy()).obs
    envs.close()
    return torch.cat(seen)
