"""The PPO loop: determinism, exact resume, env batching, error paths, and a learning test."""

from __future__ import annotations

import csv
import dataclasses
import functools
import logging

import gymnasium as gym
import numpy as np
import pytest
import torch

from turret.algos.evaluate import evaluate
from turret.algos.flat_adam import FlatAdam
from turret.algos.loading import load_policy
from turret.algos.mlp_policy import MLPConfig, MLPPolicy
from turret.algos.policy import MethodSpec, evaluate_actions, evaluate_rollout, register_method
from turret.algos.ppo import TIME_COLUMNS, minibatch_gradients, train
from turret.algos.vec_env import VecEnv, make_env
from turret.errors import TurretError
from turret.persist.checkpoint import load_checkpoint
from turret.persist.config import PPOConfig, RunConfig
from turret.persist.run_dir import RunDir

REQUIRED_COLUMNS = [
    "global_step", "update", "charts/episodic_return", "charts/episodic_length",
    "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
    "losses/clipfrac", "charts/learning_rate", "charts/SPS", "time",
]  # fmt: skip


def tiny(run_dir, **kw) -> RunConfig:
    """Four updates of 256 steps over 4 Hopper envs."""
    args = dict(env="Hopper", total_timesteps=4 * 256, num_envs=4, seed=3, checkpoint_every=2)
    args.update(kw)
    return RunConfig(
        run_dir=run_dir, ppo=PPOConfig(steps_per_update=256, num_minibatches=4), **args
    )


