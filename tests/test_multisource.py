"""The ``multi`` transfer preset: a start chosen by the sources' returns on the target, and
kickstarting (a distillation loss toward every source, annealed to 0)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from tests.test_presets import _rows, _tiny_turret, train_killed_and_resumed
from tests.test_transfer import SIZES, _info, _save_source
from turret.algos.evaluate import evaluate_episodes
from turret.algos.policy import EnvInfo
from turret.algos.ppo import train
from turret.errors import ConfigError
from turret.nn.structured import StructuredConfig
from turret.transfer import sources as sources_module
from turret.transfer import start as start_module
from turret.transfer.config import TRANSFER_PRESETS, TransferConfig
from turret.transfer.sources import load_source, make_transfer_policy
from turret.transfer.start import RANK_SEED, _source_returns, best_source, source_returns
from turret.transfer.weights import (
    distillation_loss,
    kickstart_weight,
    performance_weights,
    value_weights,
)

PJ = StructuredConfig(action_decoder="per_joint", **SIZES)
SHORT = {"max_episode_steps": 25}
SOURCES_3 = (
    ("Centipede-6", 6),
    ("Centipede-4", 4),
    ("Centipede-4", 5),
)  # whole episodes in a fraction of a second


def _short_info(env_id: str) -> EnvInfo:
    return dataclasses.replace(_info(env_id), env_kwargs=SHORT)


def test_kickstart_weight_falls_linearly_to_zero_at_its_fraction():
    assert [kickstart_weight(f, 2.0, 0.5) for f in (0.0, 0.25, 0.5, 0.9)] == [2.0, 1.0, 0.0, 0.0]
    assert kickstart_weight(0.5, 1.0, 1.0) == 0.5


def test_distillation_loss_by_hand_and_its_minimum_is_the_weighted_mean():
    log_std = torch.log(torch.tensor([1.0, 2.0]))
    means = torch.tensor([[[1.0, 2.0]], [[-1.0, 0.0]]])  # [S=2, B=1, A=2]
    omega = torch.tensor([[0.25, 0.75]])
    mean = torch.zeros(1, 2, requires_grad=True)
    # KL_0 = (1/1 + 4/4) / 2 = 1, KL_1 = (1/1 + 0) / 2 = 0.5
    loss = distillation_loss(mean, log_std, means, omega)
    assert loss.item() == pytest.approx(0.25 * 1.0 + 0.75 * 0.5)
    loss.backward()
    assert mean.grad.tolist() == [[pytest.approx(0.5), pytest.approx(-0.125)]]
    best = torch.tensor([[-0.5, 0.5]], requires_grad=True)  # 0.25 * mu_0 + 0.75 * mu_1
    distillation_loss(best, log_std, means, omega).backward()
    assert torch.allclose(best.grad, torch.zeros(1, 2), atol=1e-7)
    log_std.requires_grad_(True)
    distillation_loss(torch.zeros(1, 2, requires_grad=True), log_std, means, omega).backward()
    assert log_std.grad is None  # the std is PPO's to move, not the distillation's


def test_value_weights_keep_the_prior_where_sources_agree_and_ignore_the_value_scale():
    prior = torch.tensor([0.6, 0.3, 0.1])
    same = torch.ones(3, 4)
    assert torch.allclose(value_weights(prior, same), prior.expand(4, 3))
    values = torch.tensor([[1.0, 5.0], [2.0, 0.0], [3.0, 1.0]])  # [S=3, B=2]
    omega = value_weights(prior, values)
    assert torch.allclose(omega.sum(1), torch.ones(2))
    assert omega[0, 2] > prior[2] and omega[1, 0] > prior[0]  # the highest value gains
    assert torch.allclose(value_weights(prior, 7.0 * values - 3.0), omega)
    # hand value: state 0 has z = (-1.2247, 0, 1.2247)
    z = torch.tensor([-1.0, 0.0, 1.0]) * math.sqrt(1.5)
    expected = torch.softmax(prior.log() + z, 0)
    assert torch.allclose(omega[0], expected)


def test_best_source_is_the_highest_return_first_on_a_tie():
    assert best_source([1.0, 5.0, 3.0]) == 1
    assert best_source([2.0, 2.0, 1.0]) == 0


def test_the_multi_preset_starts_by_evaluation_and_distils_and_the_others_do_not():
    multi = TransferConfig(sources=("x",), preset="multi")
    assert multi.start_rule == "evaluation" and multi.kickstart == 1.0
    assert multi.p_start == 1.0 and multi.init_target and multi.kickstart_fraction == 0.5
    for name in ("paper", "finetune"):
        cfg = TransferConfig(sources=("x",), preset=name)
        assert cfg.start_rule == "nearest" and cfg.kickstart == 0.0
    assert TRANSFER_PRESETS["finetune"]["new_robot_std_scale"] == multi.new_robot_std_scale


def test_kickstart_beside_lateral_mixing_is_refused():
    with pytest.raises(ConfigError, match=r"--kickstart 1.0 .*p starts at 0.0.*--p-start 1"):
        TransferConfig(sources=("x",), preset="paper", kickstart=1.0)
    with pytest.raises(ConfigError, match="kickstart_fraction"):
        TransferConfig(sources=("x",), preset="multi", kickstart_fraction=0.0)
    with pytest.raises(ConfigError, match="kickstart_omega"):
        TransferConfig(sources=("x",), preset="multi", kickstart_omega="distance")


def test_source_returns_are_each_sources_mean_action_episodes_on_the_target(tmp_path):
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    returns = source_returns((c4, c6), "Centipede-8", SHORT, 2)
    morphology = _info("Centipede-8").morphology
    for source, value in zip((c4, c6), returns, strict=True):
        policy = load_source(source)[0].for_morphology(morphology)
        result = evaluate_episodes(
            policy, "Centipede-8", "graph", 2, RANK_SEED, deterministic=True, env_kwargs=SHORT
        )
        assert value == float(result["return"].mean())
    assert returns[0] != returns[1]
    _source_returns.cache_clear()
    assert source_returns((c4, c6), "Centipede-8", SHORT, 2) == returns  # deterministic


def test_the_evaluation_rule_starts_as_the_best_source_not_the_nearest(tmp_path, monkeypatch):
    paths = [_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6)]
    scores = {(paths[0], paths[1]): (9.0, 3.0)}  # the nearest (Centipede-6) scores lower
    for module in (sources_module, start_module):  # the scores and the start's rule
        monkeypatch.setattr(module, "source_returns", lambda s, env, kw, episodes: scores[tuple(s)])
    cfg = TransferConfig(sources=tuple(paths), preset="multi", target=PJ, rank_episodes=3)
    policy = make_transfer_policy(_short_info("Centipede-8"), cfg)
    assert policy.init_report["source"] == paths[0]
    assert policy.init_report["source_returns"] == {paths[0]: 9.0, paths[1]: 3.0}
    source_state = load_source(paths[0])[0].state_dict()
    weight = "actor.F_out.layers.0.weight"
    assert torch.equal(policy.target.state_dict()[weight], source_state[weight])
    prior = performance_weights(torch.tensor([9.0, 3.0]), cfg.perf_temperature)
    assert torch.allclose(policy.kick_prior, prior)
    nearest = make_transfer_policy(
        _short_info("Centipede-8"), dataclasses.replace(cfg, start_rule="nearest")
    )
    assert nearest.init_report["source"] == paths[1]


def _kick_policy(tmp_path, sources: int, **kw) -> tuple:
    paths = [_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (6, 4)[:sources]]
    cfg = TransferConfig(sources=tuple(paths), preset="multi", target=PJ, rank_episodes=1, **kw)
    policy = make_transfer_policy(_short_info("Centipede-8"), cfg)
    policy.set_training_progress(0.0)
    return policy, paths


def test_a_target_started_as_its_only_source_has_nothing_to_distil(tmp_path):
    policy, _ = _kick_policy(tmp_path, 1)
    obs = torch.randn(6, *_info("Centipede-8").obs_shape)
    aux = policy.rollout_aux(obs)
    actions = torch.randn(6, 22)
    policy.evaluate_actions(obs, actions, aux)
    assert policy.auxiliary_loss(obs, aux).item() == pytest.approx(0.0, abs=1e-10)


def test_the_distillation_is_the_weighted_kl_to_every_source_then_stops(tmp_path):
    policy, _ = _kick_policy(tmp_path, 2, kickstart=2.0)
    obs = torch.randn(6, *_info("Centipede-8").obs_shape)
    aux = policy.rollout_aux(obs)
    means, _ = policy.source_actions(obs)
    mean = policy.target.action_mean(obs)
    omega = policy.kick_prior.expand(6, 2)
    expected = 2.0 * distillation_loss(mean, policy.target.log_std, means, omega)
    policy.evaluate_actions(obs, torch.randn(6, 22), aux)
    loss = policy.auxiliary_loss(obs, aux)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6) and loss.item() > 0
    row = policy.training_metrics()
    assert row["transfer/omega_0_Centipede-6"] == pytest.approx(float(policy.kick_prior[0]))
    assert row["transfer/kickstart_beta"] == 2.0
    policy.set_training_progress(0.5)  # the end of kickstart_fraction: the sources stop
    assert not policy.kicking and policy.rollout_aux(obs) is None
    assert policy.auxiliary_loss(obs, aux) is None


def test_a_kickstarted_run_resumes_exactly_and_moves_toward_the_sources(tmp_path):
    paths = [_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (6, 4)]
    cfg = TransferConfig(
        sources=tuple(paths), preset="multi", target=PJ, rank_episodes=1,
        kickstart=5.0, kickstart_fraction=1.0,
    )  # fmt: skip

    def make_run(run_dir, **kw):
        return _tiny_turret(
            run_dir, env="Centipede-8", method="turret-transfer", env_kwargs=json.dumps(SHORT), **kw
        )

    full = train_killed_and_resumed(tmp_path, make_run, cfg, kill_at=2)
    rows = _rows(tmp_path / "full")
    assert _rows(tmp_path / "killed") == rows
    betas = [float(r["transfer/kickstart_beta"]) for r in rows]
    assert betas == [5.0 * (1 - u / 4) for u in range(4)]
    assert all(float(r["losses/distillation"]) > 0 for r in rows)
    # the same run without the distillation ends farther from the sources' weighted mean
    plain = train(make_run(tmp_path / "plain"), dataclasses.replace(cfg, kickstart=0.0))
    obs = torch.randn(64, *_info("Centipede-8").obs_shape)
    means, _ = full.policy.source_actions(obs)
    target_mean = torch.einsum("s,sba->ba", full.policy.kick_prior, means)

    def gap(policy):
        with torch.no_grad():
            return float((policy.target.action_mean(obs) - target_mean).pow(2).mean())

    assert gap(full.policy) < gap(plain.policy)


def test_turret_omega_of_a_kickstarted_run_shows_its_weights_per_state_and_over_training(
    tmp_path, capsys
):
    from turret.analysis.metrics import training_omega
    from turret.analysis.omega import rollout_omega
    from turret.cli import main

    # three sources: with two, standardised values are +-1 and omega takes two values only
    paths = [_save_source(tmp_path, env, PJ, seed=n) for env, n in SOURCES_3]
    cfg = TransferConfig(
        sources=tuple(paths), preset="multi", target=PJ, rank_episodes=1,
        kickstart_omega="value",
    )  # fmt: skip
    run = _tiny_turret(
        tmp_path / "run", env="Centipede-8", method="turret-transfer", env_kwargs=json.dumps(SHORT)
    )
    result = train(run, cfg)
    prior = result.policy.kick_prior
    rollout = rollout_omega(tmp_path / "run", max_steps=10)
    assert rollout.omega.shape == (len(rollout.omega), 3) and len(rollout.omega) <= 10
    assert len({tuple(w) for w in rollout.omega.round(6)}) > 1  # per state, not the prior
    assert not torch.allclose(torch.from_numpy(rollout.omega[0]), prior)
    history = training_omega(tmp_path / "run")
    assert history.beta.tolist() == [1.0, 0.5, 0.0, 0.0]  # 4 updates, faded by half-way
    assert np.isfinite(history.omega[:2]).all() and np.isnan(history.omega[2:]).all()
    main(["omega", "--run", str(tmp_path / "run"), "--max-steps", "10"])
    assert (tmp_path / "run" / "omega.png").stat().st_size > 0
    assert "mean omega" in capsys.readouterr().out
