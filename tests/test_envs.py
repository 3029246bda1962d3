"""Robots as Gymnasium envs: API conformance, rewards, terminations, determinism."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import turret
from turret.envs.centipede import centipede_xml
from turret.errors import UnknownEnvError

CRAWLER = str(Path(__file__).parent / "assets" / "crawler.xml")
STANDARD = ["Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid"]
CENTIPEDES = ["Centipede-2", "Centipede-3", "Centipede-4", "Centipede-5", "Centipede-8"]
ALL_ROBOTS = [*CENTIPEDES, *STANDARD, CRAWLER]


@pytest.fixture(autouse=True)
def _quiet():
    # Humanoid's XML uses a compiler attribute that MuJoCo 4 deprecates (Gymnasium's file).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@pytest.mark.parametrize("obs_mode", ["graph", "flat"])
@pytest.mark.parametrize("env_id", ALL_ROBOTS)
def test_check_env(env_id, obs_mode):
    env = turret.make(env_id, obs_mode=obs_mode)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    if obs_mode == "graph":
        m = env.unwrapped.morphology
        assert obs.shape == (m.num_nodes, m.feature_dim) and obs.dtype == np.float32
    assert env.spec.max_episode_steps == 1000


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 7, 8, 12, 20])
def test_centipede_counts(n):
    model = mujoco.MjModel.from_xml_string(centipede_xml(n))
    torsos = [
        model.body(i).name for i in range(model.nbody) if model.body(i).name.startswith("torso_")
    ]
    assert len(torsos) == math.ceil(n / 2)
    legs = [
        model.body(i).name for i in range(model.nbody) if model.body(i).name.startswith("thigh_")
    ]
    assert len(legs) == n
    # 3n - 2 for even n (docs/spec.md §1); an odd n has one torso link per two legs too, so 3n - 1.
    assert model.nu == (3 * n - 2 if n % 2 == 0 else 3 * n - 1)
    assert model.nu == 2 * (math.ceil(n / 2) - 1) + 2 * n
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and model.opt.timestep == 0.01


def test_centipede_geometry_and_motors():
    model = mujoco.MjModel.from_xml_string(centipede_xml(4))
    t1 = model.body("torso_1")
    assert np.allclose(t1.pos, [0.5, 0, 0]) and np.allclose(model.body("torso_0").pos, [0, 0, 0.75])
    assert np.allclose(model.body("thigh_1_left").pos, [0, 0.28, 0])
    assert np.allclose(np.rad2deg(model.joint("ankle_0_left").range), [30, 100])
    assert np.allclose(np.rad2deg(model.joint("body_pitch_1").range), [-10, 30])
    assert np.allclose(model.joint("body_yaw_1").pos, [-0.25, 0, 0])
    gears = {model.actuator(a).name: model.actuator_gear[a, 0] for a in range(model.nu)}
    assert (
        gears["hip_0_left"] == 150 and gears["ankle_1_right"] == 150 and gears["body_yaw_1"] == 100
    )
    assert model.geom("torso_geom_0").size[0] == 0.25
    assert (model.dof_armature[6:] == 1).all() and (model.dof_damping[6:] == 1).all()


def _random_rollout(env, steps, seed):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append(obs)
        yield obs, r, term, trunc, info
        if term or trunc:
            obs, _ = env.reset()


@pytest.mark.parametrize("env_id", ["Centipede-4", "Centipede-5", CRAWLER, *STANDARD])
def test_reward_is_sum_of_info_terms(env_id):
    env = turret.make(env_id)
    for _, r, _, _, info in _random_rollout(env, 60, seed=1):
        terms = [v for k, v in info.items() if k.startswith("reward_")]
        assert len(terms) >= 2
        assert r == pytest.approx(sum(terms), abs=1e-9)


def test_centipede_reward_terms_by_hand():
    n = 6
    env = turret.make(f"Centipede-{n}").unwrapped
    env.reset(seed=0)
    d = env.data
    last = env.model.body(f"torso_{math.ceil(n / 2) - 1}").id
    x0 = d.xpos[last, 0]
    a = np.full(env.model.nu, 0.5)
    _, _, term, _, info = env.step(a)
    assert info["reward_forward"] == pytest.approx((d.xpos[last, 0] - x0) / 0.05)
    assert info["reward_ctrl"] == pytest.approx(-(2 / n) * 0.25 * env.model.nu)
    contact = (2e-3 / n) * np.square(np.clip(d.cfrc_ext, -1, 1)).sum()
    assert info["reward_contact"] == pytest.approx(-contact)
    assert info["reward_survive"] == (0.0 if term else 1.0)


def _centipede_state(env, **changes):
    qpos, qvel = env.init_qpos.copy(), env.init_qvel.copy()
    for k, v in changes.items():
        qpos[{"z": 2, "qw": 3, "qz": 6}[k]] = v
    return qpos, qvel


@pytest.mark.parametrize(
    ("state", "reason"),
    [
        ({"z": 0.2}, "torso_height"),
        ({"z": 1.5}, "torso_height"),
        # Yawing the root by 90 degrees puts torso_1 0.5 m sideways of torso_0.
        ({"qw": math.cos(math.pi / 4), "qz": math.sin(math.pi / 4)}, "torso_y_difference"),
    ],
)
def test_centipede_termination_rules(state, reason):
    env = turret.make("Centipede-4").unwrapped
    env.reset(seed=0)
    env.set_state(*_centipede_state(env, **state))
    assert env.unhealthy_reason() == reason
    _, _, term, _, info = env.step(np.zeros(env.model.nu))
    assert term and info["unhealthy_reason"] == reason and info["reward_survive"] == 0.0


def test_non_finite_state_terminates():
    env = turret.make("Centipede-4").unwrapped
    env.reset(seed=0)
    qpos, qvel = env.init_qpos.copy(), env.init_qvel.copy()
    qvel[8] = np.nan
    env.data.qpos[:], env.data.qvel[:] = qpos, qvel
    obs, _, term, _, info = env.step(np.zeros(env.model.nu))
    assert term and info["unhealthy_reason"] == "non_finite"
    assert np.isfinite(obs).all()


def test_healthy_state_does_not_terminate_and_reset_is_healthy():
    env = turret.make("Centipede-8").unwrapped
    for seed in range(10):
        env.reset(seed=seed)
        assert env.unhealthy_reason() is None
        # the reset noise is as specified: |qpos - qpos0| <= 0.1
        assert np.abs(env.data.qpos - env.init_qpos).max() <= 0.1 + 1e-12


def test_custom_mjcf_healthy_range_and_weights():
    env = turret.make(CRAWLER, healthy_z_range=(0.3, 1.0), healthy_reward=2.0, ctrl_cost_weight=0.5)
    u = env.unwrapped
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.ones(u.model.nu))
    assert info["reward_ctrl"] == pytest.approx(-0.5 * u.model.nu)
    assert info["reward_survive"] in (0.0, 2.0)
    qpos = u.init_qpos.copy()
    qpos[2] = 1.5  # above the range: a 0.05 s step cannot fall back into it
    u.set_state(qpos, u.init_qvel)
    _, _, term, _, info = env.step(np.zeros(u.model.nu))
    assert term and info["unhealthy_reason"] == "root_height"


@pytest.mark.parametrize("env_id", ["Centipede-5", "Hopper", "Ant", CRAWLER])
@pytest.mark.parametrize("obs_mode", ["graph", "flat"])
def test_same_seed_same_trajectory(env_id, obs_mode):
    runs = []
    for _ in range(2):
        env = turret.make(env_id, obs_mode=obs_mode)
        runs.append([(o.copy(), r, te) for o, r, te, _, _ in _random_rollout(env, 80, seed=7)])
    for (o1, r1, t1), (o2, r2, t2) in zip(*runs, strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and t1 == t2
    env = turret.make(env_id, obs_mode=obs_mode)
    other = [o for o, *_ in _random_rollout(env, 5, seed=8)]
    assert not np.array_equal(other[-1], runs[0][4][0])


@pytest.mark.parametrize("robot", STANDARD)
def test_standard_robots_match_gymnasium(robot):
    """Flat mode is Gymnasium's v5 env; graph mode changes only the observation."""
    ours_flat = turret.make(robot, obs_mode="flat")
    ours_graph = turret.make(robot, obs_mode="graph")
    ref = gym.make(f"{robot}-v5")
    o_ref, _ = ref.reset(seed=3)
    o_flat, _ = ours_flat.reset(seed=3)
    ours_graph.reset(seed=3)
    np.testing.assert_array_equal(o_ref, o_flat)
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-0.4, 0.4, ref.action_space.shape).astype(np.float32)
        o_ref, r_ref, te_ref, _, _ = ref.step(a)
        o_flat, r_flat, te_flat, _, _ = ours_flat.step(a)
        _, r_graph, te_graph, _, _ = ours_graph.step(a)
        np.testing.assert_array_equal(o_ref, o_flat)
        assert r_ref == r_flat == r_graph and te_ref == te_flat == te_graph
        if te_ref:
            break