def metric_rows(run_dir) -> list[dict[str, str]]:
    with open(f"{run_dir}/metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


def test_same_seed_gives_identical_metrics(tmp_path):
    train(tiny(tmp_path / "a"))
    train(tiny(tmp_path / "b"))
    train(tiny(tmp_path / "c", seed=4))
    a, b, c = (metric_rows(tmp_path / n) for n in "abc")
    assert len(a) == 4 and a == b
    assert a != c
    with open(tmp_path / "a" / "metrics.csv") as f:
        header = next(csv.reader(f))
    assert set(REQUIRED_COLUMNS) <= set(header)


def test_target_kl_stops_an_updates_epochs_early(tmp_path):
    # An epoch's mean approx KL is positive once the policy has moved, so a target of 1e-12
    # ends every update after its first epoch; without a target all update_epochs run.
    full = tiny(tmp_path / "full", total_timesteps=2 * 256)
    early = dataclasses.replace(
        full, run_dir=tmp_path / "early", ppo=dataclasses.replace(full.ppo, target_kl=1e-12)
    )
    full_rows, early_rows = train(full).metrics, train(early).metrics
    assert [r["losses/epochs"] for r in full_rows] == [10, 10]
    assert [r["losses/epochs"] for r in early_rows] == [1, 1]
    # The same rollout, one epoch instead of ten: the update moves the policy less.
    assert early_rows[0]["charts/episodic_return"] == full_rows[0]["charts/episodic_return"]
    assert 0 < early_rows[0]["losses/approx_kl"] < full_rows[0]["losses/approx_kl"]


def test_metrics_missing_from_an_older_csv_header_warn_once(tmp_path, caplog):
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    logger = run.open_metrics(0, 0, resuming=False, tensorboard=False)
    logger.log({"global_step": 1, "update": 1, "a": 1.0})
    logger.close()
    logger = run.open_metrics(1, 1, resuming=True, tensorboard=False)  # a newer version resumes
    with caplog.at_level(logging.WARNING):
        for update in (2, 3, 4):
            logger.log({"global_step": update, "update": update, "a": 2.0, "new": 3.0})
    logger.close()
    assert sum("not in the CSV header" in r.getMessage() for r in caplog.records) == 1
    with open(run.metrics_path) as f:
        rows = list(csv.DictReader(f))
    assert [r["update"] for r in rows] == ["1", "2", "3", "4"] and "new" not in rows[0]


class KilledError(Exception):
    pass


def test_kill_and_resume_equals_uninterrupted(tmp_path):
    train(tiny(tmp_path / "full", total_timesteps=6 * 256))

    def die_at_update_3(row):  # after update 3 is logged; the last checkpoint is update 2
        if row["update"] == 3:
            raise KilledError

    cfg = tiny(tmp_path / "killed", total_timesteps=6 * 256)
    with pytest.raises(KilledError):
        train(cfg, callback=die_at_update_3)
    assert len(metric_rows(tmp_path / "killed")) == 3
    assert RunDir(tmp_path / "killed").latest_checkpoint().name == "update_000002"
    resumed = train(RunConfig(**{**cfg.__dict__, "resume": True}))
    assert [r["update"] for r in resumed.metrics] == [3, 4, 5, 6]
    assert metric_rows(tmp_path / "killed") == metric_rows(tmp_path / "full")
    # Only the newest training checkpoint is kept.
    assert [p.name for p in (tmp_path / "killed" / "checkpoints").glob("update_*.json")] == [
        "update_000006.json"
    ]


def test_normalisers_are_saved(tmp_path):
    result = train(tiny(tmp_path / "run", total_timesteps=2 * 256))
    policy, _ = load_policy(tmp_path / "run")
    assert policy.obs_normalizer.count.item() == pytest.approx(2 * 256, abs=1e-3)
    torch.testing.assert_close(policy.obs_normalizer.mean, result.policy.obs_normalizer.mean)
    state, _ = load_checkpoint(RunDir(tmp_path / "run").latest_checkpoint())
    assert state["reward_scaler"]["count"].item() > 100


@pytest.mark.parametrize("env_id, obs_mode", [("Hopper", "flat"), ("Centipede-4", "graph")])
def test_vec_env_state_round_trip_is_exact(env_id, obs_mode):
    fn = functools.partial(make_env, env_id, obs_mode)
    a = VecEnv([fn] * 3, seed=1)
    a.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, size=(60, 3, a.action_dim))
    for t in range(30):
        a.step(actions[t])
    state = a.state_dict()
    expected = []
    for t in range(30, 60):
        s = a.step(actions[t])  # arrays are the env's buffers: copy before the next step
        expected.append((s.obs.copy(), s.next_obs.copy(), s.rewards.copy(), s.truncated.copy()))
    b = VecEnv([fn] * 3, seed=99, threads=2)  # other seed and threads: the state decides
    b.load_state_dict(state)
    for t, (obs, next_obs, rewards, truncated) in zip(range(30, 60), expected, strict=True):
        s = b.step(actions[t])
        np.testing.assert_array_equal(s.obs, obs)
        np.testing.assert_array_equal(s.next_obs, next_obs)
        np.testing.assert_array_equal(s.rewards, rewards)
        np.testing.assert_array_equal(s.truncated, truncated)


def test_vec_env_truncation_returns_final_obs_and_resets():
    fn = functools.partial(gym.make, "InvertedPendulum-v5", max_episode_steps=5)
    envs = VecEnv([fn] * 2, seed=0, threads=0)
    envs.reset()
    for _ in range(5):
        s = envs.step(np.zeros((2, 1)))
    assert s.truncated.all() and not s.terminated.any()
    assert not np.array_equal(s.obs, s.next_obs)  # next_obs is the final obs, obs a reset
    assert s.episode_lengths.tolist() == [5, 5]
    np.testing.assert_allclose(s.episode_returns, [5.0, 5.0])


