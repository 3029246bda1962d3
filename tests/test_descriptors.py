"""The descriptor node feature set: hand-computed values, the base set left bit for bit as
it was, versioned storage in ``model.json``, and clear errors across sets."""

from __future__ import annotations

import json
import math
import warnings

import mujoco
import numpy as np
import pytest
import torch

import turret
from turret.algos.loading import load_policy
from turret.algos.policy import EnvInfo
from turret.envs.features import (
    DESCRIPTOR_DIM,
    DESCRIPTOR_SLOTS,
    FEATURE_DIM,
    FEATURE_SETS,
    FEATURE_SLOTS,
    feature_dim,
    feature_set_mismatch,
)
from turret.envs.morphology import Morphology
from turret.envs.registry import constructor_arguments
from turret.errors import CheckpointError, ConfigError
from turret.nn.structured import StructuredConfig, make_turret_policy
from turret.persist.checkpoint import policy_meta, save_policy

# A root body turned 90 deg about z on a free joint, then two capsules: the upper arm (turned
# another 90 deg about z in the root's frame) on a shoulder hinge, the forearm on an elbow
# hinge set 0.05 into its body. Masses, gears, control and force ranges are round numbers.
TWO_JOINT_ARM = """<mujoco>
  <compiler angle="degree" inertiafromgeom="true"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="base" pos="0 0 1" euler="0 0 90">
      <freejoint/>
      <geom type="sphere" size="0.1" mass="2"/>
      <body name="upper" pos="0.2 0 0" euler="0 0 90">
        <joint name="shoulder" type="hinge" axis="0 1 0" range="-30 30"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.05" mass="1"/>
        <body name="lower" pos="0.4 0 0">
          <joint name="elbow" type="hinge" pos="0.05 0 0" axis="1 0 0"/>
          <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.04" mass="0.5"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="50" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="elbow" gear="20" ctrllimited="true" ctrlrange="-0.5 0.5"
           forcelimited="true" forcerange="-0.3 0.3"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def _arm(tmp_path, **kwargs):
    path = tmp_path / "arm.xml"
    path.write_text(TWO_JOINT_ARM)
    return turret.make(str(path), **kwargs)


def test_descriptors_of_a_two_joint_arm_by_hand(tmp_path):
    env = _arm(tmp_path, features="descriptors")
    obs, _ = env.reset(seed=0)
    for _ in range(3):  # static slots: the state must not move them
        obs, *_ = env.step(env.action_space.sample())
    assert obs.shape == (3, DESCRIPTOR_DIM) and obs.dtype == np.float32
    # In the root's frame the shoulder sits at (0.2, 0, 0); the upper arm's frame is turned
    # 90 deg about z (x -> y, y -> -x), so the arm points along +y, the elbow's anchor is
    # (0.2, 0.4 + 0.05, 0), the shoulder's y axis turns into -x and the elbow's x into +y.
    shoulder, elbow = np.array([0.2, 0, 0]), np.array([0.2, 0.45, 0])
    size = math.hypot(0.2, 0.45)  # the farther anchor
    mass = 2 + 1 + 0.5
    # reach: capsule centre's distance from the anchor + (half-length + radius)
    reach = [0.2 + (0.2 + 0.05), 0.1 + (0.15 + 0.04)]
    torque = [50 * 1.0, 20 * min(0.5, 0.3)]  # gear x the largest force, capped by forcerange
    expected = {
        "joint_anchor": [shoulder / size, elbow / size],
        "joint_axis_root": [[-1, 0, 0], [0, 1, 0]],
        "joint_depth": [[0.5], [1.0]],
        "limb_length": [[reach[0] / size], [reach[1] / size]],
        "limb_mass": [[1 / mass], [0.5 / mass]],
        "subtree_mass": [[1.5 / mass], [0.5 / mass]],
        "joint_torque": [[0.5], [0.06]],
        "joint_strength": [[math.log10(t / (mass * 9.81 * size))] for t in torque],
    }
    s = DESCRIPTOR_SLOTS
    for name, value in expected.items():
        np.testing.assert_allclose(obs[1:, s[name]], value, atol=1e-6, err_msg=name)
        assert (obs[0, s[name]] == 0).all(), name
    np.testing.assert_allclose(obs[0, s["robot_mass"]], [math.log10(mass)], atol=1e-6)
    np.testing.assert_allclose(obs[0, s["robot_size"]], [size], atol=1e-6)
    assert (obs[1:, s["robot_mass"]] == 0).all() and (obs[1:, s["robot_size"]] == 0).all()
    # the base columns of the descriptor set are the base set's
    np.testing.assert_allclose(obs[1:, s["joint_range"]][0], np.deg2rad([-30, 30]), atol=1e-6)
    np.testing.assert_allclose(obs[1:, s["joint_gear"]][:, 0], [0.5, 0.2], atol=1e-7)


def test_descriptor_slots_extend_the_base_table_and_cover_the_width():
    assert {k: DESCRIPTOR_SLOTS[k] for k in FEATURE_SLOTS} == FEATURE_SLOTS
    cols = sorted(i for sl in DESCRIPTOR_SLOTS.values() for i in range(sl.start, sl.stop))
    assert cols == list(range(DESCRIPTOR_DIM)) and FEATURE_DIM == 33
    assert [feature_dim(name) for name in FEATURE_SETS] == [FEATURE_DIM, DESCRIPTOR_DIM]


def _base_features_before_sets(model, data, m) -> np.ndarray:
    """The base set's ``NodeFeatures`` as written before feature sets existed (frozen)."""
    s = FEATURE_SLOTS
    x = np.zeros((m.num_nodes, 33), dtype=np.float32)
    x[0, s["is_root"]] = 1.0
    x[1:, s["is_joint"]] = 1.0
    limited = model.jnt_limited[m.joint_ids].astype(bool)
    x[1:, s["joint_range"]] = model.jnt_range[m.joint_ids] * limited[:, None]
    x[1:, s["joint_gear"]] = model.actuator_gear[:, :1] / 100.0
    r = m.root_body
    x[0, s["root_height"]] = data.xpos[r, 2]
    x[0, s["root_quat"]] = data.xquat[r]
    x[0, s["root_linvel"]] = data.cvel[r, 3:]
    x[0, s["root_angvel"]] = data.cvel[r, :3]
    x[0, s["root_cfrc_ext"]] = np.clip(data.cfrc_ext[r], -1.0, 1.0)
    x[1:, s["joint_pos"].start] = data.qpos[model.jnt_qposadr[m.joint_ids]]
    x[1:, s["joint_vel"].start] = data.qvel[model.jnt_dofadr[m.joint_ids]]
    x[1:, s["joint_cfrc_ext"]] = np.clip(data.cfrc_ext[m.joint_bodies], -1.0, 1.0)
    x[1:, s["joint_axis"]] = data.xaxis[m.joint_ids]
    return x


