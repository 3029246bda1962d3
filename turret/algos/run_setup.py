"""What a training run is built from, before and around ``turret.algos.ppo.train``'s loop:
its envs, its policy (``--init-from`` included), its device, its ``config.json``, and the
checkpointed training state that lets a resumed run continue bit for bit."""

from __future__ import annotations

import functools
import json
import logging
import math
from typing import Any

import numpy as np
import torch
from torch import nn

from turret.algos.flat_adam import FlatAdam
from turret.algos.normalize import RewardScaler
from turret.algos.policy import EnvInfo, MethodSpec, Policy
from turret.algos.vec_env import VecEnv, make_env
from turret.envs.robot_set import RobotSet, make_robot_env, robot_names
from turret.errors import CheckpointError, ConfigError
from turret.persist.config import RunConfig, to_dict
from turret.persist.provenance import code_version

log = logging.getLogger(__name__)


def initialise_policy(
    policy: nn.Module, spec: MethodSpec, source: str, parts: str = "all"
) -> dict[str, Any]:
    """``--init-from``: the policy starts from ``source``'s weights where they fit (with
    ``parts="G"``, ``--init-parts G``: only its representation models and normaliser; with
    ``parts="std"``: only its log-std).

    Returns:
        What ``RUN/init_from.json`` holds: the copy report and the source's provenance.

    Raises:
        ConfigError: the method cannot be initialised from another policy.
        CheckpointError: the source is missing, not a structured policy, or nothing fits.
    """
    from turret.algos.loading import load_policy, resolve_source, source_record

    if not hasattr(policy, "initialise_from"):
        raise ConfigError(
            f"--init-from: method {spec.name!r} cannot start from another policy's weights; "
            "use --method turret (the baselines add their own)."
        )
    if parts != "all" and spec.name != "turret":
        raise ConfigError(
            f"--init-parts {parts}: only the structured network (--method turret) starts from "
            f"parts of a source; method {spec.name!r} takes --init-parts all"
        )
    source_policy, meta = load_policy(resolve_source(source))
    report = (
        policy.initialise_from(source_policy, parts=parts)
        if parts != "all"
        else policy.initialise_from(source_policy)
    )
    log.info(
        "initialised from %s: %d tensors copied, %d fresh", source, len(report["copied"]),
        len(report["fresh"]),
    )  # fmt: skip
    resolved = source_record(source)
    return {
        "source": source,
        "source_entry": resolved["entry"],
        "source_tensors_sha256": resolved["tensors_sha256"],
        "source_env": meta.get("env", {}).get("env_id"),
        "source_method": meta.get("method"),
        "source_global_step": meta.get("global_step"),
        "source_code_version": meta.get("code_version"),
        **report,
    }


def scale_start_std(policy: nn.Module, scale: float) -> str:
    """``--init-std-scale``: multiplies the std a start copied by ``scale`` (in place: adds
    ``log(scale)`` to the log-std; a transfer's is its target network's). Returns the
    record for ``RUN/init_from.json``.

    Raises:
        ConfigError: the policy has no log-std to scale.
    """
    owner = policy if hasattr(policy, "log_std") else getattr(policy, "target", None)
    log_std = getattr(owner, "log_std", None)
    if not isinstance(log_std, torch.Tensor):
        raise ConfigError(
            f"--init-std-scale: a {type(policy).__name__} has no state-independent log-std "
            "to scale; leave it at 1"
        )
    with torch.no_grad():
        log_std.add_(math.log(scale))
    return f"x{scale:g}: mean std {float(log_std.detach().exp().mean()):.3f}"


def training_state(
    policy: nn.Module,
    optimizer: FlatAdam,
    reward_scaler: RewardScaler,
    envs: VecEnv,
    progress: dict[str, Any],
) -> dict[str, Any]:
    """Everything a resumed run needs to continue exactly (see ``restore_training_state``)."""
    return {
        "policy": policy.state_dict(),
        "optimizer": optimizer.state_dict(),
        "reward_scaler": reward_scaler.state_dict(),
        "envs": envs.state_dict(),
        "rng": {
            "torch": torch.get_rng_state(),
            "numpy": list(np.random.get_state()),
            # the action noise of a policy on a GPU comes from that device's generator
            **({"cuda": torch.cuda.get_rng_state()} if _on_cuda(policy) else {}),
        },
        "progress": progress,
    }


def restore_training_state(
    state: dict[str, Any],
    policy: nn.Module,
    optimizer: FlatAdam,
    reward_scaler: RewardScaler,
    envs: VecEnv,
) -> dict[str, Any]:
    """Loads ``training_state``'s output in place; returns its ``progress``."""
    policy.load_state_dict(state["policy"])
    optimizer.load_state_dict(state["optimizer"])
    reward_scaler.load_state_dict(state["reward_scaler"])
    envs.load_state_dict(state["envs"])
    torch.set_rng_state(state["rng"]["torch"])
    np.random.set_state(tuple(state["rng"]["numpy"]))
    if "cuda" in state["rng"] and _on_cuda(policy):
        torch.cuda.set_rng_state(state["rng"]["cuda"])
    return state["progress"]