def test_adaptive_env_threads_settle_on_the_faster_mode_and_back_off(monkeypatch):
    from turret.algos import vec_env

    fn = functools.partial(gym.make, "InvertedPendulum-v5")
    envs = VecEnv([fn] * 4, seed=0, threads=0)
    if envs._max_threads == 1:
        pytest.skip("one CPU: no threaded mode to choose")
    envs.reset()
    clock = {"now": 0.0, "cost": {1: 1.0, "many": 3.0}}  # seconds per batched step, by mode
    modes = []
    step_slice, pool_map = envs._step_slice, envs._pool.map

    def one_thread(indices):
        if len(indices) == envs.num_envs:  # the whole batch in this thread: mode 1
            clock["now"] += clock["cost"][1]
            modes.append(1)
        step_slice(indices)

    def many_threads(f, slices):
        clock["now"] += clock["cost"]["many"]
        modes.append("many")
        return pool_map(step_slice, slices)

    monkeypatch.setattr(envs, "_step_slice", one_thread)
    monkeypatch.setattr(envs._pool, "map", many_threads)
    monkeypatch.setattr(vec_env.time, "perf_counter", lambda: clock["now"])
    for _ in range(3000):
        envs.step(np.zeros((4, 1)))
    # Tries of the slow mode at steps 2, 66, 194, 450, 962, 1986: the gap doubles to 1024.
    assert envs.threads == 1 and modes.count("many") == 6
    clock["cost"] = {1: 3.0, "many": 1.0}  # the load changed: threads now pay
    modes.clear()
    for _ in range(1100):
        envs.step(np.zeros((4, 1)))
    assert envs.threads == envs._max_threads
    # The next try (step 3010) switches; after it, mode 1 gets back-off tries only.
    assert modes[:9] == [1] * 9 and modes[9] == "many" and modes.count(1) < 20
    envs.close()


class NaNAfter(gym.Env):
    """Emits a NaN observation at its 150th step."""

    observation_space = gym.spaces.Box(-1, 1, (3,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self):
        self.steps = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-0.1, 0.1, 3).astype(np.float32), {}

    def step(self, action):
        self.steps += 1
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        if self.steps >= 150:
            obs[1] = np.nan
        return obs, float(action[0]), False, False, {}


gym.register("TurretTest/NaNAfter-v0", entry_point=NaNAfter, max_episode_steps=40)


def test_non_finite_observation_is_reported_and_last_checkpoint_kept(tmp_path):
    cfg = tiny(tmp_path / "run", env="TurretTest/NaNAfter-v0", checkpoint_every=1)
    with pytest.raises(TurretError, match="non-finite observation"):
        train(cfg)  # each env takes 64 steps per update: NaN in update 3
    latest = RunDir(tmp_path / "run").latest_checkpoint()
    assert latest.name == "update_000002"
    load_checkpoint(latest)  # intact
    load_policy(tmp_path / "run")


class NaNValuePolicy(MLPPolicy):
    def evaluate_actions(self, obs, actions):
        logp, ent, value = super().evaluate_actions(obs, actions)
        return logp, ent, value * float("nan")


register_method(
    MethodSpec(
        "test-nan-value",
        "flat",
        MLPConfig,
        lambda i, c: NaNValuePolicy(i.obs_shape, i.action_dim, c),
    ),
    overwrite=True,
)


def test_non_finite_loss_is_reported(tmp_path):
    with pytest.raises(TurretError, match="non-finite loss"):
        train(tiny(tmp_path / "run", method="test-nan-value"))


@pytest.mark.parametrize("path", ["numpy", "torch"])
def test_flat_adam_matches_torch_adam_with_clipping(path):
    torch.manual_seed(0)
    a, b = MLPPolicy((4,), 2), MLPPolicy((4,), 2)
    b.load_state_dict(a.state_dict())
    flat = FlatAdam(a, lr=1e-2, eps=1e-5, max_grad_norm=0.5)
    if path == "torch":  # the arithmetic a GPU's buffers get, here on the CPU
        flat._arrays = None
    ref = torch.optim.Adam(b.parameters(), lr=1e-2, eps=1e-5, foreach=False)
    for i in range(5):
        flat.set_lr(1e-2 / (i + 1))
        ref.param_groups[0]["lr"] = 1e-2 / (i + 1)
        x = torch.randn(16, 4) * 3
        flat.zero_grad()
        (a.value(x).pow(2).mean() + a.distribution(x).mean.sum()).backward()
        flat.step()
        ref.zero_grad()
        (b.value(x).pow(2).mean() + b.distribution(x).mean.sum()).backward()
        torch.nn.utils.clip_grad_norm_(b.parameters(), 0.5)
        ref.step()
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)


