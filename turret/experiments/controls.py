"""Control policies for transfer experiments: an untrained ("noise") source.

A transfer that helps only by accident (extra parameters, a different initialisation, a
changed gradient path) helps just as much from a source that knows nothing. The noise
control therefore uses a source of the same architecture with random weights, saved like
any trained policy so that ``--source`` and ``--init-from`` take it unchanged:

    turret untrained --env Centipede-4 --run-dir results/controls/noise_c4 \\
        --normaliser-from Centipede-4 --model.preset paper

``--normaliser-from`` copies a trained policy's observation normaliser, so that the only
difference from that policy is the weights (an identity normaliser would also change the
scale of every input). ``--log-std-from`` copies its log-std too: the control of a
fine-tune (``--init-from``, ``init_target``), which starts the target with the source's
std. A trained policy's std is near 0.3 against a fresh one's 1, and on the Centipedes,
whose reward pays 1 per step alive and charges ``2/n * sum(a^2)``, a small std alone is
worth hundreds of return; a control with std 1 would hide that.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from turret.errors import CheckpointError, ConfigError

log = logging.getLogger(__name__)


def save_untrained(
    env_id: str,
    run_dir: Path,
    model_cfg: Any,
    seed: int = 0,
    normaliser_from: str | None = None,
    log_std_from: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> Path:
    """Writes an untrained structured policy for ``env_id`` as ``run_dir/model.*``.

    Raises:
        ConfigError: ``run_dir`` already holds a policy.
        CheckpointError: ``normaliser_from`` is missing or reads other node features;
            ``log_std_from`` has another number of actions.
    """
    from turret.algos.loading import load_policy, resolve_source
    from turret.algos.policy import get_method
    from turret.algos.run_setup import env_info_of, make_vec_env
    from turret.persist.checkpoint import policy_meta, save_policy
    from turret.persist.config import RunConfig

    run_dir = Path(run_dir)
    if (run_dir / "model.json").exists():
        raise ConfigError(f"{run_dir} already holds a policy; choose a new --run-dir")
    spec = get_method("turret")
    kwargs = json.dumps(env_kwargs) if env_kwargs else ""
    envs = make_vec_env(RunConfig(env=env_id, env_kwargs=kwargs, num_envs=1, seed=seed), spec)
    try:
        info = env_info_of(envs, env_id, env_kwargs or {})
    finally:
        envs.close()
    torch.manual_seed(seed)
    policy = spec.factory(info, model_cfg)

    def trained_policy(source: str):  # a transfer run stands for its target network
        trained, _ = load_policy(resolve_source(source))
        return getattr(trained, "target", trained)

    if normaliser_from is not None:
        trained = trained_policy(normaliser_from)
        src, dst = trained.obs_normalizer.state_dict(), policy.obs_normalizer.state_dict()
        if any(src[k].shape != v.shape for k, v in dst.items()):
            raise CheckpointError(
                f"{normaliser_from}'s normaliser reads other node features than {env_id}'s"
            )
        policy.obs_normalizer.load_state_dict(src)
    if log_std_from is not None:
        trained = trained_policy(log_std_from)
        if hasattr(trained, "log_std_for"):  # a policy of several robots: its std for this one
            with torch.no_grad():
                policy.log_std.copy_(trained.log_std_for(policy.morphology))
        elif trained.log_std.shape != policy.log_std.shape:
            raise CheckpointError(
                f"{log_std_from} has {trained.log_std.numel()} actions, {env_id} "
                f"{policy.log_std.numel()}; --log-std-from needs a policy of the same robot"
            )
        else:
            with torch.no_grad():
                policy.log_std.copy_(trained.log_std)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = policy_meta(spec.name, model_cfg, info, spec.obs_mode)
    meta.update(
        global_step=0,
        untrained={"seed": seed, "normaliser_from": normaliser_from, "log_std_from": log_std_from},
    )
    return save_policy(run_dir / "model", policy, meta)


def make_controls(controls: Iterable[Any]) -> list[Path]:
    """Makes each ``turret.experiments.spec.Control`` whose directory holds no policy yet:
    an untrained copy of its ``like`` (that policy's robot, env arguments and network;
    seed 0; its normaliser, and its log-std with ``log_std``). Returns the paths made.

    Raises:
        CheckpointError: ``like`` is missing or not a structured policy.
    """
    from turret.algos.loading import source_meta
    from turret.nn.structured import StructuredConfig
    from turret.persist.config import from_dict

    made = []
    for c in {c.path: c for c in controls}.values():
        if (Path(c.path) / "model.json").is_file():
            continue
        meta = source_meta(c.like)
        if meta.get("method") != "turret":
            raise CheckpointError(
                f"control {c.path}: {c.like!r} is a {meta.get('method')!r} policy; an untrained "
                "control copies a structured one (`turret train --method turret`)"
            )
        env = meta["env"]
        model = from_dict(StructuredConfig, meta["model_config"])
        log.info("making the control %s: an untrained copy of %s", c.path, c.like)
        save_untrained(
            env["env_id"], Path(c.path), model, 0, c.like, c.like if c.log_std else None,
            env_kwargs=env.get("env_kwargs", {}),
        )  # fmt: skip
        made.append(Path(c.path))
    return made
