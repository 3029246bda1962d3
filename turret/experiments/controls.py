"""Control policies for transfer experiments: an untrained ("noise") source.

A transfer that helps only by accident (extra parameters, a different initialisation, a
changed gradient path) helps just as much from a source that knows nothing. The noise
control therefore uses a source of the same architecture with random weights, saved like
any trained policy so that ``--source`` and ``--init-from`` take it unchanged:

    turret untrained --env Centipede-4 --run-dir results/controls/noise_c4 \\
        --normaliser-from Centipede-4 --model.preset paper

``--normaliser-from`` copies a trained policy's observation normaliser, so that the only
difference from that policy is the weights (an identity normaliser would also change the
scale of every input).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from turret.errors import CheckpointError, ConfigError


def save_untrained(
    env_id: str,
    run_dir: Path,
    model_cfg: Any,
    seed: int = 0,
    normaliser_from: str | None = None,
) -> Path:
    """Writes an untrained structured policy for ``env_id`` as ``run_dir/model.*``.

    Raises:
        ConfigError: ``run_dir`` already holds a policy.
        CheckpointError: ``normaliser_from`` is missing or reads other node features.
    """
    from turret.algos.loading import load_policy, resolve_source
    from turret.algos.policy import get_method
    from turret.algos.ppo import env_info_of, make_vec_env
    from turret.persist.checkpoint import policy_meta, save_policy
    from turret.persist.config import RunConfig

    run_dir = Path(run_dir)
    if (run_dir / "model.json").exists():
        raise ConfigError(f"{run_dir} already holds a policy; choose a new --run-dir")
    spec = get_method("turret")
    envs = make_vec_env(RunConfig(env=env_id, num_envs=1, seed=seed), spec)
    try:
        info = env_info_of(envs, env_id)
    finally:
        envs.close()
    torch.manual_seed(seed)
    policy = spec.factory(info, model_cfg)
    if normaliser_from is not None:
        trained, _ = load_policy(resolve_source(normaliser_from))
        trained = getattr(trained, "target", trained)
        src, dst = trained.obs_normalizer.state_dict(), policy.obs_normalizer.state_dict()
        if any(src[k].shape != v.shape for k, v in dst.items()):
            raise CheckpointError(
                f"{normaliser_from}'s normaliser reads other node features than {env_id}'s"
            )
        policy.obs_normalizer.load_state_dict(src)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = policy_meta(spec.name, model_cfg, info, spec.obs_mode)
    meta.update(global_step=0, untrained={"seed": seed, "normaliser_from": normaliser_from})
    return save_policy(run_dir / "model", policy, meta)
