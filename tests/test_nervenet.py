"""NerveNet and Snowflake: typed nodes, renumbering equivariance, any size, frozen parts,
fine-tuning by type, checkpoints, any MJCF."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import turret
from turret.algos.flat_adam import FlatAdam
from turret.algos.loading import load_policy
from turret.algos.policy import EnvInfo, get_method
from turret.algos.ppo import train
from turret.envs.morphology import Morphology
from turret.errors import CheckpointError, ConfigError
from turret.nn.nervenet import (
    NerveNetConfig,
    NerveNetPolicy,
    SnowflakeConfig,
    edge_lists,
    node_types,
)
from turret.persist.config import PPOConfig, RunConfig

CRAWLER = str(Path(__file__).parent / "assets" / "crawler.xml")
SMALL = NerveNetConfig(input_dim=8, type_embedding_dim=8, message_hidden=(16,), output_hidden=(16,))


def _info(env_id: str) -> EnvInfo:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = turret.make(env_id).unwrapped.morphology
    return EnvInfo(env_id, (m.num_nodes, m.feature_dim), m.num_actuators, m)


def _obs(info: EnvInfo, batch: int = 5, seed: int = 0) -> torch.Tensor:
    return torch.randn(batch, *info.obs_shape, generator=torch.Generator().manual_seed(seed))


def test_node_types_from_the_tree_by_hand():
    hopper = _info("Hopper").morphology
    assert dict(zip(hopper.node_names, node_types(hopper), strict=True)) == {
        "torso": "root", "thigh_joint": "limb1", "leg_joint": "limb2", "foot_joint": "limb3",
    }  # fmt: skip
    c4 = _info("Centipede-4").morphology
    types = dict(zip(c4.node_names, node_types(c4), strict=True))
    assert types["body_pitch_1"] == "branch"  # three child joints: two hips and none more
    assert {types[n] for n in c4.node_names if n.startswith("hip")} == {"limb1"}
    assert {types[n] for n in c4.node_names if n.startswith("ankle")} == {"limb2"}
    # robots of one family share their types, so one policy can read them all
    assert set(node_types(_info("Centipede-12").morphology)) == set(types.values())
    assert set(node_types(_info("Ant").morphology)) <= set(types.values())


def _renumbered(m: Morphology, perm: np.ndarray) -> Morphology:
    """The same robot with joint node ``k`` of the new graph = node ``perm[k]`` of ``m``."""
    new_of_old = np.argsort(perm)
    return dataclasses.replace(
        m,
        node_names=tuple(m.node_names[i] for i in perm),
        node_types=tuple(m.node_types[i] for i in perm),
        edges=new_of_old[m.edges],
        actuator_of_node=m.actuator_of_node[perm],
    )


@pytest.mark.parametrize("cfg", [SMALL, dataclasses.replace(SMALL, frozen=True)])
def test_message_passing_is_equivariant_under_node_renumbering(cfg):
    info = _info("Centipede-6")
    torch.manual_seed(0)
    policy = NerveNetPolicy(info, cfg)
    policy.obs_normalizer.update(_obs(info, 50, seed=1) * 3)
    perm = np.concatenate([[0], 1 + np.random.default_rng(0).permutation(info.obs_shape[0] - 1)])
    renumbered = policy.for_morphology(_renumbered(info.morphology, perm))
    obs = _obs(info)
    with torch.no_grad():
        h, h_perm = policy.node_states(obs), renumbered.node_states(obs[:, perm])
        mean, mean_perm = policy.action_mean(obs), renumbered.action_mean(obs[:, perm])
    torch.testing.assert_close(h_perm, h[:, perm], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(mean_perm, mean, rtol=1e-5, atol=1e-6)  # actuator order


def _reference_action_mean(policy: NerveNetPolicy, x: torch.Tensor) -> torch.Tensor:
    """The module docstring's equations, one node and one edge at a time (``x`` already
    normalised): what the batched, node-major forward must compute."""
    B, N, _ = x.shape
    types = policy.types
    h = [
        torch.cat([torch.tanh(policy.F_in[types[v]](x[:, v])), policy.type_embedding[types[v]]
                   .expand(B, -1)], dim=-1)
        for v in range(N)
    ]  # fmt: skip
    edges = edge_lists(policy.morphology, types)
    for _ in range(policy.cfg.propagation_steps):
        incoming = [[] for _ in range(N)]
        for e, (senders, receivers) in edges.items():
            for u, v in zip(senders, receivers, strict=True):
                incoming[v].append(policy.messages[e](h[u]))
        agg = [
            torch.stack(m).mean(0) if m else torch.zeros_like(h[v]) for v, m in enumerate(incoming)
        ]
        h = [policy.gru[types[v]](agg[v], h[v]) for v in range(N)]
    return torch.stack(
        [policy.F_out[types[v]](h[v]).squeeze(-1) for v in policy.node_of_action], dim=1
    )


@pytest.mark.parametrize("env_id", ["Centipede-6", "Hopper", "Ant", CRAWLER, "C4 on C12"])
def test_the_batched_forward_computes_the_per_node_equations(env_id):
    torch.manual_seed(0)
    if env_id == "C4 on C12":  # bound to a robot with fewer types than its weights know
        policy = NerveNetPolicy(_info("Centipede-4"), NerveNetConfig(output_gain=1.0))
        policy = policy.for_morphology(_info("Centipede-12").morphology)
        info = _info("Centipede-12")
    else:
        info = _info(env_id)
        policy = NerveNetPolicy(info, NerveNetConfig(output_gain=1.0))  # actions far from 0
    x = _obs(info, batch=7)
    with torch.no_grad():
        expected = _reference_action_mean(policy, x)
        assert expected.abs().max() > 0.1
        torch.testing.assert_close(policy.action_mean(x), expected, rtol=1e-5, atol=1e-6)


def test_a_centipede_4_policy_drives_centipede_12_with_the_same_weights():
    torch.manual_seed(0)
    small = NerveNetPolicy(_info("Centipede-4"), SMALL)
    with torch.no_grad():
        small.log_std.copy_(torch.linspace(-1.0, 0.0, small.log_std.numel()))
    big_info = _info("Centipede-12")
    big = small.for_morphology(big_info.morphology)
    assert big.gru is small.gru and big.messages is small.messages and big.F_out is small.F_out
    dist = big.distribution(_obs(big_info, batch=3))
    assert dist.mean.shape == (3, big_info.action_dim) and torch.isfinite(dist.mean).all()
    # each new joint's log-std is the mean of the small robot's joints of its type
    hips = [a for a, v in enumerate(small.node_of_action) if small.types[v] == "limb1"]
    big_hip = next(a for a, v in enumerate(big.node_of_action) if big.types[v] == "limb1")
    assert float(big.log_std[big_hip].detach()) == pytest.approx(
        float(small.log_std.detach()[hips].mean())
    )


def test_an_unknown_type_is_refused_by_name():
    policy = NerveNetPolicy(_info("Ant"), SMALL)  # limb1, limb2 only
    with pytest.raises(ConfigError, match=r"limb3.*no weights"):
        policy.for_morphology(_info("Hopper").morphology)


def test_snowflake_trains_only_its_grus():
    info = _info("Hopper")
    torch.manual_seed(0)
    policy = NerveNetPolicy(info, SnowflakeConfig(**{**vars(SMALL), "frozen": True}))
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    optimizer = FlatAdam(policy, lr=1e-2, eps=1e-5, max_grad_norm=10.0)
    optimizer.zero_grad()
    logp, _, value = policy.evaluate_actions(_obs(info), torch.randn(5, info.action_dim))
    (logp.mean() + value.mean()).backward()
    optimizer.step()
    changed = {n for n, p in policy.named_parameters() if not torch.equal(p, before[n])}
    graph = {
        n for n in before if n.split(".")[0] in ("F_in", "type_embedding", "messages", "F_out")
    }
    assert graph and not (changed & graph)  # frozen at their random initialisation
    assert {n for n in before if n.startswith("gru.")} <= changed
    assert "log_std" in changed and any(n.startswith("critic.") for n in changed)


def test_fine_tune_copies_exactly_what_it_reports():
    torch.manual_seed(0)
    source = NerveNetPolicy(_info("Centipede-4"), SMALL)
    source.obs_normalizer.update(torch.randn(40, *_info("Centipede-4").obs_shape))
    torch.manual_seed(1)
    target = NerveNetPolicy(_info("Centipede-8"), SMALL)
    fresh_before = {n: v.clone() for n, v in target.state_dict().items()}
    report = target.initialise_from(source)
    dst, src = target.state_dict(), source.state_dict()
    assert set(report["copied"]) | set(report["fresh"]) == set(dst)
    for name in report["copied"]:
        if name != "log_std":
            assert torch.equal(dst[name], src[name]), name
    for name in report["fresh"]:
        assert torch.equal(dst[name], fresh_before[name]), name
    assert all(n.startswith("critic.") for n in report["fresh"])  # flat value MLP: new size
    assert any(n.startswith("gru.branch") for n in report["copied"])


def test_fine_tune_refuses_another_method_or_nothing_in_common():
    from turret.nn.structured import StructuredConfig, make_turret_policy

    target = NerveNetPolicy(_info("Centipede-4"), SMALL)
    structured = make_turret_policy(_info("Centipede-4"), StructuredConfig(hidden=8, heads=2))
    with pytest.raises(CheckpointError, match="not a NerveNet or Snowflake"):
        target.initialise_from(structured)
    other = NerveNetPolicy(_info("Centipede-4"), dataclasses.replace(SMALL, input_dim=4))
    with pytest.raises(CheckpointError, match=r"no node or edge type.s network"):
        target.initialise_from(other)


@pytest.mark.parametrize("method", ["nervenet", "snowflake"])
def test_checkpoint_round_trip_reproduces_actions(tmp_path, method):
    cfg = RunConfig(
        env="Hopper", method=method, total_timesteps=2 * 64, num_envs=2, run_dir=tmp_path / "run",
        ppo=PPOConfig(steps_per_update=64, num_minibatches=2, update_epochs=1),
    )  # fmt: skip
    model = dataclasses.replace(get_method(method).config_cls(), **{
        k: v for k, v in vars(SMALL).items() if k != "frozen"
    })  # fmt: skip
    result = train(cfg, model)
    loaded, meta = load_policy(tmp_path / "run")
    assert meta["method"] == method and isinstance(loaded, NerveNetPolicy)
    assert loaded.cfg.frozen == (method == "snowflake")
    trained = result.policy.state_dict()
    assert loaded.state_dict().keys() == trained.keys()
    assert all(torch.equal(v, trained[k]) for k, v in loaded.state_dict().items())
    # Outputs agree to float rounding only: the trained parameters are views into the
    # optimiser's flat buffer, and a matmul's last bit can depend on its operands' memory
    # alignment.
    obs = _obs(_info("Hopper"))
    with torch.no_grad():
        close = dict(rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(
            loaded.distribution(obs).mean, result.policy.distribution(obs).mean, **close
        )
        torch.testing.assert_close(loaded.value(obs), result.policy.value(obs), **close)


@pytest.mark.parametrize("method", ["nervenet", "snowflake"])
def test_a_held_out_mjcf_robot_builds_and_steps(tmp_path, method):
    cfg = RunConfig(
        env=CRAWLER, method=method, total_timesteps=64, num_envs=2, run_dir=tmp_path / "run",
        ppo=PPOConfig(steps_per_update=64, num_minibatches=2, update_epochs=1),
    )  # fmt: skip
    result = train(
        cfg,
        get_method(method).config_cls(**{k: v for k, v in vars(SMALL).items() if k != "frozen"}),
    )
    assert len(result.metrics) == 1 and np.isfinite(result.metrics[0]["losses/value_loss"])


def test_cli_configures_each_method_with_its_own_flags(tmp_path, capsys):
    import json

    from turret.cli import main

    common = ["train", "--env", "Hopper", "--total-timesteps", "64", "--num-envs", "2",
              "--ppo.steps-per-update", "64", "--ppo.num-minibatches", "2"]  # fmt: skip
    main([*common, "--method", "snowflake", "--snowflake.propagation-steps", "2",
          "--run-dir", str(tmp_path / "snow")])  # fmt: skip
    model = json.loads((tmp_path / "snow" / "config.json").read_text())["model"]
    assert model["propagation_steps"] == 2 and model["frozen"] is True
    # fine-tune a NerveNet from the Snowflake run: every typed network fits (same robot)
    main([*common, "--method", "nervenet", "--nervenet.propagation-steps", "2",
          "--init-from", str(tmp_path / "snow"), "--run-dir", str(tmp_path / "ft")])  # fmt: skip
    report = json.loads((tmp_path / "ft" / "init_from.json").read_text())
    assert report["fresh"] == [] and report["source_method"] == "snowflake"
    # Snowflake's options are NerveNet's (--snowflake.* is their deprecated spelling)
    with pytest.raises(SystemExit):
        main([*common, "--method", "snowflake", "--swat.layers", "3",
              "--run-dir", str(tmp_path / "bad")])  # fmt: skip
    assert "--swat.* configure another method's network" in capsys.readouterr().err


def test_eval_on_another_robot_is_zero_shot_with_the_same_weights(tmp_path, capsys):
    from turret.cli import main

    run = tmp_path / "c4"
    main(["train", "--env", "Centipede-4", "--method", "nervenet", "--total-timesteps", "64",
          "--num-envs", "2", "--ppo.steps-per-update", "64", "--ppo.num-minibatches", "2",
          "--run-dir", str(run)])  # fmt: skip
    capsys.readouterr()
    main(["eval", "--run", str(run), "--env", "Centipede-8", "--episodes", "2"])
    out = capsys.readouterr().out
    assert (
        out.startswith("Centipede-8: nervenet after 64 steps") and "return over 2 episodes" in out
    )


@pytest.mark.parametrize("gain", [None, 0.01])
def test_snowflakes_frozen_output_reaches_the_action_range_only_at_its_gain(gain):
    """Only the GRUs train; a frozen F_out's last row ``w`` bounds every action mean by
    ``|w|_1 <= |w|_2 * sqrt(width)``, which at PPO's 0.01 is 0.04 here."""
    info = _info("Hopper")
    torch.manual_seed(0)
    policy = NerveNetPolicy(
        info, SnowflakeConfig(**{**vars(SMALL), "frozen": True, "output_gain": gain})
    )
    obs, target = _obs(info, batch=8), torch.full((8, info.action_dim), 0.7)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trainable, lr=1e-2)
    for _ in range(300):
        optimizer.zero_grad()
        loss = (policy.distribution(obs).mean - target).square().mean()
        loss.backward()
        optimizer.step()
    mean = policy.distribution(obs).mean.detach()
    if gain is None:  # Snowflake's default: gain 1, the GRUs alone reach the target
        assert (mean - target).abs().max() < 0.05
    else:
        bound = max(f[-1].weight.abs().sum() for f in policy.F_out.values())
        assert bound <= 0.01 * 16**0.5 + 1e-6 and mean.abs().max() <= bound + 1e-6


def test_a_config_saved_before_output_gain_reads_as_what_it_meant():
    from turret.persist.config import field_defaults, from_dict, to_dict

    for cls, then in ((NerveNetConfig, None), (SnowflakeConfig, 0.01)):
        old = {k: v for k, v in to_dict(cls()).items() if k != "output_gain"}
        assert from_dict(cls, old).output_gain == then  # Snowflake's frozen F_out was at 0.01
        assert field_defaults(cls)["output_gain"] == then  # what a resume compares against
        assert from_dict(cls, to_dict(cls())).output_gain is None  # today's: by `frozen`
        assert from_dict(cls, {}, saved=False).output_gain is None  # a spec: today's default