def test_env_ids_and_registration():
    assert gym.make("turret/Centipede-8-v0").unwrapped.model.nu == 22
    assert gym.make("turret/Hopper-v0", obs_mode="flat").observation_space.shape == (11,)
    assert turret.make("Hopper-v5").unwrapped.morphology.num_nodes == 4
    assert turret.make("Centipede-44").unwrapped.model.nu == 130  # beyond the pre-registered ids
    with pytest.raises(UnknownEnvError, match="Did you mean Hopper"):
        turret.make("Hoper")
    with pytest.raises(UnknownEnvError, match="n >= 2"):
        turret.make("Centipede-1")
    names = [name for name, _ in turret.list_robots()]
    assert "Centipede-12" in names and "Humanoid" in names


def test_sb3_ppo_runs_on_turret_env():
    """stable-baselines3 is a real client of the env API (flat mode)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = turret.make("Centipede-4", obs_mode="flat")
    sb3_check_env(env)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (env.unwrapped.model.nu,)


def test_the_registrys_standard_names_are_the_standard_robots():
    """``import turret`` registers the Gymnasium robots by name without importing MuJoCo;
    the names must be those ``turret.envs.standard`` builds."""
    from turret.envs.registry import STANDARD_NAMES
    from turret.envs.standard import STANDARD_ROBOTS

    assert tuple(STANDARD_ROBOTS) == STANDARD_NAMES
