"""Which trained policy a transfer's target starts as, and loading the sources.

``TransferConfig.init_target`` starts the target as one of its sources, chosen by
``TransferConfig.start_rule``: ``nearest`` (the robot nearest in number of actions, read from
checkpoint metadata) or ``evaluation`` (each source's zero-shot return on the target, the
best; CAT's rule, You et al. 2022). The ``finetune`` preset's PPO rate and start std depend
on whether that start is a policy of the target's own robot (``TransferConfig.own_robot_kl``,
``new_robot_std_scale``); that is found here, before the run's network is built.
"""

from __future__ import annotations

import functools
import json
from typing import Any

import numpy as np
import torch

from turret.algos.loading import source_meta
from turret.envs.registry import resolve
from turret.errors import CheckpointError
from turret.persist.config import RunConfig

#: Env seed of the first episode of ``source_returns`` (the same episodes for every source).
RANK_SEED = 2_000_003


def load_source(source: str) -> tuple[Any, dict]:
    """Loads a frozen structured source policy; returns ``(TurretPolicy, meta)``.

    Raises:
        CheckpointError: missing or corrupt checkpoint, or not a structured policy.
    """
    from turret.algos.loading import load_policy, resolve_source
    from turret.nn.structured import TurretPolicy

    policy, meta = load_policy(resolve_source(source))
    if meta.get("method") == "turret-transfer":
        # a transferred target is a structured policy of its robot like any other
        policy = policy.target
    if not isinstance(policy, TurretPolicy):
        raise CheckpointError(
            f"source {source!r} is a {meta.get('method')!r} policy; transfer needs structured "
            "sources trained with `turret train --method turret` (an MLP cannot read another "
            "robot's graph); MLP `ppo` sources are the CAT baseline's: `turret transfer "
            "--method cat`."
        )
    return policy, meta


def nearest_source(action_dims: list[int], action_dim: int) -> int:
    """Index of the source whose robot's number of actions (``action_dims``) is nearest
    ``action_dim`` (the first on a tie): the ``nearest`` rule's start."""
    gaps = [abs(n - action_dim) for n in action_dims]
    return gaps.index(min(gaps))


def best_source(returns: list[float]) -> int:
    """Index of the highest return (the first on a tie): the ``evaluation`` rule's start."""
    return max(range(len(returns)), key=lambda i: (returns[i], -i))


def source_returns(
    sources: tuple[str, ...], env_id: str, env_kwargs: dict, episodes: int
) -> tuple[float, ...]:
    """Each source's zero-shot return on the target robot: its mean actions over
    ``episodes`` whole episodes, the same episodes (env seeds from ``RANK_SEED``) for every
    source. Deterministic and free of side effects on the RNGs (a run trains alike whether or
    not it measured them), so a run and its resume choose alike; computed once per process.

    Raises:
        ConfigError: a source cannot act on the target (a global decoder, another robot).
    """
    key = json.dumps(env_kwargs, sort_keys=True)
    return _source_returns(tuple(sources), env_id, key, episodes)


@functools.lru_cache(maxsize=16)
def _source_returns(
    sources: tuple[str, ...], env_id: str, env_kwargs_json: str, episodes: int
) -> tuple[float, ...]:
    from turret.algos.evaluate import evaluate_episodes
    from turret.envs.registry import make

    kwargs = json.loads(env_kwargs_json)
    env = make(env_id, obs_mode="graph", **kwargs)
    try:
        morphology = env.unwrapped.morphology
    finally:
        env.close()
    returns = []
    numpy_state = np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        for source in sources:
            policy = load_source(source)[0].for_morphology(morphology)
            result = evaluate_episodes(
                policy, env_id, "graph", episodes, RANK_SEED, deterministic=True, env_kwargs=kwargs
            )
            returns.append(float(result["return"].mean()))
    np.random.set_state(numpy_state)
    return tuple(returns)


def start_index(
    sources: tuple[str, ...],
    rule: str,
    env_id: str,
    env_kwargs: dict,
    episodes: int,
    action_dim: int | None = None,
) -> int:
    """Index in ``sources`` of the one the target starts as under ``rule``: the one rule
    that ``make_transfer_policy``, ``own_robot_start`` and ``start_source`` all follow.

    ``nearest`` compares each source's number of actions (checkpoint metadata) with the
    target's, ``action_dim``, building the target env only when it is not given.
    """
    if rule == "evaluation":
        return best_source(list(source_returns(sources, env_id, env_kwargs, episodes)))
    if action_dim is None:
        from turret.envs.registry import make

        env = make(env_id, **env_kwargs)
        try:
            action_dim = int(env.action_space.shape[0])
        finally:
            env.close()
    return nearest_source([source_meta(s)["env"]["action_dim"] for s in sources], action_dim)


def own_robot_start(
    sources: tuple[str, ...],
    init_target: bool,
    run: RunConfig,
    rule: str = "nearest",
    episodes: int = 8,
) -> str | None:
    """The policy the target of ``run`` starts as, if it was trained on the target's own
    robot (the same robot under ``resolve`` and the same env kwargs), else None.

    The start is ``run.init_from``, else with ``init_target`` the source ``rule`` picks. With
    ``nearest`` it is read from the checkpoints' metadata: the target's number of actions is
    that of an own-robot source, so the nearest source is found without building the robot.
    """
    if run.init_from:
        starts = [run.init_from]
    elif init_target:
        starts = list(sources)
    else:
        return None
    envs = [source_meta(s)["env"] for s in starts]
    target = (resolve(run.env), run.env_kwargs_dict)
    own = [
        not e.get("robots") and (resolve(e["env_id"]), e.get("env_kwargs", {})) == target
        for e in envs
    ]  # a policy of several robots is another robot's, even with the target among them
    if not any(own):
        return None
    # an own-robot source has the target's number of actions: no need to build the robot;
    # an --init-from start is the only candidate, so there is nothing to evaluate
    action_dim = envs[own.index(True)]["action_dim"]
    rule = "nearest" if run.init_from else rule
    start = start_index(tuple(starts), rule, run.env, run.env_kwargs_dict, episodes, action_dim)
    return starts[start] if own[start] else None


def start_source(
    sources: tuple[str, ...],
    init_target: bool,
    run: RunConfig,
    rule: str = "nearest",
    episodes: int = 8,
) -> str | None:
    """The policy the target of ``run`` starts as: ``run.init_from``, else with
    ``init_target`` the source ``rule`` picks (as ``make_transfer_policy`` does), else None
    (a fresh target)."""
    if run.init_from:
        return run.init_from
    if not (init_target and sources):
        return None
    return sources[start_index(tuple(sources), rule, run.env, run.env_kwargs_dict, episodes)]