def test_mlp_evaluate_actions_matches_distribution_and_value():
    torch.manual_seed(0)
    policy = MLPPolicy((4,), 3)
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([-0.5, 0.0, 0.3]))
    obs, actions = torch.randn(10, 4), torch.randn(10, 3)
    dist = policy.distribution(obs)
    logp, ent, value = evaluate_actions(policy, obs, actions)
    torch.testing.assert_close(logp, dist.log_prob(actions).sum(-1))
    torch.testing.assert_close(ent, dist.entropy().sum(-1))
    torch.testing.assert_close(value, policy.value(obs))


def test_evaluate_rollout_reuses_values_where_episodes_go_on():
    torch.manual_seed(0)
    policy = MLPPolicy((4,), 2)
    T, E = 6, 3
    obs, actions = torch.randn(T, E, 4), torch.randn(T, E, 2)
    dones = torch.zeros(T, E, dtype=torch.bool)
    dones[2, 0] = dones[4, 1] = True
    next_obs = torch.cat([obs[1:], torch.randn(1, E, 4)])  # what VecEnv returns ...
    next_obs[dones] = torch.randn(int(dones.sum()), 4)  # ... with final obs where done
    seen = []
    value = policy.value

    def counting_value(o):
        seen.append(o.shape[0])
        return value(o)

    policy.value = counting_value
    ev = evaluate_rollout(policy, obs, actions, next_obs, dones, chunk=4)
    # the value net ran only on the last step (E) and the two final observations
    assert sum(seen) == E + 2 and max(seen) <= 4
    torch.testing.assert_close(ev.next_values, value(next_obs.reshape(-1, 4)).reshape(T, E))
    logp, _, values = evaluate_actions(policy, obs.reshape(-1, 4), actions.reshape(-1, 2))
    torch.testing.assert_close(ev.values, values.reshape(T, E))
    torch.testing.assert_close(ev.log_probs, logp)
    assert ev.aux is None


@pytest.mark.parametrize(
    "activation, norm_adv, clip_vloss, ent_coef",
    [
        ("tanh", True, False, 0.0),
        ("tanh", False, True, 0.01),
        ("relu", True, True, 0.0),
        ("elu", True, False, 0.1),
    ],
)
def test_mlp_hand_derived_gradients_match_autograd(activation, norm_adv, clip_vloss, ent_coef):
    torch.manual_seed(0)
    cfg = MLPConfig(hidden_sizes=(16, 8), activation=activation)
    policy = MLPPolicy((5,), 2, cfg)
    policy.obs_normalizer.update(torch.randn(100, 5) * 2)
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([-0.3, 0.2]))
        for layer in (policy.actor_mean[-1], policy.critic[-1]):
            layer.weight.normal_()  # larger outputs than the init, so some ratios clip
    B = 32
    obs, actions = torch.randn(B, 5), torch.randn(B, 2)
    with torch.no_grad():
        old_logp = evaluate_actions(policy, obs, actions)[0] + 0.3 * torch.randn(B)
    adv, ret, old_v = (torch.randn(B) for _ in range(3))
    ppo = PPOConfig(
        clip_coef=0.2, vf_coef=0.5, ent_coef=ent_coef, norm_adv=norm_adv, clip_vloss=clip_vloss
    )

    def generic(o, a):  # hides ppo_gradients, so minibatch_gradients takes the autograd path
        return MLPPolicy.evaluate_actions(policy, o, a)

    class Autograd(torch.nn.Module):
        evaluate_actions = staticmethod(generic)

    policy.zero_grad(set_to_none=False)
    ref = minibatch_gradients(Autograd(), ppo, obs, actions, old_logp, adv, ret, old_v)
    expected = [q.grad.clone() for q in policy.parameters()]
    policy.zero_grad(set_to_none=False)
    out = minibatch_gradients(policy, ppo, obs, actions, old_logp, adv, ret, old_v)
    assert 0 < ref.clipfrac.item() < 1
    for name in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac"):
        torch.testing.assert_close(
            getattr(out, name), getattr(ref, name).detach(), rtol=1e-5, atol=1e-6
        )
    for (name, q), g in zip(policy.named_parameters(), expected, strict=True):
        torch.testing.assert_close(q.grad, g, rtol=1e-4, atol=1e-6, msg=name)


