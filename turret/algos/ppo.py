"""PPO (Schulman et al. 2017): the one training loop that every method shares.

``train`` reads as CleanRL's ``ppo_continuous_action.py`` loop, each phase a function
beside it: ``setup`` (envs, policy, run directory, a resumed state), then per update
``collect_rollout``, ``rollout_batch`` (advantages), ``optimize`` and ``checkpoint``.
The choices (docs/spec.md §5):

- Rollouts of ``steps_per_update`` steps over ``num_envs`` in-process envs (``VecEnv``),
  actions sampled from ``policy.distribution`` for all envs in one batched call.
- The observation normaliser inside the policy is frozen during a rollout and updated with
  the rollout's observations right after it; log-probabilities and values of the rollout
  are then computed with the updated statistics (``evaluate_rollout``, in minibatch-sized
  chunks), so the PPO ratio is 1 at the first minibatch (to float32 rounding where a
  policy differentiates itself in numpy), and GAE, SGD and the next rollout share one
  normaliser.
- Rewards are scaled by the running std of the discounted return (``RewardScaler``).
- Truncated episodes are bootstrapped from the real final observation, terminated ones
  are not (``compute_gae``).
- Checkpoints at update boundaries hold the whole training state, envs included, so a
  resumed run continues bit for bit. Ctrl-C or SIGTERM stop the run after the update in
  progress, with a checkpoint of that point (``turret.algos.stop``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits
from torch import nn

from turret.algos.evaluate import measure_jumpstart, measure_robots, start_observations
from turret.algos.flat_adam import FlatAdam
from turret.algos.normalize import RewardScaler
from turret.algos.policy import MethodSpec, evaluate_actions, evaluate_rollout, get_method
from turret.algos.ppo_math import (
    PPOLoss,
    adapt_learning_rate,
    compute_gae,
    explained_variance,
    ppo_loss,
    scheduled_learning_rate,
)
from turret.algos.run_setup import (
    build_policy,
    effective_run,
    env_info_of,
    initialise_policy,
    make_vec_env,
    resolve_device,
    restore_training_state,
    run_config_dict,
    saved_config_defaults,
    scale_start_std,
    training_state,
)
from turret.algos.stop import StopRequests
from turret.algos.vec_env import VecEnv
from turret.envs.robot_set import robot_names
from turret.errors import CheckpointError, ConfigError, TurretError
from turret.persist.checkpoint import (
    atomic_write_json,
    load_checkpoint,
    policy_meta,
    save_checkpoint,
    save_policy,
)
from turret.persist.config import PPOConfig, RunConfig, validate
from turret.persist.run_dir import MetricsLogger, RunDir, RunLock

log = logging.getLogger(__name__)

#: Metric columns that depend on wall-clock time (excluded when comparing runs).
TIME_COLUMNS = ("charts/SPS", "time", "time/rollout_s", "time/optimize_s")


@dataclasses.dataclass
class TrainResult:
    """What ``train`` returns."""

    run_dir: RunDir
    policy: nn.Module
    metrics: list[dict[str, Any]]
    """Rows logged by this call (a resumed call returns only its own rows)."""
    stopped_by: str | None = None
    """Name of the signal (SIGINT, SIGTERM) that stopped the run early, or None."""


def train(
    cfg: RunConfig,
    model_cfg: Any = None,
    callback: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Trains ``cfg.method`` on ``cfg.env`` with PPO; writes everything to the run directory.

    Args:
        cfg: The run (``resume=True`` continues the run directory's last checkpoint).
        model_cfg: The method's model config (default: ``spec.config_cls()``).
        callback: Called with each update's metrics row (the CLI's progress bar).

    Raises:
        ConfigError: invalid config, unknown method, run directory conflicts.
        UnknownEnvError: unknown env id.
        CheckpointError: the checkpoint to resume from is missing or corrupt.
        TurretError: non-finite observation, reward or loss (the last checkpoint stays).
    """
    t = setup(*effective_config(cfg, model_cfg))
    cfg, p = t.cfg, t.cfg.ppo
    rows: list[dict[str, Any]] = []
    stop = StopRequests()
    # numpy's BLAS (the MLP's minibatch matmuls) gets the same thread budget as torch, so
    # that its idle worker threads do not compete with env stepping or other trainings.
    blas = threadpool_limits(limits=cfg.torch_threads, user_api="blas")
    try:
        stop.install()
        for update in range(t.progress["update"], cfg.num_updates):
            if p.adaptive_kl is None:
                t.lr = scheduled_learning_rate(
                    p.learning_rate, update, cfg.num_updates, p.anneal_lr, p.lr_warmup
                )
            t.optimizer.set_lr(t.lr)
            if hasattr(t.policy, "set_training_progress"):
                t.policy.set_training_progress(update / cfg.num_updates)

            t_rollout = time.perf_counter()
            episodes = collect_rollout(t)
            batch = rollout_batch(t)
            t_optimize = time.perf_counter()
            losses = optimize(t, batch, update)
            row = metrics_row(t, update, episodes, batch, losses, t_rollout, t_optimize)
            if cfg.eval_every:
                row |= evaluation(t, update)
            t.metrics_log.log(row)
            rows.append(row)
            if callback is not None:
                callback(row)

            last = update + 1 == cfg.num_updates
            if (update + 1) % cfg.checkpoint_every == 0 or last or stop.requested:
                checkpoint(t, update + 1, row["time"])
            if stop.requested and not last:
                log.warning(
                    "stopped at update %d (step %d); continue with --resume",
                    update + 1,
                    t.global_step,
                )
                break
    finally:
        blas.restore_original_limits()
        stop.restore()
        t.close()
    stopped_by = stop.signal.name if stop.requested else None
    return TrainResult(run_dir=t.run, policy=t.policy, metrics=rows, stopped_by=stopped_by)


