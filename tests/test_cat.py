"""CAT (method ``cat``): shapes per source/target pair, the layer equation by hand, which
losses vanish where, gradients and normalisation of p and w, the teacher drop, the
teacher-return measurement, checkpoint and resume, and clear errors for wrong sources."""

from __future__ import annotations

import json

import pytest
import torch

from tests.test_presets import _rows, _tiny_turret, train_killed_and_resumed
from turret.algos.loading import load_policy
from turret.algos.mlp_policy import MLPConfig, make_mlp_policy
from turret.algos.policy import EnvInfo
from turret.errors import CheckpointError, ConfigError
from turret.persist.checkpoint import policy_meta, save_policy
from turret.transfer.cat import CATConfig, _teacher_pre_activations, make_cat_policy


def _flat_info(env_id: str) -> EnvInfo:
    import warnings

    import turret

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = turret.make(env_id, obs_mode="flat")
    info = EnvInfo(env_id, env.observation_space.shape, env.action_space.shape[0], None)
    env.close()
    return info


def _teacher(tmp_path, env_id: str, seed: int, cfg: MLPConfig | None = None) -> str:
    cfg = cfg or MLPConfig()
    torch.manual_seed(seed)
    info = _flat_info(env_id)
    policy = make_mlp_policy(info, cfg)
    policy.obs_normalizer.update(torch.randn(50, *info.obs_shape) * (seed + 1))
    path = tmp_path / f"ppo_{env_id}_{seed}"
    path.mkdir()
    save_policy(path / "model", policy, policy_meta("ppo", cfg, info, "flat"))
    return str(path)


@pytest.fixture
def teachers(tmp_path):
    return [_teacher(tmp_path, "Centipede-4", 1), _teacher(tmp_path, "Centipede-6", 2)]


def _cat(sources, target="Centipede-8", **kw) -> torch.nn.Module:
    torch.manual_seed(7)
    policy = make_cat_policy(_flat_info(target), CATConfig(sources=tuple(sources), **kw))
    policy.obs_normalizer.update(torch.randn(40, *_flat_info(target).obs_shape))
    return policy


def test_shapes_follow_each_source_target_pair(teachers):
    policy = _cat(teachers)
    D = _flat_info("Centipede-8").obs_shape[0]
    for i, env_id in enumerate(["Centipede-4", "Centipede-6"]):
        info = _flat_info(env_id)
        d, a = info.obs_shape[0], info.action_dim
        assert (policy.phi[i][0].in_features, policy.phi[i][-1].out_features) == (D, d)
        assert (policy.psi[i][0].in_features, policy.psi[i][-1].out_features) == (d, D)
        assert policy.act_encoder[i][0].in_features == a
        assert policy.act_encoder[i][-1].out_features == _flat_info("Centipede-8").action_dim
        for row in policy.actor.U:
            assert row[i].weight.shape == (64, 64) and row[i].bias is None
    obs = torch.randn(5, D)
    dist = policy.distribution(obs)
    assert dist.mean.shape == (5, _flat_info("Centipede-8").action_dim)
    assert policy.value(obs).shape == (5,)
    assert policy.teacher_names == ["Centipede-4", "Centipede-6"]


def test_p_and_w_start_at_cats_values_and_stay_normalised(teachers):
    policy = _cat(teachers)
    p, w = policy.actor.mix()
    expected_p = torch.softmax(torch.tensor([-0.1, 0.01]), 0)
    expected_w = torch.softmax(torch.tensor([0.6, 0.4]), 0)
    for j in range(2):
        torch.testing.assert_close(p[j], expected_p)
        torch.testing.assert_close(w[j], expected_w)
    with torch.no_grad():
        policy.actor.p_logits.add_(torch.randn(2, 2) * 3)
        policy.actor.w_logits.add_(torch.randn(2, 2) * 3)
    p, w = policy.actor.mix()
    torch.testing.assert_close(p.sum(-1), torch.ones(2))
    torch.testing.assert_close(w.sum(-1), torch.ones(2))
    assert (p > 0).all() and (w > 0).all()


