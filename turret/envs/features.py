"""Node feature sets: the versioned slot tables of a node feature vector (docs/robots.md).

A feature set names one slot table and so one width ``F``; a network reads only the set it
was trained with, and a ``Morphology`` (and ``model.json``) records its set by name.

- ``"base"`` (the default, ``F = 33``, ``FEATURE_SLOTS``): type one-hot, root state, joint
  state, joint range, gear and world-frame axis.
- ``"descriptors"`` (``F = 47``, ``DESCRIPTOR_SLOTS``): the base slots, unchanged and in the
  same columns, then static hardware descriptors of each joint and of the whole robot.

Descriptors are read from the compiled model at its reference pose ``qpos0`` (the pose the
MJCF is written in), once per env, into the template of ``NodeFeatures``: they cost nothing
per step. With ``x_a`` a hinge's anchor, ``p, R`` the root body's position and rotation,
``M`` the robot's mass (the root's subtree mass) and ``L`` its size::

    L                = max_j |x_a(j) - p|        (1 if every hinge sits on the root's origin)
    joint_anchor     = R^T (x_a - p) / L
    joint_axis_root  = R^T axis
    joint_depth      = depth(j) / max depth      (graph edges from the root)
    limb_length      = max over the hinge body's geoms of (|x_geom - x_a| + rbound) / L
    limb_mass        = body_mass / M             subtree_mass = body_subtreemass / M
    torque           = |gear| * min(gain * max|ctrlrange|, max|forcerange|)   (the cap
                       only with a force limit; a control without limits counts as 1)
    joint_torque     = torque / 100              joint_strength = log10(torque / (M g L))
    robot_mass       = log10(M / 1 kg)           robot_size = L (m)

with ``g = 9.81`` fixed, so that a robot's strength does not depend on its simulated gravity.
"""

from __future__ import annotations

import difflib
from typing import Protocol

import mujoco
import numpy as np

from turret.errors import CheckpointError, ConfigError


class RobotGraph(Protocol):
    """What this module reads of a ``turret.envs.morphology.Morphology`` (that module
    imports this one, so the type is named by its parts)."""

    name: str
    features: str
    edges: np.ndarray
    actuator_of_node: np.ndarray
    root_body: int
    joint_ids: np.ndarray
    joint_bodies: np.ndarray

    @property
    def num_nodes(self) -> int: ...

    @property
    def feature_dim(self) -> int: ...


#: The base set's slot layout: name -> slice. Root fields are zero on joint nodes and joint
#: fields are zero on the root, so no slot ever changes meaning.
FEATURE_SLOTS: dict[str, slice] = {
    "is_root": slice(0, 1),
    "is_joint": slice(1, 2),
    "root_height": slice(2, 3),  # data.xpos[root, 2]
    "root_quat": slice(3, 7),  # data.xquat[root] (w, x, y, z)
    "root_linvel": slice(7, 10),  # data.cvel[root, 3:]: world-frame, at the subtree CoM
    "root_angvel": slice(10, 13),  # data.cvel[root, :3]: world frame
    "root_cfrc_ext": slice(13, 19),  # clip(data.cfrc_ext[root], -1, 1)
    "joint_pos": slice(19, 20),  # data.qpos of the hinge
    "joint_vel": slice(20, 21),  # data.qvel of the hinge
    "joint_cfrc_ext": slice(21, 27),  # clip(data.cfrc_ext[body of the joint], -1, 1)
    "joint_range": slice(27, 29),  # static: (low, high) in radians, (0, 0) if unlimited
    "joint_gear": slice(29, 30),  # static: actuator gear / 100
    "joint_axis": slice(30, 33),  # data.xaxis of the hinge (world frame)
}
FEATURE_DIM = 33