def test_mlp_hand_derived_gradients_follow_parameters_that_move():
    # ppo_gradients caches numpy views of the parameters and gradients; FlatAdam re-homes
    # both into flat buffers and zero_grad(set_to_none=True) drops the gradients.
    torch.manual_seed(0)
    policy, ppo = MLPPolicy((4,), 2), PPOConfig()
    obs, actions = torch.randn(16, 4), torch.randn(16, 2)
    old_logp, adv, ret, old_v = (
        torch.randn(16) - 2,
        torch.randn(16),
        torch.randn(16),
        torch.randn(16),
    )
    batch = (obs, actions, old_logp, adv, ret, old_v)
    minibatch_gradients(policy, ppo, *batch)  # views of the original tensors
    adam = FlatAdam(policy, lr=0.1, eps=1e-5, max_grad_norm=1e9)
    adam.zero_grad()
    minibatch_gradients(policy, ppo, *batch)
    assert adam.grad.abs().sum() > 0  # the gradient went into the optimiser's flat buffer
    adam.step()  # moves the parameters: the next gradients must use the new values

    class Autograd(torch.nn.Module):
        evaluate_actions = staticmethod(lambda o, a: MLPPolicy.evaluate_actions(policy, o, a))

    policy.zero_grad(set_to_none=True)
    minibatch_gradients(Autograd(), ppo, *batch)
    expected = [q.grad.clone() for q in policy.parameters()]
    policy.zero_grad(set_to_none=True)
    minibatch_gradients(policy, ppo, *batch)
    for q, g in zip(policy.parameters(), expected, strict=True):
        torch.testing.assert_close(q.grad, g, rtol=1e-4, atol=1e-6)


def test_training_limits_numpy_blas_threads_and_restores_them(tmp_path):
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads():
        return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})

    if not blas_threads():
        pytest.skip("numpy has no BLAS that threadpoolctl can see")
    with threadpool_limits(limits=2, user_api="blas"):  # as on a 2-core machine
        seen = []
        train(
            tiny(tmp_path / "run", torch_threads=1),
            callback=lambda row: seen.append(blas_threads()),
        )
        assert seen and all(s == [1] for s in seen)  # the MLP's matmuls ran on one thread
        assert blas_threads() == [2]


def test_learns_inverted_pendulum(tmp_path):
    # A random policy balances for ~5 steps; PPO reaches the 1000-step cap within 30k steps.
    cfg = RunConfig(
        env="InvertedPendulum-v5",
        total_timesteps=30_720,
        num_envs=8,
        seed=1,
        run_dir=tmp_path / "run",
    )
    result = train(cfg)
    returns = evaluate(result.policy, "InvertedPendulum-v5", "flat", episodes=5, seed=100)
    assert returns.mean() > 500, returns


def test_stop_requests_turn_signals_into_a_flag_and_restore_handlers():
    import os
    import signal

    from turret.algos.stop import StopRequests, TrainingStopped

    before = signal.getsignal(signal.SIGTERM)
    with StopRequests() as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)  # would end the test process without a handler
        assert stop.requested and stop.signal == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):  # a Ctrl-C after a stop request aborts
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is before
    assert TrainingStopped("SIGINT").exit_code == 130
