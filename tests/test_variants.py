"""Body variants: generated planar robots and quadrupeds, their names and their graphs."""

from __future__ import annotations

import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import turret
from turret.envs import registry, variants
from turret.envs.morphology import FEATURE_SLOTS, extract_morphology
from turret.envs.variants import planar_xml, quadruped_xml
from turret.errors import UnknownEnvError

EPISODE_NAMES = [
    "Planar-1",
    "Planar-2",
    "Planar-3",
    "Planar-2-long",
    "Planar-3-short-weak",
    "Quadruped",
    "Quadruped-long-strong",
]
QUADRUPED_JOINTS = [
    f"{j}_{leg}"
    for leg in ("front_left", "front_right", "back_left", "back_right")
    for j in ("hip", "ankle")
]


def _model(name: str) -> mujoco.MjModel:
    return turret.make(name).unwrapped.model


def _geom_half_lengths(model: mujoco.MjModel, names: list[str]) -> np.ndarray:
    return np.array([model.geom(n).size[1] for n in names])


@pytest.mark.parametrize("legs", [1, 2, 3])
def test_planar_xml_compiles_with_the_stated_joints(legs):
    model = mujoco.MjModel.from_xml_string(planar_xml(legs))
    m = extract_morphology(model)
    expected = [f"{p}_{k}_joint" for k in range(legs) for p in ("thigh", "leg", "foot")]
    assert m.node_names == ("torso", *expected) and model.nu == 3 * legs
    # the root joints are slider x, slider z, hinge y, none of them actuated
    assert [model.joint(j).type for j in range(3)] == [
        mujoco.mjtJoint.mjJNT_SLIDE,
        mujoco.mjtJoint.mjJNT_SLIDE,
        mujoco.mjtJoint.mjJNT_HINGE,
    ]
    assert np.allclose(model.jnt_axis[:3], [[1, 0, 0], [0, 0, 1], [0, 1, 0]])


def test_quadruped_xml_compiles_with_the_stated_joints():
    model = mujoco.MjModel.from_xml_string(quadruped_xml())
    m = extract_morphology(model)
    assert m.node_names == ("torso", *QUADRUPED_JOINTS) and model.nu == 8
    assert model.joint(0).type == mujoco.mjtJoint.mjJNT_FREE
    # a hip on the torso, an ankle below each hip
    assert m.edges.tolist() == [[0, 1], [1, 2], [0, 3], [3, 4], [0, 5], [5, 6], [0, 7], [7, 8]]


def test_planar_2_graph_by_hand():
    m = turret.make("Planar-2").unwrapped.morphology
    assert m.node_names == (
        "torso",
        "thigh_0_joint",
        "leg_0_joint",
        "foot_0_joint",
        "thigh_1_joint",
        "leg_1_joint",
        "foot_1_joint",
    )
    # torso -> thigh -> leg -> foot, once per leg
    assert m.edges.tolist() == [[0, 1], [1, 2], [2, 3], [0, 4], [4, 5], [5, 6]]


def test_defaults_are_walker2d_and_ant_bodies():
    planar = _model("Planar-2")
    limbs = ["thigh_0_geom", "leg_0_geom", "foot_0_geom"]
    assert np.allclose(2 * _geom_half_lengths(planar, limbs), [0.45, 0.5, 0.2])
    assert (planar.actuator_gear[:, 0] == 100).all()
    # the feet start 0.1 above the floor, as Walker2d's do
    assert planar.body("torso").pos[2] == pytest.approx(0.2 + 0.45 + 0.5 + 0.1)
    quad = _model("Quadruped")
    assert (quad.actuator_gear[:, 0] == 150).all()
    shins = _geom_half_lengths(quad, ["front_left_shin_geom"])
    assert 2 * shins[0] == pytest.approx(0.4 * np.sqrt(2))


