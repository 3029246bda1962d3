"""Rebuilding a saved policy from its files alone: ``load_policy``.

A policy checkpoint (``turret.persist.checkpoint.save_policy``) names its method, model
config and env shapes; the method registry (``turret.algos.policy``) turns them back into
the network. It sits in ``algos``, above the persistence package, because it needs the
registry and, for old checkpoints without a stored morphology, the envs.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torch import nn

from turret.errors import CheckpointError
from turret.persist.checkpoint import checkpoint_paths, load_checkpoint, read_checkpoint_meta

#: The shipped source policies (``turret zoo``), one folder per robot.
ZOO_DIR = Path(__file__).resolve().parent.parent / "zoo"


def resolve_source(source: str) -> Path:
    """A source's directory: a run directory, or a shipped zoo policy by name.

    Raises:
        CheckpointError: neither exists.
    """
    path = Path(source)
    if path.is_dir():
        return path
    if (ZOO_DIR / source).is_dir():
        return ZOO_DIR / source
    zoo = sorted(p.name for p in ZOO_DIR.iterdir() if p.is_dir()) if ZOO_DIR.is_dir() else []
    raise CheckpointError(
        f"source {source!r} is neither a run directory nor a zoo policy; pass the run "
        f"directory of a `turret train --method turret` run or one of: {', '.join(zoo) or '(none)'}."
    )


def source_meta(source: str) -> dict[str, Any]:
    """A source's ``model.json`` metadata (``resolve_source``'s names), without its tensors."""
    return read_checkpoint_meta(resolve_source(source) / "model")


def _resolve_policy_stem(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.is_dir():
        return path / "model"
    return checkpoint_paths(path)[1].with_suffix("")


def load_policy(path: str | os.PathLike) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuilds a saved policy from its files alone; returns ``(policy, meta)``.

    Args:
        path: A run directory (its ``model.*``), a checkpoint stem, or either file's path.

    Raises:
        CheckpointError: missing/corrupt files or weights that do not fit the network.
    """
    from turret.algos.policy import EnvInfo, get_method
    from turret.persist.config import from_dict

    state, meta = load_checkpoint(_resolve_policy_stem(path))
    try:
        spec = get_method(meta["method"])
        model_cfg = from_dict(spec.config_cls, meta["model_config"])
        env = meta["env"]
    except KeyError as e:
        raise CheckpointError(f"checkpoint {path} lacks {e}; it is not a policy checkpoint") from e
    morphology = _morphology(env) if spec.obs_mode == "graph" else None
    info = EnvInfo(
        env["env_id"],
        tuple(env["obs_shape"]),
        int(env["action_dim"]),
        morphology,
        dict(env.get("env_kwargs", {})),
    )
    policy = spec.factory(info, model_cfg)
    try:
        policy.load_state_dict(state["policy"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"weights in {path} do not fit method {spec.name!r}: {e}") from e
    policy.eval()
    return policy, meta


def _morphology(env: dict[str, Any]) -> Any:
    """The env's morphology: from the JSON if ``Morphology.from_dict`` exists, else the env."""
    from turret.envs.morphology import Morphology

    if env.get("morphology") is not None and hasattr(Morphology, "from_dict"):
        return Morphology.from_dict(env["morphology"])
    from turret.algos.vec_env import make_env

    made = make_env(env["env_id"], env.get("obs_mode", "graph"), env.get("env_kwargs"))
    try:
        return made.unwrapped.morphology
    finally:
        made.close()