# --------------------------------------------------------------------------- setup


def effective_config(cfg: RunConfig, model_cfg: Any) -> tuple[RunConfig, MethodSpec, Any]:
    """``(run, method, model config)`` as they train: an alias (``mlp``) becomes its
    method's name, and the model may set PPO settings (``effective_run``); both checked.

    Raises:
        ConfigError: an invalid value or an unknown method.
    """
    validate(cfg)
    spec = get_method(cfg.method)
    cfg = dataclasses.replace(cfg, method=spec.name)  # an alias (mlp) is saved as its method
    model_cfg = spec.config_cls() if model_cfg is None else model_cfg
    given, cfg = cfg, effective_run(cfg, model_cfg)
    for f in dataclasses.fields(PPOConfig):
        if getattr(cfg.ppo, f.name) != getattr(given.ppo, f.name):
            log.info(
                "--ppo.%s %s from the %s config (see its --help)",
                f.name.replace("_", "-"), getattr(cfg.ppo, f.name), cfg.method,
            )  # fmt: skip
    if cfg.init_std_scale != given.init_std_scale:
        log.info(
            "--init-std-scale %g from the %s config: the start is a policy of another robot",
            cfg.init_std_scale, cfg.method,
        )  # fmt: skip
    validate(cfg)  # again: the model may have set PPO settings
    return cfg, spec, model_cfg


@dataclasses.dataclass
class RolloutBuffers:
    """One update's rollout on the training device, each ``[T, E, ...]``."""

    obs: torch.Tensor
    """``[T, E, *obs_shape]`` the raw observations acted on."""
    next_obs: torch.Tensor
    """``[T, E, *obs_shape]`` the observation each step reached (the final one where done)."""
    actions: torch.Tensor
    """``[T, E, A]``."""
    rewards: torch.Tensor
    """``[T, E]`` scaled rewards (raw with ``--ppo.no-norm-reward``)."""
    terminated: torch.Tensor
    """``[T, E]`` bool."""
    dones: torch.Tensor
    """``[T, E]`` bool: terminated or truncated."""

    @classmethod
    def zeros(cls, T: int, E: int, envs: VecEnv, device: torch.device) -> RolloutBuffers:
        obs = torch.zeros((T, E, *envs.obs_shape), device=device)
        return cls(
            obs, torch.zeros_like(obs), torch.zeros((T, E, envs.action_dim), device=device),
            torch.zeros((T, E), device=device),
            torch.zeros((T, E), dtype=torch.bool, device=device),
            torch.zeros((T, E), dtype=torch.bool, device=device),
        )  # fmt: skip