def test_layer_equation_by_hand(teachers):
    policy = _cat(teachers)
    obs = torch.randn(3, _flat_info("Centipede-8").obs_shape[0])
    with torch.no_grad():
        x = policy.obs_normalizer(obs)
        p, w = policy.actor.mix()
        zs = []
        for phi, t in zip(policy.phi, policy.teachers, strict=True):
            zs.append(_teacher_pre_activations(t.actor_mean, phi(x))[0])
        layers = list(policy.actor.net)
        h = x
        for j in range(2):
            taught = sum(w[j, i] * zs[i][j] @ policy.actor.U[j][i].weight.T for i in range(2))
            h = torch.tanh(p[j, 0] * layers[2 * j](h) + p[j, 1] * taught)
        mean = layers[4](h)
        torch.testing.assert_close(policy.distribution(obs).mean, mean)


def test_teacher_pre_activations_by_hand():
    net = torch.nn.Sequential(
        torch.nn.Linear(2, 3), torch.nn.Tanh(), torch.nn.Linear(3, 2), torch.nn.Tanh(),
        torch.nn.Linear(2, 1),
    )  # fmt: skip
    x = torch.randn(4, 2)
    z1 = net[0](x)
    z2 = net[2](torch.tanh(z1))
    zs, out = _teacher_pre_activations(net, x)
    torch.testing.assert_close(zs[0], z1)
    torch.testing.assert_close(zs[1], z2)
    torch.testing.assert_close(out, net(x))


def test_losses_vanish_with_identity_encoders_on_self_transfer(tmp_path):
    """Self-transfer through linear correspondences set to the identity, the student a copy
    of its one teacher with p_s = 1: every extra loss is exactly 0 (cycle, action encoder,
    dependency -log p_s, and w - w* with one teacher); a student that acts otherwise gives
    the action encoder a loss."""
    src = _teacher(tmp_path, "Hopper", 3)
    policy = _cat([src], target="Hopper", encoder_hidden=())
    with torch.no_grad():
        for net in [policy.phi[0], policy.psi[0], policy.act_encoder[0]]:
            net[0].weight.copy_(torch.eye(net[0].weight.shape[0]))
            net[0].bias.zero_()
        # the student is the teacher: same layers, and p_t underflows to 0 (p_s = 1)
        for own, theirs in ((policy.actor.net, policy.teachers[0].actor_mean),
                            (policy.critic.net, policy.teachers[0].critic)):  # fmt: skip
            own.load_state_dict(theirs.state_dict())
        for net in (policy.actor, policy.critic):
            net.p_logits.copy_(torch.tensor([[100.0, -100.0]] * 2))
    policy.set_training_progress(0.8)  # inside the dependency ramp: its weight is not 0
    assert policy.dependency_weight() > 0
    obs = torch.randn(8, 11)
    policy.evaluate_actions(obs, torch.zeros(8, 3))
    assert policy.auxiliary_loss(obs).item() == 0.0
    # the action encoder's loss is not zero when the student acts otherwise
    with torch.no_grad():
        policy.actor.net[-1].bias.add_(1.0)
    policy.evaluate_actions(obs, torch.zeros(8, 3))
    assert policy.auxiliary_loss(obs).item() == pytest.approx(1.0, rel=1e-5)


def test_dependency_ramp_and_teacher_drop(teachers, monkeypatch):
    policy = _cat(teachers, eval_steps=3)
    calls = []
    for net in (policy.teachers[0].actor_mean, policy.teachers[1].critic):
        first = net[0]
        monkeypatch.setattr(first, "forward", lambda x, f=first.forward: calls.append(1) or f(x))
    expected = {0.0: 0.0, 0.45: 0.0, 0.675: 0.5, 0.9: 1.0}
    for fraction, ramp in expected.items():
        policy.progress.fill_(fraction)
        assert policy.dependency_weight() == pytest.approx(ramp)
    policy.set_training_progress(0.5)
    assert policy.teachers_active
    obs = torch.randn(4, _flat_info("Centipede-8").obs_shape[0])
    policy.distribution(obs)
    assert calls
    calls.clear()
    policy.set_training_progress(0.9)  # CAT drops the teachers after 90% of the updates
    assert not policy.teachers_active
    mean = policy.distribution(obs).mean
    value = policy.value(obs)
    assert not calls  # no teacher ran
    x = policy.obs_normalizer(obs)
    torch.testing.assert_close(mean, policy.actor.net(x))
    torch.testing.assert_close(value, policy.critic.net(x).squeeze(-1))
    assert policy.auxiliary_loss(obs) is None
    row = policy.training_metrics()
    assert row["cat/actor_p_s_0"] == 1.0 and row["cat/actor_p_t_0"] == 0.0