@pytest.mark.parametrize("env_id", ["Centipede-4", "Hopper"])
def test_the_base_set_is_unchanged_bit_for_bit(env_id):
    base, desc = turret.make(env_id), turret.make(env_id, features="descriptors")
    assert base.unwrapped.morphology.features == "base"  # the default
    rng = np.random.default_rng(0)
    obs, _ = base.reset(seed=3)
    obs_d, _ = desc.reset(seed=3)
    for _ in range(10):
        u = base.unwrapped
        ref = _base_features_before_sets(u.model, u.data, u.morphology)
        assert obs.dtype == np.float32 and obs.shape == ref.shape
        assert np.array_equal(obs, ref) and np.array_equal(obs_d[:, :FEATURE_DIM], obs)
        action = rng.uniform(-1, 1, base.action_space.shape)
        obs, *_ = base.step(action)
        obs_d, *_ = desc.step(action)


@pytest.mark.parametrize("env_id", ["Centipede-4", "Planar-2"])
def test_a_20_step_episode_with_descriptors_is_finite(env_id):
    env = turret.make(env_id, features="descriptors")
    m = env.unwrapped.morphology
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (m.num_nodes, DESCRIPTOR_DIM) == obs.shape
    for _ in range(20):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.shape == (m.num_nodes, DESCRIPTOR_DIM) and np.isfinite(obs).all()
        if terminated or truncated:
            obs, _ = env.reset()
    assert m.features == "descriptors" and m.feature_dim == DESCRIPTOR_DIM


def test_flat_observations_do_not_depend_on_the_set():
    a, b = (
        turret.make("Planar-2", obs_mode="flat"),
        turret.make("Planar-2", obs_mode="flat", features="descriptors"),
    )
    assert np.array_equal(a.reset(seed=1)[0], b.reset(seed=1)[0])


@pytest.mark.parametrize("env_id", ["Centipede-4", "Hopper", "Planar-2"])
def test_an_unknown_feature_set_is_refused_with_the_known_ones(env_id):
    with pytest.raises(ConfigError, match="unknown node feature set 'descriptor'") as err:
        turret.make(env_id, features="descriptor")
    message = str(err.value)
    assert "Did you mean 'descriptors'?" in message and "'base' (F = 33)" in message


def test_every_turret_robot_takes_the_features_argument():
    for env_id in ("Hopper", "Planar-2", "Centipede-4"):
        assert "features" in constructor_arguments(env_id)


# ------------------------------------------------------------------ stored policies
def _info(env_id: str, **kwargs) -> EnvInfo:
    m = turret.make(env_id, **kwargs).unwrapped.morphology
    return EnvInfo(env_id, (m.num_nodes, m.feature_dim), m.num_actuators, m, dict(kwargs))


def _save(run_dir, env_id: str, **kwargs):
    torch.manual_seed(0)
    info = _info(env_id, **kwargs)
    policy = make_turret_policy(info, StructuredConfig())
    save_policy(run_dir / "model", policy, policy_meta("turret", StructuredConfig(), info, "graph"))
    return policy


