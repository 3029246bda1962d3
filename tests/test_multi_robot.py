"""One structured policy trained on several robots at once: sets, padding, masks, the shared
normaliser, per-robot metrics, saving and exact resume."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from turret.algos.loading import load_policy
from turret.algos.policy import get_method
from turret.algos.ppo import TIME_COLUMNS, train
from turret.algos.run_setup import env_info_of, make_vec_env
from turret.cli.options import join_repeated
from turret.envs.registry import make
from turret.envs.robot_set import ROBOT_SETS, PaddedRobot, RobotSet, robot_names
from turret.errors import ConfigError
from turret.nn.config import StructuredConfig
from turret.nn.init_from import initialise_from
from turret.nn.multi_robot import MultiRobotPolicy
from turret.nn.structured import TurretPolicy
from turret.persist.config import PPOConfig, RunConfig
from turret.persist.run_dir import RunDir

LOCAL = StructuredConfig(action_decoder="per_joint_local")


def tiny(run_dir, **kw) -> RunConfig:
    """Hopper (4 nodes) and Ant (9 nodes), two envs each, updates of 128 steps."""
    args = dict(
        env="Hopper+Ant", method="turret", total_timesteps=4 * 128, num_envs=4, seed=5,
        checkpoint_every=2, jumpstart_episodes=0,
        ppo=PPOConfig(steps_per_update=128, num_minibatches=2, update_epochs=2),
    )  # fmt: skip
    args.update(kw)
    return RunConfig(run_dir=run_dir, **args)


def metric_rows(run_dir) -> list[dict[str, str]]:
    with open(f"{run_dir}/metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def hopper_ant() -> RobotSet:
    return RobotSet.build(("Hopper", "Ant"))


def test_a_set_is_named_by_plus_or_by_name_and_bad_sets_are_refused():
    assert robot_names("Hopper+Ant") == ("Hopper", "Ant")
    assert robot_names("Hopper") is None
    assert robot_names("universal") == ROBOT_SETS["universal"]
    for bad, why in [("Hopper+", "empty name"), ("Ant+Ant", "twice")]:
        with pytest.raises(ConfigError, match=why):
            robot_names(bad)


def test_the_universal_set_holds_out_walker_humanoid_and_the_centipedes():
    held_out = ("Walker2d", "Humanoid", "Centipede", "Planar-2")
    assert not any(n.startswith(held_out) for n in ROBOT_SETS["universal"])


def test_layout_and_masks_by_hand(hopper_ant):
    assert (hopper_ant.max_nodes, hopper_ant.max_actions) == (9, 8)
    assert hopper_ant.obs_shape == (10, hopper_ant.feature_dim)
    mask = hopper_ant.node_mask()
    assert mask[0].tolist() == [True] * 4 + [False] * 5 and mask[1].all()
    assert hopper_ant.action_mask()[0].tolist() == [True] * 3 + [False] * 5
    adj = hopper_ant.adjacency()
    assert not adj[0, 4:].any() and not adj[0, :, 4:].any()
    assert (adj[0, :4, :4] == hopper_ant.morphologies[0].adjacency()).all()
    assert hopper_ant.env_robots(6).tolist() == [0, 0, 0, 1, 1, 1]
    with pytest.raises(ConfigError, match="multiple of 2"):
        hopper_ant.env_robots(5)


def test_a_padded_robot_steps_exactly_as_the_robot(hopper_ant):
    padded = PaddedRobot(make("Hopper"), 0, hopper_ant)
    plain = make("Hopper")
    obs, _ = padded.reset(seed=3)
    ref, _ = plain.reset(seed=3)
    actions = np.random.default_rng(0).uniform(-1, 1, (20, hopper_ant.max_actions))
    for a in actions:
        assert obs.shape == (10, hopper_ant.feature_dim)
        np.testing.assert_array_equal(obs[:4], ref)
        assert not obs[4:9].any() and obs[9, 0] == 0 and not obs[9, 1:].any()
        obs, reward, term, trunc, _ = padded.step(a)
        ref, ref_reward, *_ = plain.step(a[:3])  # the padded actions reach nothing
        assert reward == ref_reward
        if term or trunc:
            break
    assert padded.action_space.shape == (8,)
    np.testing.assert_array_equal(padded.action_space.low[:3], plain.action_space.low)


def _batch_and_policy(seed: int = 0):
    cfg = tiny("unused")
    envs = make_vec_env(cfg, get_method("turret"))
    obs = torch.from_numpy(envs.reset().copy())
    torch.manual_seed(seed)
    policy = get_method("turret").factory(env_info_of(envs, cfg.env), LOCAL)
    policy.update_obs_normalizer(obs)
    with torch.no_grad():
        policy.log_std.copy_(torch.randn_like(policy.log_std) * 0.3)
    return envs, obs, policy


def test_each_sample_of_a_batch_is_its_robots_own_policy():
    envs, obs, policy = _batch_and_policy()
    assert isinstance(policy, MultiRobotPolicy)
    assert envs.env_robots.tolist() == [0, 0, 1, 1]
    assert obs[:, -1, 0].tolist() == [0, 0, 1, 1]
    actions = torch.randn(4, 8)
    log_prob, entropy, value = policy.evaluate_actions(obs, actions)
    dist = policy.distribution(obs)
    torch.testing.assert_close(dist.log_prob(actions).sum(-1), log_prob)
    torch.testing.assert_close(dist.entropy().sum(-1), entropy)
    torch.testing.assert_close(policy.value(obs), value)
    for k, m in enumerate(envs.robots.morphologies):
        own = policy.for_morphology(m)  # a plain TurretPolicy of that robot alone
        rows = envs.env_robots == k
        raw = obs[rows, : m.num_nodes]
        a = actions[rows, : m.num_actuators]
        ref = own.distribution(raw)
        torch.testing.assert_close(dist.mean[rows, : m.num_actuators], ref.mean)
        torch.testing.assert_close(log_prob[rows], ref.log_prob(a).sum(-1))
        torch.testing.assert_close(entropy[rows], ref.entropy().sum(-1))
        torch.testing.assert_close(value[rows], own.value(raw))
        assert not dist.mean[rows, m.num_actuators :].any()
    # What a padded action is changes nothing.
    moved = actions.clone()
    moved[:2, 3:] += 5.0
    torch.testing.assert_close(policy.evaluate_actions(obs, moved)[0], log_prob)


def test_the_shared_normaliser_counts_the_real_nodes_only(hopper_ant):
    # Hopper's 4 nodes read 1 in every slot, Ant's 9 read 3; padding and header are ignored.
    policy = MultiRobotPolicy(hopper_ant, LOCAL)
    obs = torch.zeros(3, 10, hopper_ant.feature_dim)
    obs[0, :4], obs[0, -1, 0] = 1.0, 0  # a Hopper sample
    obs[1:, :9], obs[1:, -1, 0] = 3.0, 1  # two Ant samples
    policy.update_obs_normalizer(obs)
    n = 4 + 2 * 9
    mean = (4 * 1.0 + 18 * 3.0) / n
    var = (4 * (1 - mean) ** 2 + 18 * (3 - mean) ** 2) / n
    prior = 1e-4  # RunningNorm's initial count, mean 0 and variance 1
    total = prior + n
    expected_mean = mean * n / total
    expected_var = (prior + var * n + mean**2 * prior * n / total) / total
    norm = policy.obs_normalizer
    assert norm.count.item() == pytest.approx(total)
    np.testing.assert_allclose(norm.mean.numpy(), expected_mean, rtol=1e-12)
    np.testing.assert_allclose(norm.var.numpy(), expected_var, rtol=1e-12)


def test_a_run_logs_each_robot_saves_loads_and_resumes_exactly(tmp_path):
    full = train(tiny(tmp_path / "full", total_timesteps=6 * 128), LOCAL)
    rows = metric_rows(tmp_path / "full")
    for row in rows:
        counts = [int(row[f"robots/{r}/episodes"]) for r in ("Hopper", "Ant")]
        assert sum(counts) == int(row["charts/episodes"])
        per = [float(row[f"robots/{r}/episodic_return"]) for r in ("Hopper", "Ant")]
        ended = [p for p, c in zip(per, counts, strict=True) if c]
        if ended:  # a set's return is its robots' mean
            assert float(row["charts/episodic_return"]) == pytest.approx(np.mean(ended))

    class KilledError(Exception):
        pass

    def die_at_update_3(row):
        if row["update"] == 3:
            raise KilledError

    cfg = tiny(tmp_path / "killed", total_timesteps=6 * 128)
    with pytest.raises(KilledError):
        train(cfg, LOCAL, callback=die_at_update_3)
    assert RunDir(tmp_path / "killed").latest_checkpoint().name == "update_000002"
    train(dataclasses.replace(cfg, resume=True), LOCAL)
    assert metric_rows(tmp_path / "killed") == rows

    # The report gives each robot's final return, as a hand computation over the CSV does.
    from turret.analysis.metrics import final_return, read_curve
    from turret.analysis.report import write_report

    (tmp_path / "grid" / "Hopper+Ant").mkdir(parents=True)
    (tmp_path / "full").rename(tmp_path / "grid" / "Hopper+Ant" / "turret__s5")
    report = write_report(tmp_path / "grid")
    summary = json.loads((report.parent / "summary.json").read_text())
    finals = summary["Hopper+Ant"]["methods"]["turret"]["robots_final"]
    run = tmp_path / "grid" / "Hopper+Ant" / "turret__s5"
    for name in ("Hopper", "Ant"):
        steps, values = read_curve(run, f"robots/{name}/episodic_return")
        assert finals[name][0] == pytest.approx(final_return(steps, values))
    assert "Each robot of a set" in report.read_text()

    loaded, meta = load_policy(run)
    assert isinstance(loaded, MultiRobotPolicy) and meta["env"]["robots"]["names"] == [
        "Hopper",
        "Ant",
    ]
    obs = torch.from_numpy(make_vec_env(tiny("x"), get_method("turret")).reset().copy())
    torch.testing.assert_close(loaded.distribution(obs).mean, full.policy.distribution(obs).mean)


def test_a_set_policy_starts_one_robot_with_its_std_or_the_sets_mean(hopper_ant):
    policy = MultiRobotPolicy(hopper_ant, LOCAL)
    with torch.no_grad():
        policy.log_std.copy_(torch.arange(16.0).reshape(2, 8))
    hopper, walker = hopper_ant.morphologies[0], make("Walker2d").unwrapped.morphology
    assert policy.log_std_for(hopper).tolist() == [0.0, 1.0, 2.0]
    real = [0.0, 1.0, 2.0, *range(8, 16)]
    target = TurretPolicy(walker, walker.num_actuators, LOCAL)
    report = initialise_from(target, policy)
    assert not report["fresh"]
    assert target.log_std.tolist() == pytest.approx([np.mean(real)] * 6)
    # Every weight but the std carried over: the same actions' means on Walker2d.
    obs = torch.randn(2, walker.num_nodes, walker.feature_dim)
    other = policy.for_morphology(walker)
    torch.testing.assert_close(target.action_mean(obs), other.action_mean(obs))


def test_a_set_needs_the_turret_method_and_a_per_joint_decoder(tmp_path, hopper_ant):
    with pytest.raises(ConfigError, match="--method turret"):
        train(tiny(tmp_path / "ppo", method="ppo"))
    with pytest.raises(ConfigError, match="per-joint action decoder"):
        MultiRobotPolicy(hopper_ant, StructuredConfig(action_decoder="global"))
    with pytest.raises(ConfigError, match="mask padded nodes"):
        MultiRobotPolicy(hopper_ant, dataclasses.replace(LOCAL, readout_mask=False))


def test_repeated_env_flags_name_one_set():
    argv = ["--env", "Hopper", "--seed", "2", "--env=Ant", "--env", "Planar-3"]
    assert join_repeated(argv, "--env", "+") == ["--env", "Hopper+Ant+Planar-3", "--seed", "2"]
    assert join_repeated(["--env", "Hopper"], "--env", "+") == ["--env", "Hopper"]


def test_the_cli_trains_one_policy_on_two_robots(tmp_path):
    from turret.cli import main

    out = tmp_path / "run"
    main([
        "train", "--method", "turret", "--env", "Hopper", "--env", "Ant", "--out", str(out),
        "--total-timesteps", "128", "--num-envs", "4", "--jumpstart-episodes", "1",
        "--model.action-decoder", "per_joint_local", "--ppo.steps-per-update", "128",
        "--ppo.num-minibatches", "2", "--ppo.update-epochs", "1",
    ])  # fmt: skip
    assert json.loads((out / "config.json").read_text())["run"]["env"] == "Hopper+Ant"
    jump = json.loads((out / "jumpstart.json").read_text())
    assert set(jump["robots"]) == {"Hopper", "Ant"}
    assert jump["mean"] == pytest.approx(np.mean([r["mean"] for r in jump["robots"].values()]))


def test_a_set_policy_is_a_transfer_source_for_a_robot_outside_the_set(tmp_path):
    from turret.api import transfer

    source = train(tiny(tmp_path / "set", total_timesteps=128), LOCAL).policy
    run = transfer(
        "Walker2d", [str(tmp_path / "set")], preset="multi", run_dir=tmp_path / "walker",
        total_timesteps=128, num_envs=2, jumpstart_episodes=0,
        ppo=dict(steps_per_update=128, num_minibatches=2, update_epochs=1),
    )  # fmt: skip
    report = json.loads((run.path / "init_from.json").read_text())
    assert report["source"] == str(tmp_path / "set") and not report["fresh"]
    assert report["log_std"].startswith("the source's std for this robot")
    start = source.log_std_for(make("Walker2d").unwrapped.morphology)  # the set's mean
    assert start.shape == (6,) and (start == start[0]).all()
    # then x0.6, as for a start from any other robot's source
    assert report["std_scale"] == f"x0.6: mean std {0.6 * float(start.exp().mean()):.3f}"
    # Its noise control on Walker2d: an untrained network with its normaliser and its std
    from turret.experiments.controls import save_untrained

    save_untrained(
        "Walker2d", tmp_path / "noise", LOCAL, normaliser_from=str(tmp_path / "set"),
        log_std_from=str(tmp_path / "set"),
    )  # fmt: skip
    noise, _ = load_policy(tmp_path / "noise")
    torch.testing.assert_close(noise.log_std.detach(), start)
    torch.testing.assert_close(noise.obs_normalizer.mean, source.obs_normalizer.mean)


def test_a_set_run_exports_to_the_zoo_with_each_robots_evaluation(tmp_path, monkeypatch):
    import turret.experiments.zoo as zoo
    from turret.experiments.zoo_card import card_markdown

    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path / "zoo")
    train(tiny(tmp_path / "set", total_timesteps=128), LOCAL)
    zoo.export_run(tmp_path / "set", "both")
    ev = zoo.evaluate_entry("both", episodes=2)
    assert set(ev["robots"]) == {"Hopper", "Ant"} and "deterministic" not in ev
    from turret.api import load

    agent = load(tmp_path / "zoo" / "both", env="Ant")  # what `turret eval --env Ant` runs
    env = agent.make_env()
    obs, _ = env.reset(seed=zoo.EVAL_SEED)
    done, ret = False, 0.0
    while not done:
        obs, r, term, trunc, _ = env.step(agent.predict(obs)[0])
        ret, done = ret + r, term or trunc
    assert ev["robots"]["Ant"]["deterministic"]["returns"][0] == round(ret, 2)
    entry = {**json.loads((tmp_path / "zoo" / "both" / "zoo.json").read_text()), "eval": ev}
    assert entry["robots"] == ["Hopper", "Ant"]
    entry["drives"] = zoo.robots_driven("both")
    assert entry["drives"][:2] == ["Hopper", "Ant"] and "Walker2d" in entry["drives"]
    card = card_markdown(entry)
    assert "for the robots Hopper, Ant at once" in card
    for robot in ("Hopper", "Ant"):
        r = ev["robots"][robot]["sampled"]
        assert f"| {robot} | sampled | {r['mean']:.1f} ± {r['std']:.1f} |" in card