def test_gradients_reach_p_encoders_and_adapters_and_w_only_by_its_loss(teachers):
    policy = _cat(teachers, eval_steps=2)
    policy.set_training_progress(0.7)  # inside the dependency ramp
    obs = torch.randn(16, _flat_info("Centipede-8").obs_shape[0])
    A = _flat_info("Centipede-8").action_dim
    _, _, value = policy.evaluate_actions(obs, torch.zeros(16, A))
    mean = policy._cache[2]
    (mean.pow(2).sum() + value.sum()).backward()  # a stand-in for the PPO loss
    assert policy.actor.p_logits.grad.abs().sum() > 0
    assert policy.critic.p_logits.grad.abs().sum() > 0
    assert policy.phi[0][0].weight.grad.abs().sum() > 0
    assert policy.actor.U[0][1].weight.grad.abs().sum() > 0
    assert policy.actor.w_logits.grad is None  # PPO does not move w (CAT)
    assert all(p.grad is None for p in policy.teachers.parameters())
    policy.zero_grad()
    policy.evaluate_actions(obs, torch.zeros(16, A))
    policy.auxiliary_loss(obs).backward()
    assert policy.actor.w_logits.grad.abs().sum() > 0
    assert policy.psi[1][0].weight.grad.abs().sum() > 0
    assert policy.act_encoder[0][0].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in policy.teachers.parameters())


def test_teacher_returns_set_w_target(teachers):
    policy = _cat(teachers, eval_steps=5, return_temperature=2.0)
    policy.set_training_progress(0.25)
    returns = policy.teacher_returns.clone()
    assert torch.isfinite(returns).all() and (returns != 0).all()
    torch.testing.assert_close(policy.w_target, torch.softmax(returns / 2.0, 0))
    policy.set_training_progress(0.25)  # the same progress measures the same
    assert torch.equal(policy.teacher_returns, returns)
    row = policy.training_metrics()
    assert row["cat/return_0_Centipede-4"] == pytest.approx(float(returns[0]))
    total = row["cat/w_target_0_Centipede-4"] + row["cat/w_target_1_Centipede-6"]
    assert total == pytest.approx(1.0, abs=1e-6)
    # teacher 1 by hand: 5 steps from the reset seeded by the progress, acting through
    # phi_1, the teacher's mean and the action encoder H_1
    import turret

    env = turret.make("Centipede-8", obs_mode="flat")
    obs, _ = env.reset(seed=250_000 * 1000 + 1 * 5)
    by_hand = 0.0
    with torch.no_grad():
        for _ in range(5):
            x = policy.obs_normalizer(torch.as_tensor(obs, dtype=torch.float32)[None])
            mu = policy.teachers[1].actor_mean(policy.phi[1](x))
            obs, r, term, trunc, _ = env.step(policy.act_encoder[1](mu)[0].numpy())
            by_hand += float(r)
            assert not (term or trunc)
    assert float(returns[1]) == pytest.approx(by_hand, rel=1e-5)