#: The descriptor set: the base slots, then static descriptors (module docstring).
DESCRIPTOR_SLOTS: dict[str, slice] = {
    **FEATURE_SLOTS,
    "joint_anchor": slice(33, 36),  # hinge anchor in the root frame at qpos0, / L
    "joint_axis_root": slice(36, 39),  # hinge axis in the root frame at qpos0 (unit)
    "joint_depth": slice(39, 40),  # graph depth / the robot's largest depth
    "limb_length": slice(40, 41),  # reach of the hinge body's geoms from the anchor, / L
    "limb_mass": slice(41, 42),  # mass of the hinge's body / M
    "subtree_mass": slice(42, 43),  # mass the hinge moves (its body's subtree) / M
    "joint_torque": slice(43, 44),  # largest motor torque / 100
    "joint_strength": slice(44, 45),  # log10(largest torque / (M g L))
    "robot_mass": slice(45, 46),  # root only: log10(M / 1 kg)
    "robot_size": slice(46, 47),  # root only: L in metres
}
DESCRIPTOR_DIM = 47

BASE = "base"
DESCRIPTORS = "descriptors"
#: Feature set name -> slot table. A new set gets a new name; a set never changes.
FEATURE_SETS: dict[str, dict[str, slice]] = {BASE: FEATURE_SLOTS, DESCRIPTORS: DESCRIPTOR_SLOTS}
_WIDTHS = {name: max(s.stop for s in slots.values()) for name, slots in FEATURE_SETS.items()}
#: The slots of the descriptor set that only the root fills; the others fill joint nodes.
ROOT_DESCRIPTORS = ("robot_mass", "robot_size")
TORQUE_SCALE = 100.0
STANDARD_GRAVITY = 9.81
#: Floor of ``torque / (M g L)`` before its log10, for a motor of zero gear.
MIN_STRENGTH = 1e-6


def _known() -> str:
    return ", ".join(f"{name!r} (F = {feature_dim(name)})" for name in FEATURE_SETS)


