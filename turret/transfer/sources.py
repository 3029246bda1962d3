"""Checking source policies (``turret.transfer.start.load_source`` loads them), and the
``turret-transfer`` method's factory."""

from __future__ import annotations

import logging

from turret.algos.loading import source_record
from turret.algos.policy import EnvInfo, MethodSpec, register_method
from turret.envs.features import feature_set_mismatch
from turret.errors import CheckpointError, ConfigError
from turret.nn.structured import TurretPolicy, make_turret_policy
from turret.transfer.config import TransferConfig
from turret.transfer.policy import TransferPolicy
from turret.transfer.start import load_source, source_returns, start_index

log = logging.getLogger(__name__)


def check_compatible(target: TurretPolicy, source: TurretPolicy, name: str) -> None:
    """docs/spec.md §4: lateral mixing needs equal hidden widths and a shared embedding width."""
    mismatch = feature_set_mismatch(source.morphology, target.morphology)
    if mismatch is not None:
        raise CheckpointError(f"source {name!r} cannot be mixed into the target: {mismatch}.")
    t, s = target.cfg, source.cfg
    problems = []
    if tuple(s.out_hidden) != tuple(t.out_hidden):
        problems.append(
            f"F_out / value-head hidden widths {tuple(s.out_hidden)} != target's {tuple(t.out_hidden)}"
        )
    if s.action_decoder != t.action_decoder:
        problems.append(
            f"action decoder {s.action_decoder!r} != target's {t.action_decoder!r} (the lateral "
            "connections of a per-joint head are per joint)"
        )
    if s.s_emb_dim != t.s_emb_dim:
        problems.append(f"s_emb width {s.s_emb_dim} != target's {t.s_emb_dim}")
    if source.morphology.feature_dim != target.morphology.feature_dim:
        problems.append("node feature width differs")
    if problems:
        raise CheckpointError(
            f"source {name!r} cannot be mixed into the target: {'; '.join(problems)}. Train the "
            "target with the same --model.out-hidden / --model.s-emb-dim / --model.action-decoder "
            "as the sources (in Python: TransferConfig.target; the default lean network has the "
            "per_joint_local decoder, as the zoo's recommended entries; its ROBOT-paper1m "
            "entries have the global one), or pick sources with matching sizes."
        )


def make_transfer_policy(env_info: EnvInfo, cfg: TransferConfig) -> TransferPolicy:
    """Factory of ``turret-transfer``: the target network plus its loaded, checked sources,
    started as ``cfg.start_rule``'s source with ``init_target``."""
    target = make_turret_policy(env_info, cfg.target)
    sources, names = [], []
    for src in cfg.sources:
        policy, meta = load_source(src)
        check_compatible(target, policy, src)
        global_head = (
            not target.actor.per_joint and policy.log_std.numel() != target.log_std.numel()
        )
        for flag, on in (("--mix-output", cfg.mix_output), ("--kickstart", cfg.kickstart)):
            if on and global_head:
                raise ConfigError(
                    f"{flag} with the global decoder needs sources with the target's "
                    f"{target.log_std.numel()} actions; {src!r} has {policy.log_std.numel()}. "
                    "Use --model.action-decoder per_joint (target and sources) to mix per joint."
                )
        sources.append(policy)
        names.append(meta["env"]["env_id"])
    policy = TransferPolicy(target, sources, names, cfg, env_info.env_id, env_info.env_kwargs)
    returns, scores = None, {}
    if cfg.kickstart or (cfg.init_target and cfg.start_rule == "evaluation"):
        returns = source_returns(
            cfg.sources, env_info.env_id, env_info.env_kwargs, cfg.rank_episodes
        )
        scores = {"source_returns": dict(zip(cfg.sources, returns, strict=True))}
        log.info("the sources' returns on %s: %s", env_info.env_id, scores["source_returns"])
    if cfg.kickstart:
        policy.set_source_returns(list(returns))
    if cfg.init_target:
        i = start_index(
            cfg.sources, cfg.start_rule, env_info.env_id, env_info.env_kwargs,
            cfg.rank_episodes, target.log_std.numel(),
        )  # fmt: skip
        resolved = source_record(cfg.sources[i])
        policy.init_report = {
            "source": cfg.sources[i],
            "source_entry": resolved["entry"],
            "source_tensors_sha256": resolved["tensors_sha256"],
            **({"start_rule": cfg.start_rule} if cfg.start_rule != "nearest" else {}),
            **scores,
            **target.initialise_from(sources[i]),
        }
        log.info(
            "the target starts as %s (%d actions, the target %d): %d tensors copied, %d fresh",
            cfg.sources[i], sources[i].log_std.numel(), target.log_std.numel(),
            len(policy.init_report["copied"]), len(policy.init_report["fresh"]),
        )  # fmt: skip
    return policy


register_method(
    MethodSpec(
        name="turret-transfer",
        obs_mode="graph",
        config_cls=TransferConfig,
        factory=make_transfer_policy,
        description="TURRET adaptive multi-source transfer from frozen structured sources",
    )
)