@dataclasses.dataclass
class Training:
    """A training in progress: what ``train``'s phases share."""

    cfg: RunConfig
    spec: MethodSpec
    policy: nn.Module
    envs: VecEnv
    run: RunDir
    lock: RunLock
    optimizer: FlatAdam
    reward_scaler: RewardScaler
    metrics_log: MetricsLogger
    full_config: dict[str, Any]
    meta: dict[str, Any]
    """``model.json``'s metadata (the progress is added at each checkpoint)."""
    progress: dict[str, Any]
    """``update``, ``global_step`` and ``elapsed`` where this call starts."""
    buffers: RolloutBuffers
    env_obs: torch.Tensor
    """The envs' current observations (shares memory with their buffer)."""
    device: torch.device
    global_step: int
    lr: float
    """The learning rate (the adaptive schedule's, carried over by a resumed run)."""
    value_mask: torch.Tensor | None = None
    """``--ppo.value-warmup``: 1 over the value network's own entries of the flat gradient."""
    session_start: float = dataclasses.field(default_factory=time.perf_counter)

    def close(self) -> None:
        self.metrics_log.close()
        self.envs.close()
        self.lock.release()


def setup(cfg: RunConfig, spec: MethodSpec, model_cfg: Any) -> Training:
    """Seeds, envs, policy (its start), run directory and optimiser, or a resumed state.

    Envs and policy come first: an unknown env or a bad model fails before the run
    directory is touched.
    """
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    envs = make_vec_env(cfg, spec)
    lock = None
    try:
        info = env_info_of(envs, cfg.env, cfg.env_kwargs_dict)
        device = resolve_device(cfg.device)
        policy, init_report = initial_policy(cfg, spec, info, model_cfg)
        if cfg.ppo.value_warmup and not hasattr(policy, "value_parameters"):
            raise ConfigError(
                f"--ppo.value-warmup trains a value head alone; method {spec.name!r} has none "
                "of its own (use --method turret or turret-transfer)"
            )
        policy.to(device)  # before FlatAdam, which makes the parameters views of one buffer
        if cfg.compile and hasattr(policy, "compile_for_training"):
            log.info("--compile: %d networks compile on first use", policy.compile_for_training())
        full_config, compare = run_config_dict(cfg, spec, model_cfg)
        defaults = saved_config_defaults(model_cfg)
        run = RunDir.prepare(
            cfg.resolved_run_dir, full_config, resume=cfg.resume, compare=compare, defaults=defaults
        )
        lock = run.lock()  # one training per run directory; released by Training.close
        p = cfg.ppo
        optimizer = FlatAdam(
            policy, lr=p.learning_rate, eps=p.adam_eps, max_grad_norm=p.max_grad_norm
        )
        reward_scaler = RewardScaler(cfg.num_envs, p.gamma, clip=p.reward_clip)
        meta = policy_meta(spec.name, model_cfg, info, spec.obs_mode)
        latest = run.latest_checkpoint() if cfg.resume else None
        if latest is None:
            progress = start(cfg, spec, run, policy, envs, init_report)
        else:
            state, _ = load_checkpoint(latest)
            progress = restore_training_state(state, policy, optimizer, reward_scaler, envs)
            try:  # a kill between writing model.safetensors and model.json breaks the pair
                load_checkpoint(run.model_stem)
            except CheckpointError:
                save_policy(run.model_stem, policy, {**meta, **progress})
            log.info(
                "resumed %s at update %d (step %d)",
                run.path,
                progress["update"],
                progress["global_step"],
            )
        if cfg.resume:
            run.remove_temp_files()
        metrics_log = run.open_metrics(
            progress["update"], progress["global_step"], resuming=cfg.resume
        )
    except BaseException:
        envs.close()
        if lock is not None:
            lock.release()
        raise
    if progress["update"] >= cfg.num_updates:
        log.info("%s is already complete (%d updates)", run.path, progress["update"])
    return Training(
        cfg, spec, policy, envs, run, lock, optimizer, reward_scaler, metrics_log, full_config,
        meta, progress, RolloutBuffers.zeros(cfg.steps_per_env, cfg.num_envs, envs, device),
        torch.from_numpy(envs.obs), device, global_step=progress["global_step"],
        lr=progress.get("lr", p.learning_rate),
        value_mask=optimizer.mask_of(policy.value_parameters()) if p.value_warmup else None,
    )  # fmt: skip