def _on_cuda(policy: nn.Module) -> bool:
    return next(policy.parameters()).device.type == "cuda"


def resolve_device(name: str) -> torch.device:
    """``--device``: ``cpu``, ``cuda``, or ``auto`` (cuda where torch sees a GPU).

    Raises:
        ConfigError: ``cuda`` asked for where torch sees no GPU.
    """
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            f"--device cuda: torch {torch.__version__} sees no CUDA GPU here (a CPU build, or "
            "no driver); use --device cpu, or auto to take a GPU only where there is one"
        )
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"--device must be cpu, cuda or auto, got {name!r}")
    return torch.device(name)


def make_vec_env(cfg: RunConfig, spec: MethodSpec) -> VecEnv:
    """The run's envs: ``num_envs`` copies of ``cfg.env`` in ``spec.obs_mode``; for a robot
    set (``turret.envs.robot_set``) an equal share of each robot's, padded to the set.

    Raises:
        ConfigError: a robot set for a method other than ``turret``, or envs that do not
            split equally between its robots.
    """
    names = robot_names(cfg.env)
    if names is None:
        fn = functools.partial(make_env, cfg.env, spec.obs_mode, cfg.env_kwargs_dict)
        return VecEnv([fn] * cfg.num_envs, seed=cfg.seed, threads=cfg.env_threads)
    robots = RobotSet.build(names, cfg.env_kwargs_dict)  # an unknown robot is named first
    if spec.name != "turret":
        raise ConfigError(
            f"--env {cfg.env} names several robots; one policy trains on several robots "
            f"with --method turret only (got {spec.name!r})"
        )
    env_robots = robots.env_robots(cfg.num_envs)
    fns = [
        functools.partial(make_robot_env, robots, int(k), cfg.env_kwargs_dict) for k in env_robots
    ]
    envs = VecEnv(fns, seed=cfg.seed, threads=cfg.env_threads)
    envs.robots, envs.env_robots = robots, env_robots
    return envs


def env_info_of(envs: VecEnv, env_id: str, env_kwargs: dict[str, Any] | None = None) -> EnvInfo:
    morphology = getattr(envs.envs[0].unwrapped, "morphology", None)
    return EnvInfo(
        env_id, envs.obs_shape, envs.action_dim, morphology, dict(env_kwargs or {}), envs.robots
    )


def build_policy(spec: MethodSpec, info: EnvInfo, model_cfg: Any) -> nn.Module:
    """``spec.factory(info, model_cfg)``, checked against the ``Policy`` protocol."""
    if spec.obs_mode == "graph" and info.morphology is None:
        raise ConfigError(f"method {spec.name!r} needs a robot graph; {info.env_id!r} has none")
    policy = spec.factory(info, model_cfg)
    if not isinstance(policy, Policy):
        raise TypeError(f"method {spec.name!r}: factory returned {type(policy).__name__}")
    return policy


def effective_run(cfg: RunConfig, model_cfg: Any) -> RunConfig:
    """The run as it trains: a model config with an ``effective_run(run)`` method sets some
    of it (``TransferConfig``: the adaptive rate for a start on its own robot, the start's
    std scale for one on another robot), so ``config.json`` records the settings that
    trained. Idempotent.

    Raises:
        ConfigError: the model's PPO settings conflict with the run's.
    """
    by_model = getattr(model_cfg, "effective_run", None)
    return cfg if by_model is None else by_model(cfg)


def run_config_dict(cfg: RunConfig, spec: MethodSpec, model_cfg: Any) -> tuple[dict, dict]:
    """``(config.json content, the part of it that must match on resume)``.

    ``config.json`` records what each source resolved to (``resolved_sources``). On
    resume, the part to match names each source as the saved run does where both names
    mean the same policy (``align_sources``).

    Raises:
        ConfigError / CheckpointError: on resume, a source now means another policy.
    """
    full, compare = _config_dicts(cfg, spec, model_cfg)
    saved = _saved_config(cfg) if cfg.resume else None
    if saved is not None:
        try:
            compare = align_sources(compare, saved)
        except (ConfigError, CheckpointError) as e:
            raise type(e)(f"--resume {cfg.resolved_run_dir}: {e}") from None
    return full, compare


def _config_dicts(cfg: RunConfig, spec: MethodSpec, model_cfg: Any) -> tuple[dict, dict]:
    run = to_dict(effective_run(cfg, model_cfg))
    model = to_dict(model_cfg)
    compare = {"run": {k: v for k, v in run.items() if k not in RunConfig.EXECUTION_FIELDS}}
    compare["model"] = model
    full = {"run": run, "method": spec.name, "obs_mode": spec.obs_mode, "model": model}
    full["resolved_sources"] = source_records(cfg, model_cfg)
    return {**full, "code_version": code_version()}, compare


