"""The cheap checks of a start on another body: actions in the source's torque units, the
normaliser re-estimated on the target, a fresh critic, a critic warmed up alone."""

from __future__ import annotations

import copy
import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from turret.algos.evaluate import start_observations
from turret.algos.loading import load_policy, resolve_source
from turret.algos.policy import get_method
from turret.algos.ppo import (
    RENORMALIZE_SEED_OFFSET,
    TIME_COLUMNS,
    initial_policy,
    renormalize,
    train,
)
from turret.algos.run_setup import env_info_of, make_vec_env
from turret.envs.registry import make
from turret.errors import ConfigError
from turret.nn.config import StructuredConfig
from turret.nn.init_from import initialise_from
from turret.persist.config import PPOConfig, RunConfig

LOCAL = StructuredConfig(action_decoder="per_joint_local")
SOURCE = "Hopper-pjl2m-tkl"  # gear 200; Walker2d's motors have gear 100


def metric_rows(run_dir) -> list[dict[str, str]]:
    with open(f"{run_dir}/metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


def walker(run_dir, **kw) -> RunConfig:
    args = dict(
        env="Walker2d", method="turret", init_from=SOURCE, init_std_scale=0.6,
        total_timesteps=2 * 128, num_envs=2, seed=2, checkpoint_every=1,
        ppo=PPOConfig(steps_per_update=128, num_minibatches=2, update_epochs=2),
    )  # fmt: skip
    args.update(kw)
    return RunConfig(run_dir=run_dir, **args)


def test_torque_units_scale_each_action_by_the_gear_ratio():
    scaled, plain = make("Walker2d", action_gear=200), make("Walker2d")
    assert scaled.scale.tolist() == [2.0] * 6  # 200 / 100 on every motor
    a, _ = scaled.reset(seed=4)
    b, _ = plain.reset(seed=4)
    for action in np.random.default_rng(1).uniform(-1, 1, (15, 6)):
        a, ra, *_ = scaled.step(action)
        b, rb, *_ = plain.step(np.clip(2 * action, -1, 1))
        np.testing.assert_array_equal(a, b)
        assert ra == rb
    with pytest.raises(ValueError, match="positive gear"):
        make("Walker2d", action_gear=0)


def test_init_parts_actor_leaves_the_value_head_fresh():
    source, _ = load_policy(resolve_source(SOURCE))
    cfg = walker("unused")
    envs = make_vec_env(cfg, get_method("turret"))
    target = get_method("turret").factory(env_info_of(envs, "Walker2d"), LOCAL)
    fresh_head = {k: v.clone() for k, v in target.state_dict().items() if k.startswith("critic.")}
    report = initialise_from(target, source, "actor")
    assert report["fresh"] == list(fresh_head)  # the value head (G is the actor's, shared)
    for key, value in fresh_head.items():
        torch.testing.assert_close(target.state_dict()[key], value)
    obs = torch.from_numpy(envs.reset().copy())
    full = source.for_morphology(target.morphology)
    torch.testing.assert_close(target.action_mean(obs), full.action_mean(obs))
    assert not torch.allclose(target.value(obs), full.value(obs))


def test_renormalize_refits_the_normaliser_to_the_starts_own_states():
    cfg = walker("unused", init_renormalize=300)
    spec = get_method("turret")
    envs = make_vec_env(cfg, spec)
    policy, _ = initial_policy(cfg, spec, env_info_of(envs, cfg.env), LOCAL)
    before = copy.deepcopy(policy)  # the start, with the source's normaliser
    rng = torch.get_rng_state()
    record = renormalize(policy, cfg, spec)
    assert torch.equal(torch.get_rng_state(), rng)  # forked: training's draws are unchanged
    # 300 steps over 2 envs: 150 steps each; their states, as the start reaches them again
    seen = start_observations(
        before, "Walker2d", "graph", 300, 2, cfg.seed + RENORMALIZE_SEED_OFFSET
    )
    assert record["steps"] == len(seen) == 300
    rows = seen.reshape(-1, seen.shape[-1]).double()
    norm = policy.obs_normalizer
    assert norm.count.item() == pytest.approx(1e-4 + len(rows))
    np.testing.assert_allclose(
        norm.mean.numpy(),
        rows.mean(0).numpy() * len(rows) / (1e-4 + len(rows)),
        rtol=1e-6,
        atol=1e-9,
    )
    assert record["mean_shift_in_new_stds"] > 0


def _warmed(run_dir, warmup: int) -> tuple[dict, dict, list[dict]]:
    """(the start's weights, the trained weights, the rows) of 2 updates from the source."""
    cfg = walker(run_dir, ppo=PPOConfig(
        steps_per_update=128, num_minibatches=2, update_epochs=2, value_warmup=warmup))  # fmt: skip
    spec = get_method("turret")
    envs = make_vec_env(cfg, spec)
    start, _ = initial_policy(cfg, spec, env_info_of(envs, cfg.env), LOCAL)
    result = train(cfg, LOCAL)
    return start.state_dict(), result.policy.state_dict(), result.metrics


def test_a_value_warmup_trains_the_value_head_alone_then_everything(tmp_path):
    start, warm, rows = _warmed(tmp_path / "warm", 2)
    value = {k for k in start if k.startswith("critic.")}
    kept = [k for k in start if k not in value and not k.startswith("obs_normalizer.")]
    assert value and kept
    for k in kept:  # the policy, its G and its std: bit for bit the start
        assert torch.equal(warm[k], start[k]), k
    assert all(not torch.equal(warm[k], start[k]) for k in value)
    assert [r["losses/approx_kl"] for r in rows] == [0.0, 0.0]
    _, after, rows = _warmed(tmp_path / "one", 1)  # one update of warm-up, then PPO
    assert rows[0]["losses/approx_kl"] == 0.0 < rows[1]["losses/approx_kl"]
    assert any(not torch.equal(after[k], start[k]) for k in kept)


def test_the_checks_resume_exactly_and_are_recorded(tmp_path):
    kw = dict(
        total_timesteps=4 * 128, init_renormalize=256, init_parts="actor",
        env_kwargs=json.dumps({"action_gear": 200}),
        ppo=PPOConfig(steps_per_update=128, num_minibatches=2, update_epochs=2, value_warmup=2),
    )  # fmt: skip
    train(walker(tmp_path / "full", checkpoint_every=2, **kw), LOCAL)

    class KilledError(Exception):
        pass

    def die(row):
        if row["update"] == 3:
            raise KilledError

    cfg = walker(tmp_path / "killed", checkpoint_every=2, **kw)
    with pytest.raises(KilledError):
        train(cfg, LOCAL, callback=die)
    train(dataclasses.replace(cfg, resume=True), LOCAL)
    assert metric_rows(tmp_path / "killed") == metric_rows(tmp_path / "full")
    report = json.loads((tmp_path / "full" / "init_from.json").read_text())
    assert report["renormalized"]["steps"] == 256 and report["parts"] == "actor"


def test_the_checks_are_refused_where_they_mean_nothing(tmp_path):
    with pytest.raises(ConfigError, match="starts from none"):
        train(walker(tmp_path / "a", init_from=None, init_std_scale=1.0, init_renormalize=64))
    with pytest.raises(ConfigError, match="value head"):
        train(walker(tmp_path / "b", method="ppo", init_from=None, init_std_scale=1.0,
                     ppo=PPOConfig(value_warmup=1)))  # fmt: skip