def initial_policy(
    cfg: RunConfig, spec: MethodSpec, info: Any, model_cfg: Any
) -> tuple[nn.Module, dict[str, Any] | None]:
    """The policy as training starts: fresh, or from ``--init-from`` (std scaled), and the
    report of what was copied (``init_from.json``; None for a fresh start).

    ``--init-from`` is read before the run directory exists: a bad source creates nothing.
    When a checkpoint is resumed, it overrides these weights.
    """
    policy = build_policy(spec, info, model_cfg)
    init_report = (
        initialise_policy(policy, spec, cfg.init_from, cfg.init_parts) if cfg.init_from else None
    )
    if init_report is None:  # a method that starts from a source by itself (init_target)
        init_report = getattr(policy, "init_report", None)
    if cfg.init_renormalize and robot_names(cfg.env):
        raise ConfigError(
            "--init-renormalize is for a start on one robot; a policy of several robots "
            "updates its one normaliser from all of them as it trains"
        )
    if cfg.init_renormalize and init_report is None:
        raise ConfigError(
            "--init-renormalize re-estimates the normaliser of a start from a trained policy, "
            "and this run starts from none: add --init-from (or a transfer's init_target)"
        )
    if cfg.init_std_scale != 1.0:
        if init_report is None:
            raise ConfigError(
                f"--init-std-scale {cfg.init_std_scale:g} scales the std of a start from a "
                "trained policy, and this run starts from none: add --init-from (or a "
                "transfer's init_target), or leave it at 1"
            )
        init_report = {**init_report, "std_scale": scale_start_std(policy, cfg.init_std_scale)}
    return policy, init_report


def start(
    cfg: RunConfig,
    spec: MethodSpec,
    run: RunDir,
    policy: nn.Module,
    envs: VecEnv,
    init_report: dict[str, Any] | None,
) -> dict[str, Any]:
    """A fresh run's start: ``--init-renormalize``, ``init_from.json``, the jumpstart
    episodes, the envs' reset."""
    if cfg.init_renormalize:
        init_report = {**init_report, "renormalized": renormalize(policy, cfg, spec)}
    if init_report is not None:
        atomic_write_json(run.path / "init_from.json", init_report)
    if cfg.jumpstart_episodes:
        if hasattr(policy, "set_training_progress"):
            policy.set_training_progress(0.0)  # p as in the first rollout
        log.info("jumpstart: %d episodes of the initial policy", cfg.jumpstart_episodes)
        if envs.robots is not None:
            jump = measure_robots(
                policy, envs.robots, cfg.jumpstart_episodes, cfg.seed, cfg.env_kwargs_dict
            )
        else:
            jump = measure_jumpstart(
                policy, cfg.env, spec.obs_mode, cfg.jumpstart_episodes, cfg.seed,
                cfg.env_kwargs_dict,
            )  # fmt: skip
        atomic_write_json(run.path / "jumpstart.json", jump)
    envs.reset()
    return {"update": 0, "global_step": 0, "elapsed": 0.0}


#: Offset of ``--init-renormalize``'s env and RNG seeds from the run's seed.
RENORMALIZE_SEED_OFFSET = 3_000_017