def source_records(cfg: RunConfig, model_cfg: Any) -> dict[str, dict[str, Any]]:
    """``{source name: turret.algos.loading.source_record(name)}`` of the run's
    ``--init-from`` and its method's sources: the zoo entry or directory each resolves to
    now, with its checksum."""
    from turret.algos.loading import source_record

    names = [cfg.init_from, *(getattr(model_cfg, "sources", None) or ())]
    return {name: source_record(name) for name in dict.fromkeys(filter(None, names))}


def align_sources(compare: dict[str, Any], saved: dict[str, Any]) -> dict[str, Any]:
    """``compare`` (``run_config_dict``'s) with each source (``run.init_from``,
    ``model.sources``) renamed to the saved run's name for it where both mean the same
    policy: ``Hopper-paper1m`` continues a run saved as ``Hopper`` before that name moved on
    (``turret.algos.loading.recorded_source``). Names that differ otherwise stay, for the
    comparison to report.

    Raises:
        ConfigError: a zoo name of the saved run now means another policy than it did.
        CheckpointError: no zoo entry holds the weights the saved run recorded.
    """
    records = saved.get("resolved_sources")  # None: saved before runs recorded them
    old = saved.get("compare") or {}
    out = {**compare, "run": dict(compare["run"]), "model": dict(compare["model"])}
    mine, theirs = out["run"].get("init_from"), old.get("run", {}).get("init_from")
    if mine and theirs:
        out["run"]["init_from"] = _aligned(mine, theirs, records)
    mine, theirs = out["model"].get("sources"), old.get("model", {}).get("sources")
    if mine and theirs and len(mine) == len(theirs):
        pairs = zip(mine, theirs, strict=True)
        out["model"]["sources"] = [_aligned(a, b, records) for a, b in pairs]
    return out


def _aligned(name: str, saved_name: str, records: dict[str, Any] | None) -> str:
    """``saved_name`` if it meant the policy ``name`` means now, else ``name``."""
    from turret.algos.loading import recorded_source, source_record, zoo_names

    record = None if records is None else records.get(saved_name)
    if name == saved_name and (
        not _is_zoo_name(name) or (record is None and name not in zoo_names())
    ):
        return name  # a run directory, or an entry named before records: as it always was
    try:
        now = source_record(name)
        meant = recorded_source(saved_name, record)
    except CheckpointError:
        if name == saved_name:
            raise
        return name
    if now["tensors_sha256"] == meant["tensors_sha256"] and now["zoo"] == meant["zoo"]:
        return saved_name
    if name == saved_name:
        raise ConfigError(
            f"source {name!r}: this run started from zoo entry {meant['entry']!r}, and the name "
            f"now means {now['entry']!r} (docs/zoo.md); pass {meant['entry']!r} for it to "
            "continue from the policy it started from"
        )
    return name


def _is_zoo_name(name: str) -> bool:
    from pathlib import Path

    from turret.algos.loading import ZOO_DIR, zoo_names

    return not Path(name).is_dir() and (name in zoo_names() or (ZOO_DIR / name).is_dir())


def _saved_config(cfg: RunConfig) -> dict[str, Any] | None:
    """The run directory's ``config.json``, or None (none, or not JSON: the comparison
    that follows names the problem)."""
    path = cfg.resolved_run_dir / "config.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def saved_config_defaults(model_cfg: Any) -> dict:
    """What a key missing from a saved ``config.json``'s ``compare`` stands for (a config
    saved before the field existed), as ``RunDir.prepare`` and ``check_same_run`` read it."""
    from turret.persist.config import field_defaults

    return {"run": field_defaults(RunConfig), "model": field_defaults(type(model_cfg))}


def check_same_run(cfg: RunConfig, model_cfg: Any, what: str, advice: str) -> None:
    """Raises ``ConfigError`` (``what``, the differing keys, ``advice``) unless the run
    directory's ``config.json`` holds the run ``cfg`` / ``model_cfg`` would train, as
    ``--resume`` checks it, without building envs or networks.

    Raises:
        CheckpointError: the saved ``config.json`` is not valid JSON, or no zoo entry holds
            the weights it recorded for a source.
    """
    from turret.algos.policy import get_method
    from turret.persist.run_dir import check_same_config

    _, compare = _config_dicts(cfg, get_method(cfg.method), model_cfg)
    saved = _saved_config(cfg)
    if saved is not None:
        try:
            compare = align_sources(compare, saved)
        except (ConfigError, CheckpointError) as e:
            raise type(e)(f"{what}:\n  {e}\n{advice}") from None
    config_path = cfg.resolved_run_dir / "config.json"
    check_same_config(config_path, compare, saved_config_defaults(model_cfg), what, advice)
