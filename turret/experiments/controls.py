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
    log_std_from: str | None = None,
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
    envs = make_vec_env(RunConfig(env=env_id, num_envs=1, seed=seed), spec)
    try:
        info = env_info_of(envs, env_id)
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
        if trained.log_std.shape != policy.log_std.shape:
            raise CheckpointError(
                f"{log_std_from} has {trained.log_std.numel()} actions, {env_id} "
                f"{policy.log_std.numel()}; --log-std-from needs a policy of the same robot"
            )
        with torch.no_grad():
            policy.log_std.copy_(trained.log_std)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = policy_meta(spec.name, model_cfg, info, spec.obs_mode)
    meta.update(
        global_step=0,
        untrained={"seed": seed, "normaliser_from": normaliser_from, "log_std_from": log_std_from},
    )
    return save_policy(run_dir / "model", policy, meta)