def renormalize(policy: nn.Module, cfg: RunConfig, spec: MethodSpec) -> dict[str, Any]:
    """``--init-renormalize``: the normaliser's statistics re-estimated from the start's own
    states on this robot; returns what ``init_from.json`` records of it."""
    norm = policy.obs_normalizer
    before = norm.mean.clone()
    obs = start_observations(
        policy, cfg.env, spec.obs_mode, cfg.init_renormalize, cfg.num_envs,
        cfg.seed + RENORMALIZE_SEED_OFFSET, cfg.env_kwargs_dict,
    )  # fmt: skip
    norm.reset()
    norm.update(obs)
    shift = (norm.mean - before).abs() / norm.var.sqrt()
    return {"steps": len(obs), "mean_shift_in_new_stds": float(shift.mean())}


# --------------------------------------------------------------------------- one update


def collect_rollout(t: Training) -> tuple[list[float], list[int], list[int]]:
    """``T`` steps of every env with sampled actions, into ``t.buffers``.

    Returns:
        The returns, lengths and env indices of the episodes that ended during the rollout.
    """
    b, p = t.buffers, t.cfg.ppo
    T, E = b.dones.shape
    ep_returns, ep_lengths, ep_envs = [], [], []
    t.policy.eval()
    with torch.no_grad():
        for i in range(T):
            b.obs[i] = t.env_obs
            action = t.policy.distribution(b.obs[i]).sample()
            b.actions[i] = action
            step = t.envs.step(action.cpu().numpy())
            b.next_obs[i] = torch.from_numpy(step.next_obs)
            done_np = step.terminated | step.truncated
            dones = torch.from_numpy(done_np)
            rewards = t.reward_scaler(step.rewards, done_np) if p.norm_reward else step.rewards
            b.rewards[i] = torch.from_numpy(rewards)
            b.terminated[i] = torch.from_numpy(step.terminated)
            b.dones[i] = dones
            ep_returns += step.episode_returns.tolist()
            ep_lengths += step.episode_lengths.tolist()
            ep_envs += step.episode_envs.tolist()
    t.global_step += T * E
    return ep_returns, ep_lengths, ep_envs


def rollout_batch(t: Training) -> tuple[torch.Tensor, ...]:
    """The rollout as PPO's samples, after the normaliser's update with its observations.

    Returns:
        ``(obs, actions, log_probs, advantages, returns, values)``, each ``[T*E, ...]``,
        plus ``aux`` where the policy computes per-sample inputs once per rollout (a
        transfer's frozen sources); they travel with their samples through the minibatches.
    """
    b, p = t.buffers, t.cfg.ppo
    T, E = b.dones.shape
    b_obs = b.obs.reshape(T * E, *b.obs.shape[2:])
    b_actions = b.actions.reshape(T * E, -1)
    with torch.no_grad():
        if p.norm_obs:  # a policy of padded batches updates with its real entries only
            getattr(t.policy, "update_obs_normalizer", t.policy.obs_normalizer.update)(b_obs)
        ev = evaluate_rollout(t.policy, b.obs, b.actions, b.next_obs, b.dones, p.minibatch_size)
        advantages, returns = compute_gae(
            b.rewards, ev.values, ev.next_values, b.terminated, b.dones, p.gamma, p.gae_lambda
        )
    batch = (b_obs, b_actions, ev.log_probs, advantages.reshape(-1), returns.reshape(-1))
    return (*batch, ev.values.reshape(-1), *(() if ev.aux is None else (ev.aux,)))


