"""Which trained policy a transfer's target starts as, read from checkpoint metadata.

``TransferConfig.init_target`` starts the target as the source nearest in size, and the
``finetune`` preset's PPO rate and start std depend on whether that start is a policy of
the target's own robot (``TransferConfig.own_robot_kl``, ``new_robot_std_scale``); that is
found here, before any network is built.
"""

from __future__ import annotations

from turret.algos.loading import source_meta
from turret.envs.registry import resolve
from turret.persist.config import RunConfig


def nearest_source(action_dims: list[int], action_dim: int) -> int:
    """Index of the source whose robot's number of actions (``action_dims``) is nearest
    ``action_dim`` (the first on a tie): the one ``TransferConfig.init_target`` starts the
    target from."""
    gaps = [abs(n - action_dim) for n in action_dims]
    return gaps.index(min(gaps))


def own_robot_start(sources: tuple[str, ...], init_target: bool, run: RunConfig) -> str | None:
    """The policy the target of ``run`` starts as, if it was trained on the target's own
    robot (the same robot under ``resolve`` and the same env kwargs), else None.

    The start is ``run.init_from``, else with ``init_target`` the nearest of ``sources``. Read from
    the checkpoints' metadata: the target's number of actions is that of an own-robot
    source, so the nearest source is found without building the robot.
    """
    if run.init_from:
        starts = [run.init_from]
    elif init_target:
        starts = list(sources)
    else:
        return None
    envs = [source_meta(s)["env"] for s in starts]
    target = (resolve(run.env), run.env_kwargs_dict)
    own = [(resolve(e["env_id"]), e.get("env_kwargs", {})) == target for e in envs]
    if not any(own):
        return None
    start = nearest_source([e["action_dim"] for e in envs], envs[own.index(True)]["action_dim"])
    return starts[start] if own[start] else None


def start_source(sources: tuple[str, ...], init_target: bool, run: RunConfig) -> str | None:
    """The policy the target of ``run`` starts as: ``run.init_from``, else with
    ``init_target`` the source nearest in number of actions (as ``make_transfer_policy``
    picks it), else None (a fresh target). Read from checkpoint metadata and the target env.
    """
    if run.init_from:
        return run.init_from
    if not (init_target and sources):
        return None
    from turret.envs.registry import make

    env = make(run.env, **run.env_kwargs_dict)
    try:
        action_dim = int(env.action_space.shape[0])
    finally:
        env.close()
    dims = [source_meta(s)["env"]["action_dim"] for s in sources]
    return sources[nearest_source(dims, action_dim)]