def feature_slots(features: str) -> dict[str, slice]:
    """The slot table of the feature set ``features``.

    Raises:
        ConfigError: ``features`` names no feature set; the message lists them.
    """
    if features not in FEATURE_SETS:
        close = difflib.get_close_matches(str(features), FEATURE_SETS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(
            f"unknown node feature set {features!r}.{hint} Known sets: {_known()}; "
            f"{BASE!r} is the default (docs/robots.md, 'Node features')."
        )
    return FEATURE_SETS[features]


def feature_dim(features: str) -> int:
    """The width ``F`` of the feature set ``features`` (see ``feature_slots``)."""
    feature_slots(features)
    return _WIDTHS[features]


def stored_feature_set(d: dict) -> str:
    """The feature set a stored morphology (``Morphology.to_dict``) was made with: its
    ``"features"``, or the base set for one saved before feature sets existed.

    Raises:
        CheckpointError: a set this turret version does not know, or a width that does not
            match the set's.
    """
    features = d.get("features", BASE)
    if features not in FEATURE_SETS:
        raise CheckpointError(
            f"the policy was saved with node feature set {features!r}, which this turret "
            f"version does not know (it knows {_known()}); load it with the turret version "
            "that trained it."
        )
    width = feature_dim(features)
    if d.get("feature_dim", width) != width:
        raise CheckpointError(
            f"the morphology has feature width {d['feature_dim']}, this turret version's "
            f"feature set {features!r} has {width}; it was saved by an incompatible version."
        )
    return features


def feature_set_mismatch(source: RobotGraph, target: RobotGraph) -> str | None:
    """Why a policy of ``source``'s feature set cannot read ``target``'s nodes (both sets
    named, and the fix), or None when the sets agree."""
    if source.features == target.features:
        return None
    return (
        f"the source {source.name!r} reads node feature set {source.features!r} "
        f"(F = {source.feature_dim}) and the target {target.name!r} has {target.features!r} "
        f"(F = {target.feature_dim}); make the target's env with the source's set "
        f'(--env-kwargs \'{{"features": "{source.features}"}}\', or '
        f"turret.make(..., features={source.features!r})), or use sources trained with "
        f"{target.features!r}"
    )


# --------------------------------------------------------------------------- descriptors


def _graph_depth(morphology: RobotGraph) -> np.ndarray:
    """``[N]`` number of graph edges from the root to each node."""
    parent = {int(child): int(par) for par, child in morphology.edges}
    depth = np.zeros(morphology.num_nodes)
    for node in range(1, morphology.num_nodes):
        walk = node
        while walk != 0:
            walk = parent[walk]
            depth[node] += 1
    return depth


def _limb_reach(model: mujoco.MjModel, data: mujoco.MjData, body: int, anchor: np.ndarray) -> float:
    """How far the geoms of ``body`` reach from ``anchor`` (their bounding spheres); 0 for
    a body without geoms (a welded link)."""
    geoms = np.flatnonzero(model.geom_bodyid == body)
    if geoms.size == 0:
        return 0.0
    dist = np.linalg.norm(data.geom_xpos[geoms] - anchor, axis=1)
    return float((dist + model.geom_rbound[geoms]).max())


def motor_torque(model: mujoco.MjModel) -> np.ndarray:
    """``[A]`` the largest torque (N m) each motor applies to its hinge: ``|gear|`` times the
    largest actuator force (gain times the largest control, capped by its force range; a
    control without limits counts as 1)."""
    ctrl = np.abs(model.actuator_ctrlrange).max(axis=1)
    ctrl = np.where(model.actuator_ctrllimited.astype(bool), ctrl, 1.0)
    force = np.abs(model.actuator_gainprm[:, 0]) * ctrl
    cap = np.abs(model.actuator_forcerange).max(axis=1)
    force = np.where(model.actuator_forcelimited.astype(bool), np.minimum(force, cap), force)
    return np.abs(model.actuator_gear[:, 0]) * force


def _column(values) -> np.ndarray:
    """``[K]`` values as a ``[K, 1]`` float64 column (one slot of K joint nodes)."""
    return np.asarray(values, dtype=np.float64)[:, None]


def descriptors(model: mujoco.MjModel, morphology: RobotGraph) -> dict[str, np.ndarray]:
    """The static descriptors of ``DESCRIPTOR_SLOTS`` beyond the base slots.

    Returns:
        Slot name -> values: ``[N - 1, w]`` for a joint slot (rows in node order), ``[w]``
        for a root slot (``ROOT_DESCRIPTORS``), ``w`` the slot's width.
    """
    m = morphology
    data = mujoco.MjData(model)  # at qpos0
    mujoco.mj_kinematics(model, data)
    p, R = data.xpos[m.root_body], data.xmat[m.root_body].reshape(3, 3)
    anchors, axes = data.xanchor[m.joint_ids], data.xaxis[m.joint_ids]
    size = float(np.linalg.norm(anchors - p, axis=1).max())
    size = size if size > 1e-9 else 1.0
    mass = float(model.body_subtreemass[m.root_body])
    torque = motor_torque(model)[m.actuator_of_node[1:]]
    reach = [_limb_reach(model, data, int(b), anchors[i]) for i, b in enumerate(m.joint_bodies)]
    depth = _graph_depth(m)[1:]
    strength = np.maximum(torque / (mass * STANDARD_GRAVITY * size), MIN_STRENGTH)
    return {
        "joint_anchor": (anchors - p) @ R / size,
        "joint_axis_root": axes @ R,
        "joint_depth": _column(depth / max(depth.max(), 1.0)),
        "limb_length": _column(np.asarray(reach) / size),
        "limb_mass": _column(model.body_mass[m.joint_bodies] / mass),
        "subtree_mass": _column(model.body_subtreemass[m.joint_bodies] / mass),
        "joint_torque": _column(torque / TORQUE_SCALE),
        "joint_strength": _column(np.log10(strength)),
        "robot_mass": np.array([np.log10(mass)]),
        "robot_size": np.array([size]),
    }


def write_descriptors(template: np.ndarray, model: mujoco.MjModel, morphology: RobotGraph):
    """Fills the descriptor slots of a ``[N, DESCRIPTOR_DIM]`` template in place."""
    for name, values in descriptors(model, morphology).items():
        rows = 0 if name in ROOT_DESCRIPTORS else slice(1, None)
        template[rows, DESCRIPTOR_SLOTS[name]] = values