def test_a_policy_saved_with_descriptors_reloads_with_them(tmp_path):
    saved = _save(tmp_path, "Centipede-4", features="descriptors")
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["env"]["morphology"]["features"] == "descriptors"
    assert meta["env"]["morphology"]["feature_dim"] == DESCRIPTOR_DIM
    assert meta["env"]["env_kwargs"] == {"features": "descriptors"}
    policy, _ = load_policy(tmp_path)
    assert policy.morphology.features == "descriptors"
    obs = torch.randn(2, 11, DESCRIPTOR_DIM)
    with torch.no_grad():
        assert torch.equal(policy.distribution(obs).mean, saved.distribution(obs).mean)
    agent = turret.load(tmp_path)  # rebuilds the env with the recorded set
    env = agent.make_env()
    assert env.unwrapped.morphology.features == "descriptors"
    action, _ = agent.predict(env.reset(seed=0)[0])
    assert action.shape == (10,) and np.isfinite(action).all()


def test_a_model_json_without_the_key_is_the_base_set(tmp_path):
    _save(tmp_path, "Centipede-4")
    path = tmp_path / "model.json"
    meta = json.loads(path.read_text())
    del meta["env"]["morphology"]["features"]  # as written before feature sets existed
    path.write_text(json.dumps(meta))
    policy, _ = load_policy(tmp_path)
    assert policy.morphology.features == "base" and policy.morphology.feature_dim == 33
    stored = meta["env"]["morphology"]
    assert Morphology.from_dict(stored).features == "base"
    with pytest.raises(CheckpointError, match="feature set 'descriptors' has 47"):
        Morphology.from_dict({**stored, "features": "descriptors"})  # width 33 stored
    with pytest.raises(CheckpointError, match="'v9', which this turret version does not know"):
        Morphology.from_dict({**stored, "features": "v9"})


def test_a_policy_does_not_read_another_feature_set(tmp_path):
    _save(tmp_path, "Centipede-4", features="descriptors")
    # another robot is made with the policy's set unless told otherwise
    agent = turret.load(tmp_path, env="Centipede-6")
    assert agent.obs_shape == (17, DESCRIPTOR_DIM)
    with pytest.raises(ConfigError, match=r"trained on node feature set 'descriptors'.*'base'"):
        turret.load(tmp_path, env_kwargs={})
    policy, _ = load_policy(tmp_path)
    base = turret.make("Centipede-6").unwrapped.morphology
    with pytest.raises(ConfigError, match="reads node feature set 'descriptors'") as err:
        policy.for_morphology(base)  # a zero-shot evaluation
    assert '--env-kwargs \'{"features": "descriptors"}\'' in str(err.value)
    fresh = make_turret_policy(_info("Centipede-6"), StructuredConfig())
    with pytest.raises(CheckpointError, match="cannot initialise from this policy"):
        fresh.initialise_from(policy)  # --init-from


def test_the_mismatch_message_names_both_sets_and_the_fix():
    a = turret.make("Centipede-4", features="descriptors").unwrapped.morphology
    b = turret.make("Centipede-6").unwrapped.morphology
    assert feature_set_mismatch(a, a) is None
    text = feature_set_mismatch(a, b)
    assert "'descriptors' (F = 47)" in text and "'base' (F = 33)" in text
    assert "features='descriptors'" in text


def test_cli_training_with_descriptors_records_the_set(tmp_path):
    from turret.cli import main

    run = tmp_path / "run"
    main(["train", "--env", "Planar-2", "--method", "turret", "--total-timesteps", "128",
          "--num-envs", "2", "--ppo.steps-per-update", "128", "--ppo.num-minibatches", "2",
          "--ppo.update-epochs", "1", "--run-dir", str(run),
          "--env-kwargs", '{"features": "descriptors"}'])  # fmt: skip
    meta = json.loads((run / "model.json").read_text())
    assert meta["env"]["morphology"]["features"] == "descriptors"
    assert meta["env"]["obs_shape"] == [7, DESCRIPTOR_DIM]
    policy, _ = load_policy(run)
    assert policy.morphology.features == "descriptors"


def test_descriptors_cost_nothing_per_step():
    # the descriptor set fills only its template; the per-step gathers are the base set's
    env = turret.make("Centipede-4", features="descriptors").unwrapped
    template = env._features._template
    data = mujoco.MjData(env.model)
    mujoco.mj_forward(env.model, data)
    x = env._features(data)
    assert np.array_equal(x[:, FEATURE_DIM:], template[:, FEATURE_DIM:])


def test_a_source_of_another_feature_set_is_refused_by_the_transfer_naming_both_sets():
    from turret.transfer.sources import check_compatible

    def policy(features: str):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = turret.make("Centipede-4", features=features).unwrapped.morphology
        info = EnvInfo("Centipede-4", (m.num_nodes, m.feature_dim), m.num_actuators, m)
        return make_turret_policy(info, StructuredConfig(hidden=8, s_emb_dim=8))

    base, described = policy("base"), policy("descriptors")
    check_compatible(base, policy("base"), "same")  # the same set: no complaint
    with pytest.raises(
        CheckpointError, match=r"set 'base' \(F = 33\).*'descriptors' \(F = 47\).*features"
    ):
        check_compatible(described, base, "old")