def optimize(t: Training, batch: tuple[torch.Tensor, ...], update: int) -> dict[str, Any]:
    """``update_epochs`` passes of shuffled minibatches (fewer where ``--ppo.target-kl``
    stops them); the KL-adaptive schedule moves ``t.lr`` after every minibatch.

    Returns:
        The mean loss pieces, the mean gradient norm and the epochs run.

    Raises:
        TurretError: a non-finite loss or gradient.
    """
    p = t.cfg.ppo
    n = len(batch[0])
    t.policy.train()
    stats, grad_norms = [], []
    for epoch in range(p.update_epochs):
        perm = torch.randperm(n).to(t.device)  # drawn on the CPU on every device
        shuffled = [x[perm] for x in batch]
        epoch_kl = []
        for begin in range(0, n, p.minibatch_size):
            mb = [x[begin : begin + p.minibatch_size] for x in shuffled]
            t.optimizer.zero_grad()
            out = minibatch_gradients(t.policy, p, *mb)
            if t.value_mask is not None and update < p.value_warmup:
                t.optimizer.grad.mul_(t.value_mask)  # the value head alone learns
            grad_norm = t.optimizer.step()
            if not math.isfinite(grad_norm):
                raise TurretError(
                    f"non-finite loss or gradient at update {update + 1}, epoch {epoch + 1} "
                    f"(policy_loss={out.policy_loss.item()}, value_loss="
                    f"{out.value_loss.item()}, grad_norm={grad_norm}); try a lower "
                    f"--ppo.learning-rate. The last good checkpoint is kept: "
                    f"{t.run.latest_checkpoint()}"
                )
            stats.append(torch.stack(out[1:]))
            grad_norms.append(grad_norm)
            epoch_kl.append(out.approx_kl)
            if p.adaptive_kl is not None:
                kl = float(out.approx_kl)
                t.lr = adapt_learning_rate(
                    t.lr, kl, p.adaptive_kl, p.learning_rate / 1000, p.learning_rate
                )
                t.optimizer.set_lr(t.lr)
        if p.target_kl is not None and torch.stack(epoch_kl).mean() > p.target_kl:
            break
    pl, vl, ent, kl, clipfrac = torch.stack(stats).mean(0).tolist()
    return {
        "losses/policy_loss": pl,
        "losses/value_loss": vl,
        "losses/entropy": ent,
        "losses/approx_kl": kl,
        "losses/clipfrac": clipfrac,
        "losses/grad_norm": float(np.mean(grad_norms)),
        "losses/epochs": epoch + 1,
    }


def metrics_row(
    t: Training,
    update: int,
    episodes: tuple[list[float], list[int], list[int]],
    batch: tuple[torch.Tensor, ...],
    losses: dict[str, Any],
    t_rollout: float,
    t_optimize: float,
) -> dict[str, Any]:
    """The update's row of ``metrics.csv`` (and TensorBoard)."""
    ep_returns, ep_lengths, ep_envs = episodes
    values, returns = batch[5], batch[4]
    now = time.perf_counter()
    session_step = t.progress["global_step"]
    epochs = losses.pop("losses/epochs")
    robots = robot_returns(t.envs, ep_returns, ep_envs)
    ret = float(np.mean(ep_returns)) if ep_returns else math.nan
    if robots:  # a robot set's return is its robots' mean: short episodes do not outweigh
        names = t.envs.robots.names
        means = [robots[f"robots/{n}/episodic_return"] for n in names]
        ended = [m for m in means if not math.isnan(m)]
        ret = float(np.mean(ended)) if ended else math.nan
    return {
        "global_step": t.global_step,
        "update": update + 1,
        "charts/episodic_return": ret,
        "charts/episodic_length": float(np.mean(ep_lengths)) if ep_lengths else float("nan"),
        "charts/episodes": len(ep_returns),
        **robots,
        "charts/learning_rate": t.lr,
        **losses,
        "losses/explained_variance": explained_variance(values, returns),
        "losses/epochs": epochs,
        **(t.policy.training_metrics() if hasattr(t.policy, "training_metrics") else {}),
        "charts/SPS": (t.global_step - session_step) / (now - t.session_start),
        "time": t.progress["elapsed"] + now - t.session_start,
        "time/rollout_s": t_optimize - t_rollout,
        "time/optimize_s": now - t_optimize,
    }


def robot_returns(envs: VecEnv, ep_returns: list[float], ep_envs: list[int]) -> dict[str, float]:
    """Per robot of a multi-robot batch: ``robots/NAME/episodic_return`` (NaN where none
    ended) and ``robots/NAME/episodes``; nothing for one robot."""
    if envs.robots is None:
        return {}
    robot_of = envs.env_robots[np.asarray(ep_envs, dtype=np.int64)]
    returns = np.asarray(ep_returns, dtype=np.float64)
    row: dict[str, float] = {}
    for k, name in enumerate(envs.robots.names):
        mine = returns[robot_of == k]
        row[f"robots/{name}/episodic_return"] = float(mine.mean()) if mine.size else math.nan
        row[f"robots/{name}/episodes"] = int(mine.size)
    return row