def test_trains_saves_loads_and_resumes_exactly(tmp_path):
    src = _teacher(tmp_path, "Centipede-4", 4, MLPConfig(hidden_sizes=(16, 16)))
    cfg = CATConfig(
        sources=(src,), student=MLPConfig(hidden_sizes=(16, 12)), encoder_hidden=(8,),
        eval_steps=4, teacher_fraction=0.75, dependency_start=0.25,
    )  # fmt: skip
    run = lambda d, **kw: _tiny_turret(d, method="cat", **kw)  # noqa: E731
    full = train_killed_and_resumed(tmp_path, run, cfg)
    rows = _rows(tmp_path / "killed")
    assert rows == _rows(tmp_path / "full")
    assert [r["cat/teachers_active"] for r in rows] == ["1.0", "1.0", "1.0", "0.0"]
    assert len({r["cat/actor_p_s_0"] for r in rows[:3]}) == 3  # p's logits trained
    loaded, meta = load_policy(tmp_path / "killed")
    assert meta["method"] == "cat"
    obs = torch.randn(4, _flat_info("Centipede-4").obs_shape[0])
    with torch.no_grad():
        torch.testing.assert_close(
            loaded.distribution(obs).mean, full.policy.eval().distribution(obs).mean, rtol=0, atol=0
        )


def test_wrong_sources_and_config_get_clear_errors(tmp_path, teachers):
    from tests.test_transfer import _save_source

    graph = _save_source(tmp_path, "Centipede-4", seed=1)
    with pytest.raises(CheckpointError, match="is a 'turret' policy; CAT's teachers are MLP"):
        _cat([graph])
    deep = _teacher(tmp_path, "Centipede-4", 5, MLPConfig(hidden_sizes=(16, 16, 16)))
    with pytest.raises(CheckpointError, match="3 hidden layers, the student 2"):
        _cat([deep])
    with pytest.raises(ConfigError, match="at least one teacher"):
        _cat([])
    with pytest.raises(ConfigError, match="w-init has 1 logits for 2 teachers"):
        _cat(teachers, w_init=(0.5,))
    with pytest.raises(ConfigError, match="dependency_start <= teacher_fraction"):
        _cat(teachers, dependency_start=0.95)


def test_cli_trains_cat_and_refuses_the_other_methods_options(tmp_path, capsys):
    from turret.cli import main

    src = _teacher(tmp_path, "Centipede-4", 6, MLPConfig(hidden_sizes=(8, 8)))
    run = tmp_path / "cat_run"
    common = [
        "transfer", "--method", "cat", "--env", "Centipede-6", "--source", src,
        "--total-timesteps", "128", "--num-envs", "2", "--run-dir", str(run),
        "--ppo.steps-per-update", "64", "--ppo.num-minibatches", "2", "--ppo.update-epochs", "1",
    ]  # fmt: skip
    main([*common, "--cat.student.hidden-sizes", "8", "8", "--cat.eval-steps", "3"])
    config = json.loads((run / "config.json").read_text())
    assert config["method"] == "cat"
    assert config["model"]["sources"] == [src] and config["model"]["eval_steps"] == 3
    assert "cat/actor_w_0_0_Centipede-4" in (run / "metrics.csv").read_text().splitlines()[0]
    with pytest.raises(SystemExit):
        main([*common, "--preset", "paper"])
    assert "--preset configure TURRET's transfer; --method cat does not use them" in (
        capsys.readouterr().err
    )
    with pytest.raises(SystemExit):
        main(["transfer", "--env", "Centipede-6", "--source", src, "--cat.eval-steps", "3"])
    assert "--cat.* options need --method cat" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # an MLP source for TURRET's transfer
        main(
            ["transfer", "--env", "Centipede-6", "--source", src, "--run-dir", str(tmp_path / "x")]
        )
    assert "turret transfer --method cat" in capsys.readouterr().err.replace("\n", " ")


def test_auxiliary_loss_without_a_preceding_forward_is_the_same(teachers):
    policy = _cat(teachers, eval_steps=2)
    policy.set_training_progress(0.7)
    obs = torch.randn(8, _flat_info("Centipede-8").obs_shape[0])
    A = _flat_info("Centipede-8").action_dim
    policy.evaluate_actions(obs, torch.zeros(8, A))
    after_forward = policy.auxiliary_loss(obs)
    policy.distribution(torch.randn(3, obs.shape[1]))  # the cache now holds other samples
    assert torch.equal(policy.auxiliary_loss(obs), after_forward)
