"""PPO (Schulman et al. 2017): the one training loop that every method shares.

Read top to bottom, ``train`` is CleanRL's ``ppo_continuous_action.py`` loop with these
choices (SPEC §5):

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

from turret.algos.evaluate import measure_jumpstart
from turret.algos.flat_adam import FlatAdam
from turret.algos.normalize import RewardScaler
from turret.algos.policy import evaluate_actions, evaluate_rollout, get_method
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
from turret.errors import CheckpointError, ConfigError, TurretError
from turret.persist.checkpoint import (
    atomic_write_json,
    load_checkpoint,
    policy_meta,
    save_checkpoint,
    save_policy,
)
from turret.persist.config import PPOConfig, RunConfig, validate
from turret.persist.run_dir import RunDir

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
    validate(cfg)
    spec = get_method(cfg.method)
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
    p = cfg.ppo
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)

    # Envs and policy first: an unknown env or a bad model fails before the run dir is touched.
    envs = make_vec_env(cfg, spec)
    lock = None
    try:
        info = env_info_of(envs, cfg.env, cfg.env_kwargs_dict)
        device = resolve_device(cfg.device)
        policy = build_policy(spec, info, model_cfg)
        # --init-from before the run directory exists: a bad source creates nothing. When a
        # checkpoint is resumed below, it overrides these weights.
        init_report = (
            initialise_policy(policy, spec, cfg.init_from, cfg.init_parts)
            if cfg.init_from
            else None
        )
        if init_report is None:  # a method that starts from a source by itself (init_target)
            init_report = getattr(policy, "init_report", None)
        if cfg.init_std_scale != 1.0:
            if init_report is None:
                raise ConfigError(
                    f"--init-std-scale {cfg.init_std_scale:g} scales the std of a start from a "
                    "trained policy, and this run starts from none: add --init-from (or a "
                    "transfer's init_target), or leave it at 1"
                )
            init_report = {**init_report, "std_scale": scale_start_std(policy, cfg.init_std_scale)}
        policy.to(device)  # before FlatAdam, which makes the parameters views of one buffer
        if cfg.compile and hasattr(policy, "compile_for_training"):
            log.info("--compile: %d networks compile on first use", policy.compile_for_training())
        full_config, compare = run_config_dict(cfg, spec, model_cfg)
        defaults = saved_config_defaults(model_cfg)
        run = RunDir.prepare(
            cfg.resolved_run_dir, full_config, resume=cfg.resume, compare=compare, defaults=defaults
        )
        lock = run.lock()  # one training per run directory; released in the finally below
        optimizer = FlatAdam(
            policy, lr=p.learning_rate, eps=p.adam_eps, max_grad_norm=p.max_grad_norm
        )
        reward_scaler = RewardScaler(cfg.num_envs, p.gamma, clip=p.reward_clip)
        latest = run.latest_checkpoint() if cfg.resume else None
        if latest is None:
            if init_report is not None:
                atomic_write_json(run.path / "init_from.json", init_report)
            if cfg.jumpstart_episodes:
                if hasattr(policy, "set_training_progress"):
                    policy.set_training_progress(0.0)  # p as in the first rollout
                log.info("jumpstart: %d episodes of the initial policy", cfg.jumpstart_episodes)
                jump = measure_jumpstart(
                    policy, cfg.env, spec.obs_mode, cfg.jumpstart_episodes, cfg.seed,
                    cfg.env_kwargs_dict,
                )  # fmt: skip
                atomic_write_json(run.path / "jumpstart.json", jump)
            envs.reset()
            progress = {"update": 0, "global_step": 0, "elapsed": 0.0}
        else:
            state, _ = load_checkpoint(latest)
            progress = restore_training_state(state, policy, optimizer, reward_scaler, envs)
            try:  # a kill between writing model.safetensors and model.json breaks the pair
                load_checkpoint(run.model_stem)
            except CheckpointError:
                save_policy(
                    run.model_stem,
                    policy,
                    {**policy_meta(spec.name, model_cfg, info, spec.obs_mode), **progress},
                )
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

    T, E = cfg.steps_per_env, cfg.num_envs
    obs_buf = torch.zeros((T, E, *envs.obs_shape), device=device)
    next_obs_buf = torch.zeros_like(obs_buf)
    actions_buf = torch.zeros((T, E, envs.action_dim), device=device)
    rewards_buf = torch.zeros((T, E), device=device)
    terminated_buf = torch.zeros((T, E), dtype=torch.bool, device=device)
    dones_buf = torch.zeros((T, E), dtype=torch.bool, device=device)
    env_obs = torch.from_numpy(envs.obs)  # shares memory with the envs' buffer
    meta = policy_meta(spec.name, model_cfg, info, spec.obs_mode)

    rows: list[dict[str, Any]] = []
    global_step = progress["global_step"]
    session_start, session_step = time.perf_counter(), global_step
    stop = StopRequests()
    # numpy's BLAS (the MLP's minibatch matmuls) gets the same thread budget as torch, so
    # that its idle worker threads do not compete with env stepping or other trainings.
    blas = threadpool_limits(limits=cfg.torch_threads, user_api="blas")
    lr = progress.get("lr", p.learning_rate)  # the adaptive schedule's, carried over
    try:
        stop.install()
        for update in range(progress["update"], cfg.num_updates):
            if p.adaptive_kl is None:
                lr = scheduled_learning_rate(
                    p.learning_rate, update, cfg.num_updates, p.anneal_lr, p.lr_warmup
                )
            optimizer.set_lr(lr)
            if hasattr(policy, "set_training_progress"):
                policy.set_training_progress(update / cfg.num_updates)

            # ---- rollout
            t_rollout = time.perf_counter()
            ep_returns, ep_lengths = [], []
            policy.eval()
            with torch.no_grad():
                for t in range(T):
                    obs_buf[t] = env_obs
                    action = policy.distribution(obs_buf[t]).sample()
                    actions_buf[t] = action
                    step = envs.step(action.cpu().numpy())
                    next_obs_buf[t] = torch.from_numpy(step.next_obs)
                    done_np = step.terminated | step.truncated
                    dones = torch.from_numpy(done_np)
                    rewards = (
                        reward_scaler(step.rewards, done_np) if p.norm_reward else step.rewards
                    )
                    rewards_buf[t] = torch.from_numpy(rewards)
                    terminated_buf[t] = torch.from_numpy(step.terminated)
                    dones_buf[t] = dones
                    ep_returns += step.episode_returns.tolist()
                    ep_lengths += step.episode_lengths.tolist()
            global_step += T * E

            # ---- normaliser, then log-probs, values and advantages of the rollout
            b_obs = obs_buf.reshape(T * E, *envs.obs_shape)
            b_actions = actions_buf.reshape(T * E, -1)
            with torch.no_grad():
                if p.norm_obs:
                    policy.obs_normalizer.update(b_obs)
                # b_aux: per-sample inputs a policy computes once per rollout (a transfer's
                # frozen sources); they travel with their samples through the minibatches.
                ev = evaluate_rollout(
                    policy, obs_buf, actions_buf, next_obs_buf, dones_buf, p.minibatch_size
                )
                b_aux, b_logprobs, b_values = ev.aux, ev.log_probs, ev.values.reshape(-1)
                advantages, returns = compute_gae(
                    rewards_buf, ev.values, ev.next_values, terminated_buf, dones_buf,
                    p.gamma, p.gae_lambda,
                )  # fmt: skip
            b_returns = returns.reshape(-1)

            # ---- optimise: update_epochs passes of shuffled minibatches
            t_optimize = time.perf_counter()
            policy.train()
            batch = (b_obs, b_actions, b_logprobs, advantages.reshape(-1), b_returns, b_values)
            batch += () if b_aux is None else (b_aux,)
            stats, grad_norms = [], []
            for epoch in range(p.update_epochs):
                perm = torch.randperm(T * E).to(device)  # drawn on the CPU on every device
                shuffled = [x[perm] for x in batch]
                epoch_kl = []
                for start in range(0, T * E, p.minibatch_size):
                    mb = [x[start : start + p.minibatch_size] for x in shuffled]
                    optimizer.zero_grad()
                    out = minibatch_gradients(policy, p, *mb)
                    grad_norm = optimizer.step()
                    if not math.isfinite(grad_norm):
                        raise TurretError(
                            f"non-finite loss or gradient at update {update + 1}, epoch {epoch + 1} "
                            f"(policy_loss={out.policy_loss.item()}, value_loss="
                            f"{out.value_loss.item()}, grad_norm={grad_norm}); try a lower "
                            f"--ppo.learning-rate. The last good checkpoint is kept: "
                            f"{run.latest_checkpoint()}"
                        )
                    stats.append(torch.stack(out[1:]))
                    grad_norms.append(grad_norm)
                    epoch_kl.append(out.approx_kl)
                    if p.adaptive_kl is not None:
                        kl = float(out.approx_kl)
                        lr = adapt_learning_rate(
                            lr, kl, p.adaptive_kl, p.learning_rate / 1000, p.learning_rate
                        )
                        optimizer.set_lr(lr)
                if p.target_kl is not None and torch.stack(epoch_kl).mean() > p.target_kl:
                    break
            epochs_done = epoch + 1  # fewer than update_epochs when --ppo.target-kl stopped it

            # ---- log
            pl, vl, ent, kl, clipfrac = torch.stack(stats).mean(0).tolist()
            gn = float(np.mean(grad_norms))
            now = time.perf_counter()
            row = {
                "global_step": global_step,
                "update": update + 1,
                "charts/episodic_return": float(np.mean(ep_returns))
                if ep_returns
                else float("nan"),
                "charts/episodic_length": float(np.mean(ep_lengths))
                if ep_lengths
                else float("nan"),
                "charts/episodes": len(ep_returns),
                "charts/learning_rate": lr,
                "losses/policy_loss": pl,
                "losses/value_loss": vl,
                "losses/entropy": ent,
                "losses/approx_kl": kl,
                "losses/clipfrac": clipfrac,
                "losses/grad_norm": gn,
                "losses/explained_variance": explained_variance(b_values, b_returns),
                "losses/epochs": epochs_done,
                **(policy.training_metrics() if hasattr(policy, "training_metrics") else {}),
                "charts/SPS": (global_step - session_step) / (now - session_start),
                "time": progress["elapsed"] + now - session_start,
                "time/rollout_s": t_optimize - t_rollout,
                "time/optimize_s": now - t_optimize,
            }
            metrics_log.log(row)
            rows.append(row)
            if callback is not None:
                callback(row)

            # ---- checkpoint (policy for eval, then the full training state)
            last = update + 1 == cfg.num_updates
            if (update + 1) % cfg.checkpoint_every == 0 or last or stop.requested:
                done = {"update": update + 1, "global_step": global_step, "elapsed": row["time"]}
                if p.adaptive_kl is not None:
                    done["lr"] = lr
                save_policy(run.model_stem, policy, {**meta, **done})
                stem = run.checkpoint_stem(update + 1)
                state = training_state(policy, optimizer, reward_scaler, envs, done)
                save_checkpoint(
                    stem, state, {"kind": "training", **meta, "config": full_config["run"]}
                )
                run.commit_checkpoint(stem)
            if stop.requested and not last:
                log.warning(
                    "stopped at update %d (step %d); continue with --resume",
                    update + 1,
                    global_step,
                )
                break
    finally:
        blas.restore_original_limits()
        stop.restore()
        metrics_log.close()
        envs.close()
        lock.release()
    stopped_by = stop.signal.name if stop.requested else None
    return TrainResult(run_dir=run, policy=policy, metrics=rows, stopped_by=stopped_by)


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
    it defines ``auxiliary_loss(obs) -> Tensor | None`` (CAT's), unless the policy
    differentiates itself (``ppo_gradients``: the MLP baseline, tested to match autograd;
    numpy, so on the CPU only).
    """
    if hasattr(policy, "ppo_gradients") and obs.device.type == "cpu":
        return policy.ppo_gradients(obs, actions, old_logprob, advantages, returns, old_values, p)
    new_logprob, entropy, new_values = evaluate_actions(policy, obs, actions, aux)
    out = ppo_loss(
        new_logprob, old_logprob, advantages, new_values, returns, entropy,
        clip_coef=p.clip_coef, vf_coef=p.vf_coef, ent_coef=p.ent_coef, norm_adv=p.norm_adv,
        old_values=old_values, clip_vloss=p.clip_vloss,
    )  # fmt: skip
    extra = policy.auxiliary_loss(obs) if hasattr(policy, "auxiliary_loss") else None
    (out.loss if extra is None else out.loss + extra).backward()
    return out
