"""A robot as a graph: the morphology graph of a compiled ``mujoco.MjModel`` (docs/spec.md §2).

Nodes are one root node (the body that carries the robot's free or planar root joints)
followed by one node per actuated hinge joint, in actuator order, so that node ``i + 1``
is the joint driven by ``action[i]``. Edges follow the kinematic tree: a joint node links
to the nearest actuated joint above it (or to the root). When one body carries several
actuated hinges (a Centipede torso's yaw and pitch, a Humanoid's hip), they form a chain
in joint order, which is the order in which MuJoCo composes them. The result is a tree.

Every node carries a feature vector of one width for every robot, with the same physical
meaning in the same slot, so a network trained on one robot reads any other robot's nodes.
The slot table is that of the robot's feature set (``turret.envs.features``): the base set
``FEATURE_SLOTS`` (``F = FEATURE_DIM = 33``) by default, or the descriptor set, which adds
static hardware descriptors. Features are gathered with fancy indexing from ``MjData``
arrays; there is no per-node Python loop per step.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from turret.envs.features import (
    BASE,
    DESCRIPTORS,
    FEATURE_SLOTS,
    feature_dim,
    feature_slots,
    stored_feature_set,
    write_descriptors,
)

# The base set's width, re-exported: importers found it here before feature sets existed.
from turret.envs.features import FEATURE_DIM as FEATURE_DIM
from turret.errors import UnsupportedModelError

CFRC_CLIP = 1.0
GEAR_SCALE = 100.0


@dataclasses.dataclass(frozen=True, eq=False)
class Morphology:
    """The morphology graph of one robot.

    Attributes:
        name: Robot name.
        node_names: ``[N]`` root body name, then joint names in actuator order.
        node_types: ``[N]`` ``"root"`` or ``"joint"``.
        edges: ``[N - 1, 2]`` int array of undirected tree edges ``(parent, child)``.
        actuator_of_node: ``[N]`` actuator index driving each node, ``-1`` for the root.
        root_body: MuJoCo body id of the root body.
        joint_ids: ``[N - 1]`` MuJoCo joint id of each joint node.
        joint_bodies: ``[N - 1]`` MuJoCo body id carrying each joint node's hinge.
        features: Name of the node feature set (``turret.envs.features.FEATURE_SETS``);
            ``feature_dim`` is its width ``F``.
    """

    name: str
    node_names: tuple[str, ...]
    node_types: tuple[str, ...]
    edges: np.ndarray
    actuator_of_node: np.ndarray
    root_body: int
    joint_ids: np.ndarray
    joint_bodies: np.ndarray
    features: str = BASE

    @property
    def feature_dim(self) -> int:
        """Width ``F`` of every node feature vector (that of ``features``)."""
        return feature_dim(self.features)

    @property
    def num_nodes(self) -> int:
        return len(self.node_names)

    @property
    def num_actuators(self) -> int:
        return self.num_nodes - 1

    @property
    def action_nodes(self) -> list[int]:
        """The node each action drives, in actuator order (inverse of ``actuator_of_node``)."""
        return [
            int(np.nonzero(self.actuator_of_node == a)[0][0]) for a in range(self.num_actuators)
        ]

    def adjacency(self, self_loops: bool = True) -> np.ndarray:
        """Returns the ``[N, N]`` bool adjacency matrix (symmetric, optional self loops)."""
        adj = np.zeros((self.num_nodes, self.num_nodes), dtype=bool)
        adj[self.edges[:, 0], self.edges[:, 1]] = True
        adj[self.edges[:, 1], self.edges[:, 0]] = True
        if self_loops:
            np.fill_diagonal(adj, True)
        return adj

    def to_dot(self) -> str:
        """Graphviz DOT text of the graph (node label: index, name, actuator)."""
        lines = [f'graph "{self.name}" {{', "  node [shape=box, fontname=Helvetica];"]
        for i, (name, kind) in enumerate(zip(self.node_names, self.node_types, strict=True)):
            act = self.actuator_of_node[i]
            label = f"{i}: {name}" + (f"\\nactuator {act}" if act >= 0 else "\\nroot")
            shape = ", shape=ellipse, style=bold" if kind == "root" else ""
            lines.append(f'  n{i} [label="{label}"{shape}];')
        lines += [f"  n{a} -- n{b};" for a, b in self.edges]
        lines.append("}")
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict:
        """JSON-serialisable summary (stored in checkpoints)."""
        return {
            "name": self.name,
            "num_nodes": self.num_nodes,
            "node_names": list(self.node_names),
            "node_types": list(self.node_types),
            "edges": self.edges.tolist(),
            "actuator_of_node": self.actuator_of_node.tolist(),
            "root_body": int(self.root_body),
            "joint_ids": self.joint_ids.tolist(),
            "joint_bodies": self.joint_bodies.tolist(),
            "features": self.features,
            "feature_dim": self.feature_dim,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Morphology:
        """Inverse of ``to_dict``: a checkpoint rebuilds its network's graph without the env.

        A dict without ``"features"`` (saved before feature sets existed) is the base set.

        Raises:
            CheckpointError: an unknown feature set, or a width that is not the set's.
        """
        n = len(d["node_names"])
        features = stored_feature_set(d)
        return cls(
            name=d["name"],
            node_names=tuple(d["node_names"]),
            node_types=tuple(d["node_types"]),
            edges=np.asarray(d["edges"], dtype=np.int64).reshape(-1, 2),
            actuator_of_node=np.asarray(d["actuator_of_node"], dtype=np.int64),
            root_body=int(d.get("root_body", -1)),
            joint_ids=np.asarray(d.get("joint_ids", [-1] * (n - 1)), dtype=np.int64),
            joint_bodies=np.asarray(d.get("joint_bodies", [-1] * (n - 1)), dtype=np.int64),
            features=features,
        )


def _find_root_body(model: mujoco.MjModel, actuated_bodies: set[int]) -> int:
    """The child of the world body whose subtree holds the actuated joints."""
    tops = set()
    for body in actuated_bodies:
        while model.body_parentid[body] != 0:
            body = model.body_parentid[body]
        tops.add(body)
    if len(tops) != 1:
        names = sorted(
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or str(b) for b in tops
        )
        raise UnsupportedModelError(
            f"actuated joints hang under {len(tops)} separate top-level bodies {names}; "
            "turret supports one robot per model: put every actuated body under a single "
            "root body (a child of <worldbody>)."
        )
    return tops.pop()


_JOINT_TYPE_NAMES = {0: "free", 1: "ball", 2: "slide", 3: "hinge"}
_TRN_NAMES = {
    0: "joint",
    1: "joint-in-parent",
    2: "slider-crank",
    3: "tendon",
    4: "site",
    5: "body",
}


def _check_actuators(model: mujoco.MjModel) -> np.ndarray:
    """Validates that every actuator is a motor on its own hinge; returns joint ids [A]."""
    if model.nu == 0:
        raise UnsupportedModelError(
            "the model has no actuators; turret needs motor actuators on hinge joints "
            "(<actuator><motor joint='...' gear='...'/></actuator>)."
        )
    joints = np.empty(model.nu, dtype=np.int64)
    for a in range(model.nu):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        trn = int(model.actuator_trntype[a])
        if trn != mujoco.mjtTrn.mjTRN_JOINT:
            kind = _TRN_NAMES.get(trn, str(trn))
            raise UnsupportedModelError(
                f"actuator '{name}' acts through a {kind} transmission; turret supports only "
                "motors that drive a hinge joint directly (<motor joint='...'/>). "
                "Tendon, site and body actuation are not supported."
            )
        if (
            model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
            or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE
        ):
            raise UnsupportedModelError(
                f"actuator '{name}' is not a plain motor (it has a bias or non-fixed gain, "
                "e.g. a position or velocity servo); turret supports <motor> actuators only."
            )
        j = int(model.actuator_trnid[a, 0])
        jtype = int(model.jnt_type[j])
        if jtype != mujoco.mjtJoint.mjJNT_HINGE:
            jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
            raise UnsupportedModelError(
                f"actuator '{name}' drives the {_JOINT_TYPE_NAMES.get(jtype, jtype)} joint "
                f"'{jname}'; turret supports actuated hinge joints only (free, ball and slide "
                "joints may exist, e.g. as the root, but must not be actuated)."
            )
        joints[a] = j
    uniq, counts = np.unique(joints, return_counts=True)
    if (counts > 1).any():
        j = int(uniq[counts > 1][0])
        jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
        raise UnsupportedModelError(
            f"joint '{jname}' is driven by {counts.max()} actuators; turret needs exactly one "
            "motor per actuated joint (each joint is one graph node)."
        )
    return joints


def extract_morphology(
    model: mujoco.MjModel, name: str = "robot", features: str = BASE
) -> Morphology:
    """Builds the morphology graph of a compiled model, with node feature set ``features``.

    Raises:
        ConfigError: ``features`` names no feature set.
        UnsupportedModelError: the model has no actuators, an actuator is not a motor on
            its own hinge joint, or the actuated joints do not sit under one root body.
    """
    feature_slots(features)  # an unknown name fails before any work
    joints = _check_actuators(model)
    bodies = model.jnt_bodyid[joints]
    root = _find_root_body(model, set(bodies.tolist()))
    node_of_joint = {int(j): a + 1 for a, j in enumerate(joints)}

    def last_actuated_on(body: int, before_joint: int | None = None) -> int | None:
        start, count = model.body_jntadr[body], model.body_jntnum[body]
        ids = [j for j in range(start, start + count) if j in node_of_joint]
        if before_joint is not None:
            ids = [j for j in ids if j < before_joint]
        return ids[-1] if ids else None

    edges = []
    for a, j in enumerate(joints):
        body = int(bodies[a])
        parent_joint = last_actuated_on(body, before_joint=int(j))
        while parent_joint is None and body != root:
            body = int(model.body_parentid[body])
            parent_joint = last_actuated_on(body)
        parent = 0 if parent_joint is None else node_of_joint[parent_joint]
        edges.append((parent, a + 1))

    def jname(j: int) -> str:
        return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(j)) or f"joint{j}"

    root_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, root) or "root"
    return Morphology(
        name=name,
        node_names=(root_name, *(jname(j) for j in joints)),
        node_types=("root",) + ("joint",) * len(joints),
        edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2),
        actuator_of_node=np.arange(-1, len(joints), dtype=np.int64),
        root_body=root,
        joint_ids=joints,
        joint_bodies=bodies.astype(np.int64),
        features=features,
    )


class NodeFeatures:
    """Computes the ``[N, F]`` node features of a morphology from ``MjData``.

    Static slots (type one-hot, joint range, gear, and the descriptor set's hardware
    descriptors) are written once into a template; each call copies the template and fills
    the dynamic slots with vectorised gathers. Every set keeps the base slots in the base
    columns, so the per-step work is the same for every set.
    """

    def __init__(self, model: mujoco.MjModel, morphology: Morphology):
        self.morphology = morphology
        m = morphology
        self._root = m.root_body
        self._qadr = model.jnt_qposadr[m.joint_ids]
        self._dadr = model.jnt_dofadr[m.joint_ids]
        self._jbody = m.joint_bodies
        self._jids = m.joint_ids
        s = FEATURE_SLOTS
        t = np.zeros((m.num_nodes, m.feature_dim), dtype=np.float32)
        t[0, s["is_root"]] = 1.0
        t[1:, s["is_joint"]] = 1.0
        limited = model.jnt_limited[m.joint_ids].astype(bool)
        t[1:, s["joint_range"]] = model.jnt_range[m.joint_ids] * limited[:, None]
        t[1:, s["joint_gear"]] = model.actuator_gear[:, :1] / GEAR_SCALE
        if m.features == DESCRIPTORS:
            write_descriptors(t, model, m)
        self._template = t

    def __call__(self, data: mujoco.MjData) -> np.ndarray:
        """Returns float32 ``[N, F]`` features of the current state."""
        s = FEATURE_SLOTS
        x = self._template.copy()
        r = self._root
        x[0, s["root_height"]] = data.xpos[r, 2]
        x[0, s["root_quat"]] = data.xquat[r]
        x[0, s["root_linvel"]] = data.cvel[r, 3:]
        x[0, s["root_angvel"]] = data.cvel[r, :3]
        x[0, s["root_cfrc_ext"]] = np.clip(data.cfrc_ext[r], -CFRC_CLIP, CFRC_CLIP)
        x[1:, s["joint_pos"].start] = data.qpos[self._qadr]
        x[1:, s["joint_vel"].start] = data.qvel[self._dadr]
        x[1:, s["joint_cfrc_ext"]] = np.clip(data.cfrc_ext[self._jbody], -CFRC_CLIP, CFRC_CLIP)
        x[1:, s["joint_axis"]] = data.xaxis[self._jids]
        return x


def describe(morphology: Morphology, model: mujoco.MjModel) -> str:
    """A plain-text table of a robot's graph: what the network sees."""
    m = morphology
    parent = {int(b): int(a) for a, b in m.edges}
    rows = [
        f"{m.name}: {m.num_nodes} nodes ({m.num_actuators} actuated hinges + root), "
        f"{len(m.edges)} edges, node features F = {m.feature_dim}"
        + ("" if m.features == BASE else f" ({m.features!r} set)"),
        f"{'node':>4}  {'type':<5}  {'name':<24}  {'actuator':>8}  {'parent':>6}  {'gear':>6}  range (deg)",
    ]
    for i, (name, kind) in enumerate(zip(m.node_names, m.node_types, strict=True)):
        if kind == "root":
            rows.append(f"{i:>4}  {kind:<5}  {name:<24}  {'-':>8}  {'-':>6}  {'-':>6}  -")
            continue
        a, j = int(m.actuator_of_node[i]), int(m.joint_ids[i - 1])
        lo, hi = np.rad2deg(model.jnt_range[j]) if model.jnt_limited[j] else (np.nan, np.nan)
        rng = f"[{lo:.0f}, {hi:.0f}]" if np.isfinite(lo) else "unlimited"
        rows.append(
            f"{i:>4}  {kind:<5}  {name:<24}  {a:>8}  {parent[i]:>6}  "
            f"{model.actuator_gear[a, 0]:>6.0f}  {rng}"
        )
    return "\n".join(rows)
