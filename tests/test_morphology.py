"""Morphology graphs and node features: invariants over every robot, and clear errors."""

from __future__ import annotations

import warnings
from collections import deque
from pathlib import Path

import mujoco
import numpy as np
import pytest

import turret
from turret.envs.locomotion import load_model
from turret.envs.morphology import FEATURE_DIM, FEATURE_SLOTS, extract_morphology
from turret.errors import MJCFNotFoundError, UnsupportedModelError

CRAWLER = str(Path(__file__).parent / "assets" / "crawler.xml")
ROBOTS = [
    "Centipede-2",
    "Centipede-3",
    "Centipede-6",
    "Hopper",
    "Walker2d",
    "HalfCheetah",
    "Ant",
    "Humanoid",
    CRAWLER,
]


def _make(env_id, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return turret.make(env_id, **kw)


@pytest.mark.parametrize("env_id", ROBOTS)
def test_graph_is_a_rooted_tree_over_all_actuators(env_id):
    env = _make(env_id)
    m, model = env.unwrapped.morphology, env.unwrapped.model
    n = m.num_nodes
    assert n == model.nu + 1
    assert m.node_types[0] == "root" and set(m.node_types[1:]) == {"joint"}
    # node i + 1 is actuator i: every actuator exactly one node, in actuator order
    assert m.actuator_of_node.tolist() == [-1, *range(model.nu)]
    assert [model.actuator_trnid[a, 0] for a in range(model.nu)] == m.joint_ids.tolist()
    # a tree: N - 1 edges, connected from the root, no self loops in the edge list
    assert m.edges.shape == (n - 1, 2) and (m.edges[:, 0] != m.edges[:, 1]).all()
    adj = m.adjacency(self_loops=False)
    seen, queue = {0}, deque([0])
    while queue:
        for u in np.flatnonzero(adj[queue.popleft()]):
            if u not in seen:
                seen.add(int(u))
                queue.append(int(u))
    assert seen == set(range(n))
    assert (m.adjacency() == m.adjacency().T).all() and m.adjacency().diagonal().all()
    # every edge joins joints of neighbouring bodies (or one body), or a joint and the root
    for a, b in m.edges:
        if a == 0:
            continue
        ba, bb = m.joint_bodies[a - 1], m.joint_bodies[b - 1]
        assert ba == bb or model.body_parentid[bb] == ba or _is_ancestor(model, ba, bb)


def _is_ancestor(model, a, b):
    while b != 0:
        b = model.body_parentid[b]
        if b == a:
            return True
    return False


def test_known_graphs():
    hopper = _make("Hopper").unwrapped.morphology
    assert hopper.node_names == ("torso", "thigh_joint", "leg_joint", "foot_joint")
    assert hopper.edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    ant = _make("Ant").unwrapped.morphology
    assert sorted(ant.edges[:, 0].tolist()).count(0) == 4  # four hips on the torso
    c4 = _make("Centipede-4").unwrapped.morphology
    # torso_0's legs hang off the root; torso_1's yaw -> pitch -> its two legs
    names = dict(enumerate(c4.node_names))
    edges = {(names[a], names[b]) for a, b in c4.edges}
    assert ("torso_0", "hip_0_left") in edges and ("hip_0_left", "ankle_0_left") in edges
    assert ("torso_0", "body_yaw_1") in edges and ("body_yaw_1", "body_pitch_1") in edges
    assert ("body_pitch_1", "hip_1_right") in edges
    crawler = _make(CRAWLER).unwrapped.morphology
    names = dict(enumerate(crawler.node_names))
    edges = {(names[a], names[b]) for a, b in crawler.edges}
    # through the welded shoulder and past the passive hinge
    assert ("base", "hip_a") in edges and ("hip_b", "knee_b") in edges
    assert ("tail_yaw", "tail_pitch") in edges and ("base", "tail_yaw") in edges


@pytest.mark.parametrize("env_id", ["Centipede-4", "Ant", "Hopper", CRAWLER])
def test_feature_slots_mean_the_same_on_every_robot(env_id):
    env = _make(env_id)
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    m, d, s = u.morphology, u.data, FEATURE_SLOTS
    assert obs.shape == (m.num_nodes, FEATURE_DIM)
    j = m.joint_ids
    np.testing.assert_allclose(
        obs[1:, s["joint_pos"]][:, 0], d.qpos[u.model.jnt_qposadr[j]], rtol=1e-6
    )
    np.testing.assert_allclose(
        obs[1:, s["joint_vel"]][:, 0], d.qvel[u.model.jnt_dofadr[j]], rtol=1e-6
    )
    np.testing.assert_allclose(obs[0, s["root_height"]], d.xpos[m.root_body, 2], rtol=1e-6)
    np.testing.assert_allclose(obs[0, s["root_quat"]], d.xquat[m.root_body], rtol=1e-6)
    assert (obs[:, s["is_root"]][:, 0] == [1] + [0] * (m.num_nodes - 1)).all()
    assert (obs[:, s["is_joint"]][:, 0] == [0] + [1] * (m.num_nodes - 1)).all()
    # root slots are zero on joints and joint slots zero on the root
    root_cols = np.r_[2:19]
    joint_cols = np.r_[19:33]
    assert (obs[1:, root_cols] == 0).all() and (obs[0, joint_cols] == 0).all()
    gear = u.model.actuator_gear[:, 0] / 100
    np.testing.assert_allclose(obs[1:, s["joint_gear"]][:, 0], gear, rtol=1e-6)
    assert (np.abs(obs[:, s["root_cfrc_ext"]]) <= 1).all()


def test_slot_layout_covers_the_width_exactly():
    cols = sorted(i for sl in FEATURE_SLOTS.values() for i in range(sl.start, sl.stop))
    assert cols == list(range(FEATURE_DIM))


def test_dot_output():
    m = _make("Centipede-4").unwrapped.morphology
    dot = m.to_dot()
    assert dot.startswith('graph "Centipede-4"')
    assert dot.count(" -- ") == m.num_nodes - 1
    assert all(f"n{i} [" in dot for i in range(m.num_nodes))


# ------------------------------------------------------------------ unsupported models
_BODY = """<mujoco><worldbody><body name="base" pos="0 0 1"><freejoint/>
<geom type="sphere" size="0.1"/>{joints}</body></worldbody>{actuator}</mujoco>"""
_LEG = '<body name="leg" pos="0.2 0 0"><joint name="j" type="{type}" axis="1 0 0"/><geom type="sphere" size="0.05"/></body>'


def _model(joints="", actuator="", tmp_path=None):
    path = tmp_path / "robot.xml"
    path.write_text(_BODY.format(joints=joints, actuator=actuator))
    return str(path)


@pytest.mark.parametrize(
    ("joints", "actuator", "message"),
    [
        ("", "", "has no actuators"),
        (
            _LEG.format(type="ball"),
            '<actuator><motor joint="j" gear="1 0 0"/></actuator>',
            "ball joint 'j'",
        ),
        (_LEG.format(type="slide"), '<actuator><motor joint="j"/></actuator>', "slide joint 'j'"),
        (
            _LEG.format(type="hinge") + '<site name="s"/>',
            '<actuator><motor site="s" gear="1 0 0 0 0 0"/></actuator>',
            "site transmission",
        ),
        (
            _LEG.format(type="hinge"),
            '<tendon><fixed name="t"><joint joint="j" coef="1"/></fixed></tendon>'
            '<actuator><motor tendon="t"/></actuator>',
            "tendon transmission",
        ),
        (
            _LEG.format(type="hinge"),
            '<actuator><position joint="j" kp="10"/></actuator>',
            "not a plain motor",
        ),
        (
            _LEG.format(type="hinge"),
            '<actuator><motor joint="j"/><motor joint="j"/></actuator>',
            "driven by 2 actuators",
        ),
    ],
)
def test_unsupported_mjcf_raises_clear_error(joints, actuator, message, tmp_path):
    path = _model(joints, actuator, tmp_path)
    with pytest.raises(UnsupportedModelError, match=message) as err:
        turret.make(path)
    assert "turret" in str(err.value)  # says what is supported


def test_actuated_free_joint_is_refused(tmp_path):
    path = tmp_path / "free.xml"
    path.write_text(
        '<mujoco><worldbody><body name="b"><freejoint name="f"/><geom size="0.1"/></body>'
        '</worldbody><actuator><motor joint="f" gear="1 0 0 0 0 0"/></actuator></mujoco>'
    )
    with pytest.raises(UnsupportedModelError, match="free joint 'f'"):
        turret.make(str(path))


def test_two_robots_in_one_model_are_refused():
    xml = """<mujoco><worldbody>
    <body name="a"><joint name="ja" type="hinge"/><geom size="0.1"/></body>
    <body name="b"><joint name="jb" type="hinge"/><geom size="0.1"/></body>
    </worldbody><actuator><motor joint="ja"/><motor joint="jb"/></actuator></mujoco>"""
    with pytest.raises(UnsupportedModelError, match="2 separate top-level bodies"):
        extract_morphology(mujoco.MjModel.from_xml_string(xml))


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(MJCFNotFoundError, match=r"MJCF file not found: 'nope/robot\.xml'"):
        turret.make("nope/robot.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(UnsupportedModelError, match="is not a valid MJCF model"):
        load_model(bad)
    bad.write_text("<mujoco><worldbody><geom type='nosuchtype'/></worldbody></mujoco>")
    with pytest.raises(UnsupportedModelError, match="is not a valid MJCF model"):
        turret.make(str(bad))


def test_morphology_dict_round_trip():
    from turret.envs.morphology import Morphology

    m = _make("Centipede-5").unwrapped.morphology
    back = Morphology.from_dict(m.to_dict())
    assert back.to_dict() == m.to_dict()
    assert (back.adjacency() == m.adjacency()).all()
