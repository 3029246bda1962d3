"""Centipede-n (NerveNet, Wang et al. 2018; the generator CAT also used), per docs/spec.md §1.

``ceil(n/2)`` spherical torsos in a chain along +x, two legs per torso (an odd n leaves
the last torso with its left leg only). Torso k+1 hangs off torso k by a yaw and a pitch
hinge; each leg is an Ant-like thigh (hip, axis z) and foot (ankle, axis +-x). The MJCF
is generated in memory. Actuators: ``2 (ceil(n/2) - 1)`` torso hinges plus ``2 n`` leg
hinges, i.e. ``3n - 2`` for even n (10, 16, 22, 34 for n = 4, 6, 8, 12) and ``3n - 1``
for odd n.

Reward: forward x-velocity of the last torso + 1 (alive) - (2/n) sum(a^2)
- (2e-3/n) sum(clip(cfrc_ext, -1, 1)^2). Termination: non-finite state, any torso height
outside (0.35, 1.15), or |y difference| >= 0.45 between neighbouring torsos.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from turret.envs.locomotion import LocomotionEnv, load_model
from turret.errors import ConfigError

TORSO_HEIGHT_RANGE = (0.35, 1.15)
MAX_NEIGHBOUR_Y_DIFF = 0.45


def _leg(k: int, side: str) -> str:
    """A thigh + foot pair on the +y ("left") or -y ("right") side of torso k."""
    sign = 1.0 if side == "left" else -1.0
    y = 0.28 * sign
    # Mirrored ankle axis: a positive angle folds the foot downwards on both sides.
    ax = -1.0 if side == "left" else 1.0
    return f"""
      <body name="thigh_{k}_{side}" pos="0 {y:.2f} 0">
        <joint name="hip_{k}_{side}" type="hinge" axis="0 0 1" range="-40 40"/>
        <geom name="thigh_geom_{k}_{side}" type="capsule" fromto="0 0 0 0 {y:.2f} 0" size="0.08"/>
        <body name="foot_{k}_{side}" pos="0 {y:.2f} 0">
          <joint name="ankle_{k}_{side}" type="hinge" axis="{ax:.0f} 0 0" range="30 100"/>
          <geom name="foot_geom_{k}_{side}" type="capsule" fromto="0 0 0 0 {0.6 * sign:.2f} 0"
                size="0.08"/>
        </body>
      </body>"""


def centipede_xml(n: int) -> str:
    """The MJCF text of Centipede-n (n >= 2 legs)."""
    if not isinstance(n, int) or n < 2:
        raise ConfigError(f"Centipede-n needs an integer n >= 2 legs, got {n!r}.")
    num_torsos = math.ceil(n / 2)
    bodies, actuators = "", []
    for k in reversed(range(num_torsos)):
        sides = ["left", "right"] if 2 * k + 1 < n else ["left"]
        legs = "".join(_leg(k, s) for s in sides)
        if k == 0:
            head = '<body name="torso_0" pos="0 0 0.75">\n      <freejoint name="root"/>'
        else:
            head = f"""<body name="torso_{k}" pos="0.5 0 0">
      <joint name="body_yaw_{k}" type="hinge" pos="-0.25 0 0" axis="0 0 1" range="-20 20"/>
      <joint name="body_pitch_{k}" type="hinge" pos="-0.25 0 0" axis="0 1 0" range="-10 30"/>"""
        torso = f'<geom name="torso_geom_{k}" type="sphere" size="0.25" density="100"/>'
        bodies = f"{head}\n      {torso}{legs}\n      {bodies}\n    </body>"
    for k in range(num_torsos):
        if k > 0:
            actuators += [(f"body_yaw_{k}", 100), (f"body_pitch_{k}", 100)]
        for s in ["left", "right"] if 2 * k + 1 < n else ["left"]:
            actuators += [(f"hip_{k}_{s}", 150), (f"ankle_{k}_{s}", 150)]
    motors = "\n    ".join(
        f'<motor name="{j}" joint="{j}" gear="{g}" ctrllimited="true" ctrlrange="-1 1"/>'
        for j, g in actuators
    )
    return f"""<mujoco model="centipede_{n}">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="RK4"/>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom density="25" friction="1.5" condim="3" contype="1" conaffinity="0" rgba="0.8 0.6 0.4 1"/>
  </default>
  <worldbody>
    <light directional="true" pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="200 200 0.1" conaffinity="1" rgba="0.8 0.9 0.8 1"/>
    {bodies}
  </worldbody>
  <actuator>
    {motors}
  </actuator>
</mujoco>
"""


def _torso_rule(torso_ids: np.ndarray):
    """docs/spec.md §1's Centipede health rule over the torso bodies."""

    def check(data: mujoco.MjData) -> str | None:
        pos = data.xpos[torso_ids]
        z = pos[:, 2]
        if ((z <= TORSO_HEIGHT_RANGE[0]) | (z >= TORSO_HEIGHT_RANGE[1])).any():
            return "torso_height"
        if (np.abs(np.diff(pos[:, 1])) >= MAX_NEIGHBOUR_Y_DIFF).any():
            return "torso_y_difference"
        return None

    return check


def make_centipede(n: int, obs_mode: str = "graph", **kwargs) -> LocomotionEnv:
    """Builds the Centipede-n env (keyword arguments override the reward weights)."""
    model = load_model(centipede_xml(n), from_string=True)
    torsos = np.array(
        [
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"torso_{k}")
            for k in range(math.ceil(n / 2))
        ]
    )
    defaults = {
        "frame_skip": 5,
        "healthy_reward": 1.0,
        "ctrl_cost_weight": 2.0 / n,
        "contact_cost_weight": 2e-3 / n,
        "reset_noise_scale": 0.1,
        "forward_body": f"torso_{len(torsos) - 1}",
        "health_check": _torso_rule(torsos),
        "resample_until_healthy": True,
    }
    return LocomotionEnv(model, f"Centipede-{n}", obs_mode=obs_mode, **{**defaults, **kwargs})