#: Stride of the periodic evaluations' env and RNG seeds, from the jumpstart's.
EVAL_SEED_STRIDE = 7919


def evaluation(t: Training, update: int) -> dict[str, float]:
    """``--eval-every``: the policy's mean return over ``eval_episodes`` whole episodes after
    this update (NaN in the updates between), measured as the jumpstart is (sampled actions,
    fresh envs, a forked RNG: training goes on exactly as without it)."""
    cfg, robots = t.cfg, t.envs.robots
    names = () if robots is None else robots.names
    if (update + 1) % cfg.eval_every and update + 1 < cfg.num_updates:
        return {
            "eval/return": math.nan, "eval/return_std": math.nan, "eval/length": math.nan,
            **{f"robots/{name}/eval_return": math.nan for name in names},
        }  # fmt: skip
    seed = cfg.seed + EVAL_SEED_STRIDE * (update + 1)
    if robots is not None:  # each robot's mean; the row's return is their mean
        result = measure_robots(t.policy, robots, cfg.eval_episodes, seed, cfg.env_kwargs_dict)
        per = result["robots"]
        return {
            "eval/return": result["mean"],
            "eval/return_std": result["std"],
            "eval/length": float(np.mean([r["terms"]["length"] for r in per.values()])),
            **{f"robots/{name}/eval_return": per[name]["mean"] for name in names},
        }
    result = measure_jumpstart(
        t.policy, cfg.env, t.spec.obs_mode, cfg.eval_episodes, seed, cfg.env_kwargs_dict
    )
    if hasattr(t.policy, "training_metrics"):
        t.policy.training_metrics()  # drop what the evaluation added to the rollout statistics
    return {
        "eval/return": result["mean"],
        "eval/return_std": result["std"],
        "eval/length": result["terms"]["length"],
    }


def checkpoint(t: Training, updates: int, elapsed: float) -> None:
    """The policy for eval (``model.*``), then the full training state (``checkpoints/``)."""
    done = {"update": updates, "global_step": t.global_step, "elapsed": elapsed}
    if t.cfg.ppo.adaptive_kl is not None:
        done["lr"] = t.lr
    save_policy(t.run.model_stem, t.policy, {**t.meta, **done})
    stem = t.run.checkpoint_stem(updates)
    state = training_state(t.policy, t.optimizer, t.reward_scaler, t.envs, done)
    save_checkpoint(stem, state, {"kind": "training", **t.meta, "config": t.full_config["run"]})
    t.run.commit_checkpoint(stem)


def minibatch_gradients(
    policy: nn.Module,
    p: PPOConfig,
    obs: torch.Tensor,
    actions: torch.Tensor,
    old_logprob: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor,
    aux: torch.Tensor | None = None,
) -> PPOLoss:
    """The PPO loss pieces of one minibatch, with the loss's gradients added to ``.grad``.

    Autograd through ``evaluate_actions`` and ``ppo_loss``, plus the policy's own losses where
    it defines ``auxiliary_loss(obs, aux) -> Tensor | None`` (CAT's, a transfer's distillation),
    unless the policy differentiates itself (``ppo_gradients``: the MLP baseline, tested to
    match autograd; numpy, so on the CPU only).
    """
    if hasattr(policy, "ppo_gradients") and obs.device.type == "cpu":
        return policy.ppo_gradients(obs, actions, old_logprob, advantages, returns, old_values, p)
    new_logprob, entropy, new_values = evaluate_actions(policy, obs, actions, aux)
    out = ppo_loss(
        new_logprob, old_logprob, advantages, new_values, returns, entropy,
        clip_coef=p.clip_coef, vf_coef=p.vf_coef, ent_coef=p.ent_coef, norm_adv=p.norm_adv,
        old_values=old_values, clip_vloss=p.clip_vloss,
    )  # fmt: skip
    extra = policy.auxiliary_loss(obs, aux) if hasattr(policy, "auxiliary_loss") else None
    (out.loss if extra is None else out.loss + extra).backward()
    return out