@pytest.mark.parametrize(
    ("base", "modified", "factor"),
    [("Planar-2", "Planar-2-long", 1.3), ("Planar-3", "Planar-3-short", 0.75)],
)
def test_length_modifier_scales_every_planar_limb_and_nothing_else(base, modified, factor):
    a, b = _model(base), _model(modified)
    limbs = [f"{p}_{k}_geom" for k in range(a.nu // 3) for p in ("thigh", "leg", "foot")]
    ratio = _geom_half_lengths(b, limbs) / _geom_half_lengths(a, limbs)
    assert np.allclose(ratio, factor)
    rigid = ["torso_geom", "hip_bar_geom"]
    assert np.allclose(_geom_half_lengths(a, rigid), _geom_half_lengths(b, rigid))
    assert np.array_equal(a.actuator_gear, b.actuator_gear)
    assert np.array_equal(a.geom_size[:, 0], b.geom_size[:, 0])  # radii unchanged
    assert np.array_equal(a.jnt_range, b.jnt_range)


def test_length_modifier_scales_quadruped_thighs_and_shins():
    a, b = _model("Quadruped"), _model("Quadruped-long")
    legs = ("front_left", "front_right", "back_left", "back_right")
    limbs = [f"{leg}_{part}_geom" for leg in legs for part in ("thigh", "shin")]
    assert np.allclose(_geom_half_lengths(b, limbs) / _geom_half_lengths(a, limbs), 1.3)
    mounts = [f"{leg}_mount_geom" for leg in legs]
    assert np.allclose(_geom_half_lengths(a, mounts), _geom_half_lengths(b, mounts))
    assert np.array_equal(a.actuator_gear, b.actuator_gear)


@pytest.mark.parametrize(
    ("base", "modified", "factor"),
    [
        ("Planar-2", "Planar-2-weak", 0.5),
        ("Planar-1-long", "Planar-1-long-strong", 1.5),
        ("Quadruped", "Quadruped-weak", 0.5),
        ("Quadruped-short", "Quadruped-short-strong", 1.5),
    ],
)
def test_gear_modifier_scales_every_motor_and_nothing_else(base, modified, factor):
    a, b = _model(base), _model(modified)
    assert np.allclose(b.actuator_gear[:, 0], factor * a.actuator_gear[:, 0])
    assert np.array_equal(a.geom_size, b.geom_size) and np.array_equal(a.body_mass, b.body_mass)
    # the gear node feature follows the model's gear
    env = turret.make(modified)
    obs, _ = env.reset(seed=0)
    assert np.allclose(obs[1:, FEATURE_SLOTS["joint_gear"]][:, 0], b.actuator_gear[:, 0] / 100)


@pytest.mark.parametrize("legs", [2, 3])
def test_legs_of_a_planar_robot_differ_in_anchor_and_features(legs):
    env = turret.make(f"Planar-{legs}", reset_noise_scale=0.0).unwrapped
    obs, _ = env.reset(seed=0)
    hips = [env.morphology.node_names.index(f"thigh_{k}_joint") for k in range(legs)]
    hip_x = env.data.xanchor[env.morphology.joint_ids[np.array(hips) - 1], 0]
    assert np.allclose(np.diff(hip_x), variants.HIP_SPACING)
    # standing still with the feet on the floor, the feet's contact torques differ
    for _ in range(20):
        obs, *_ = env.step(np.zeros(env.model.nu))
    feet = [env.morphology.node_names.index(f"foot_{k}_joint") for k in range(legs)]
    rows = obs[feet]
    for i in range(legs):
        for j in range(i + 1, legs):
            assert not np.allclose(rows[i], rows[j])


@pytest.mark.parametrize("name", EPISODE_NAMES)
def test_short_random_episode_is_finite(name):
    env = turret.make(name)
    m = env.unwrapped.morphology
    obs, _ = env.reset(seed=0)
    assert obs.shape == (m.num_nodes, m.feature_dim) and np.isfinite(obs).all()
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert np.isfinite(obs).all() and np.isfinite(r)
        assert r == pytest.approx(sum(v for k, v in info.items() if k.startswith("reward_")))
        if term or trunc:
            obs, _ = env.reset()


@pytest.mark.parametrize("obs_mode", ["graph", "flat"])
@pytest.mark.parametrize("name", ["Planar-2", "Quadruped"])
def test_check_env(name, obs_mode):
    env = turret.make(name, obs_mode=obs_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an unbounded Box, as every MuJoCo env has
        check_env(env.unwrapped, skip_render_check=True)
    assert env.spec.max_episode_steps == 1000


def test_planar_flat_observation_keeps_the_height():
    env = turret.make("Planar-2", obs_mode="flat").unwrapped
    obs, _ = env.reset(seed=0)
    assert obs[0] == env.data.qpos[1]  # rootz, as in Hopper and Walker2d
    assert obs.shape == env.observation_space.shape


def test_reward_weights_by_hand():
    planar = turret.make("Planar-2").unwrapped
    planar.reset(seed=0)
    _, _, _, _, info = planar.step(np.full(6, 0.5))
    assert info["reward_ctrl"] == pytest.approx(-1e-3 * 6 * 0.25)
    assert info["reward_contact"] == 0.0 and planar.dt == pytest.approx(0.008)
    quad = turret.make("Quadruped").unwrapped
    quad.reset(seed=0)
    _, _, _, _, info = quad.step(np.full(8, 0.5))
    assert info["reward_ctrl"] == pytest.approx(-0.5 * 8 * 0.25)
    contact = 5e-4 * np.square(np.clip(quad.data.cfrc_ext, -1, 1)).sum()
    assert info["reward_contact"] == pytest.approx(-contact) and quad.dt == pytest.approx(0.05)


@pytest.mark.parametrize(
    ("name", "qpos_index", "value", "reason"),
    [
        ("Planar-2", 2, 1.2, "root_angle"),  # Walker2d: pitch in (-1, 1)
        ("Planar-2", 1, 0.7, "root_height"),  # below 0.64 x 1.25 = 0.8
        ("Planar-1", 2, 0.3, "root_angle"),  # Hopper: pitch in (-0.2, 0.2)
        ("Planar-1", 3, 150.0, "state_range"),  # Hopper: |qpos[2:]|, |qvel| < 100
        ("Quadruped", 2, 0.1, "root_height"),  # Ant: height in (0.2, 1.0)
    ],
)
def test_termination_rules(name, qpos_index, value, reason):
    env = turret.make(name).unwrapped
    env.reset(seed=0)
    qpos = env.init_qpos.copy()
    qpos[qpos_index] = value
    env.set_state(qpos, env.init_qvel)
    assert env.unhealthy_reason() == reason


def test_healthy_height_follows_the_body():
    short = turret.make("Planar-2-short").unwrapped
    h = 0.2 + 0.75 * (0.45 + 0.5) + 0.1
    assert short.healthy_z_range == pytest.approx((0.64 * h, 1.6 * h))
    assert turret.make("Planar-1").unwrapped.healthy_z_range == pytest.approx((0.7, np.inf))


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("Planar-4", "1, 2 or 3 legs"),
        ("Planar", "number of legs"),
        ("Planar-2-huge", "unknown modifier 'huge'"),
        ("Planar-2-weak-long", "'long' goes before 'weak'"),
        ("Quadruped-long-short", "at most one length modifier"),
        ("Quadruped-weak-weak", "at most one gear modifier"),
    ],
)
def test_bad_variant_names_raise_with_the_grammar(name, message):
    with pytest.raises(UnknownEnvError, match=message) as err:
        turret.make(name)
    assert registry.VARIANT_GRAMMAR in str(err.value)


def test_misspelt_variant_gets_a_suggestion():
    with pytest.raises(UnknownEnvError, match="Did you mean Planar-2") as err:
        turret.make("Planr-2")
    assert registry.VARIANT_GRAMMAR in str(err.value)


def test_names_resolve_and_register():
    assert registry.resolve("Planar-3-short-weak") == ("turret/Planar-3-short-weak-v0", {})
    assert registry.resolve("turret/Quadruped-v0") == ("turret/Quadruped-v0", {})
    names = registry.variant_names()
    assert len(names) == 4 * 3 * 3 and all(f"turret/{n}-v0" in gym.registry for n in names)
    env = gym.make("turret/Planar-2-long-v0")
    assert env.unwrapped.morphology.name == "Planar-2-long"
    # names do not shadow the existing robots
    assert not set(names) & {r for r, _ in registry.list_robots()}


def test_env_kwargs_override_the_named_body():
    env = turret.make("Planar-2", gear=150.0, healthy_angle_range=(-0.5, 0.5)).unwrapped
    assert (env.model.actuator_gear[:, 0] == 150).all()
    assert env.healthy_angle_range == (-0.5, 0.5)
    accepted = registry.constructor_arguments("Planar-2-long")
    assert {"legs", "thigh", "gear", "healthy_angle_range", "ctrl_cost_weight"} <= set(accepted)
    assert {"thigh", "shin", "gear"} <= set(registry.constructor_arguments("Quadruped"))


def test_list_robots_lists_the_families_on_request():
    rows = dict(registry.list_robots(variants=True))
    assert {"Planar-1", "Planar-2", "Planar-3", "Quadruped"} <= set(rows)
    assert all(registry.parse_variant(n) is not None for n, _ in registry.VARIANT_EXAMPLES)
    # the default rows stay the robots that zoo entries record as driven
    assert not any(registry.parse_variant(n) for n, _ in registry.list_robots())


def test_grammar_text_and_tables_agree():
    assert tuple(range(1, variants.MAX_PLANAR_LEGS + 1)) == registry.PLANAR_LEGS
    for mod, factor in {**registry.LENGTH_MODIFIERS, **registry.GEAR_MODIFIERS}.items():
        assert f"{mod} = {factor:g}x" in registry.VARIANT_GRAMMAR
