"""Body variants: planar legged robots and Ant-like quadrupeds, generated in memory.

Two families of MJCF generators (pure functions of their parameters, returning XML text)
and their envs, the training bodies of a source meant to drive robots it never saw. The
names a user types (``Planar-2-long``, ``Quadruped-weak``) are resolved by
``turret.envs.registry``; here every body parameter is a plain number.

**Planar** (``planar_xml``, ``PlanarEnv``): Gymnasium's Walker2d-v5 body with 1, 2 or 3
legs in the x-z plane. The torso (capsule, half-length 0.2) carries the root joints
slider x, slider z and hinge y; leg k hangs from a hip at
``x = HIP_SPACING * (k - (legs - 1) / 2)`` on the torso's lower end (joined by a hip bar
when there are several legs), so leg 0 is the rearmost. Each leg is a thigh (0.45), a leg
(0.5) and a forward foot (0.2), each length times its scale factor, with the hinges
``thigh_k_joint`` (-150..0 deg), ``leg_k_joint`` (-150..0) and ``foot_k_joint`` (-45..45),
all motors of one gear (100 by default). Legs that differ only in their hip's x offset
have the same static node features in the base set (range, gear, axis; the descriptor
set's ``joint_anchor`` holds the offset); there they are told apart by their state, which
the offset makes differ: the moment arm of a foot's contact force enters its ``cfrc_ext``,
and the torso pitches over the legs differently. The torso starts with the feet 0.1 above
the floor, as Walker2d's do.

Reward (Walker2d/Hopper-v5): forward x-velocity of the torso + 1 (healthy)
- 1e-3 sum(a^2). Termination: the torso height leaves ``(0.64 H, 1.6 H)`` for H the start
height (Walker2d's (0.8, 2.0) at H = 1.25) and the pitch leaves (-1, 1); one leg takes
Hopper's rules instead: height above ``0.56 H`` (0.7 at 1.25), pitch in (-0.2, 0.2) and
every ``qpos[2:]``, ``qvel`` in (-100, 100). Timestep 0.002, RK4, frame_skip 4, reset
noise 5e-3.

**Quadruped** (``quadruped_xml``, ``QuadrupedEnv``): Gymnasium's Ant-v5 body (torso
sphere 0.25 on a free joint at height 0.75, legs at the four diagonals); each leg a fixed
hip mount (0.28), a thigh (0.28, ``hip_<leg>``, axis z, -30..30 deg) and a shin (0.57,
``ankle_<leg>``, 30..70 deg folding down), thigh and shin lengths times their scale
factors, all motors gear 150 by default. Legs: ``front_left`` (+x +y), ``front_right``,
``back_left``, ``back_right``, hip then ankle each, in that actuator order. Reward
(Ant-v5): forward x-velocity + 1 - 0.5 sum(a^2) - 5e-4 sum(clip(cfrc_ext, -1, 1)^2).
Termination: a non-finite state, or the torso height outside (0.2, 1.0). Timestep 0.01,
RK4, frame_skip 5, reset noise 0.1.

Reset noise on ``qvel`` is Gaussian (``LocomotionEnv``'s), where Hopper and Walker2d draw
it uniformly; the scale is theirs.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from turret.envs.locomotion import LocomotionEnv, load_model
from turret.envs.morphology import CFRC_CLIP
from turret.errors import ConfigError

MAX_PLANAR_LEGS = 3
#: Walker2d-v5's limb lengths (thigh, leg, foot), which the scale factors multiply.
PLANAR_LIMBS = (0.45, 0.5, 0.2)
PLANAR_TORSO_HALF = 0.2
PLANAR_GEAR = 100.0
HIP_SPACING = 0.2
#: Height of the feet's axis above the floor at the start (Walker2d's).
FOOT_CLEARANCE = 0.1
#: Walker2d's healthy torso heights (0.8, 2.0) as fractions of its start height 1.25.
WALKER_Z_FRACTIONS = (0.64, 1.6)
#: Hopper's lowest healthy torso height 0.7, as a fraction of its start height 1.25.
HOPPER_Z_FRACTION = 0.56

#: Ant-v5's hip mount, thigh and shin as (x, y) vectors of the front-left leg.
QUADRUPED_MOUNT, QUADRUPED_THIGH, QUADRUPED_SHIN = 0.2, 0.2, 0.4
QUADRUPED_GEAR = 150.0
QUADRUPED_Z_RANGE = (0.2, 1.0)
#: Leg -> (x sign, y sign, ankle axis, ankle range in degrees), as Ant-v5 sets them, so
#: that a hinge angle inside its range folds the shin downwards on every leg.
QUADRUPED_LEGS = {
    "front_left": (1, 1, "-1 1 0", "30 70"),
    "front_right": (1, -1, "1 1 0", "30 70"),
    "back_left": (-1, 1, "1 1 0", "-70 -30"),
    "back_right": (-1, -1, "-1 1 0", "-70 -30"),
}


def _check_scales(**scales: float) -> None:
    for key, value in scales.items():
        if not (isinstance(value, (int, float)) and value > 0):
            raise ConfigError(f"{key} must be a positive number, got {value!r}.")


def _motors(joints: list[str], gear: float) -> str:
    return "\n    ".join(
        f'<motor name="{j}" joint="{j}" gear="{gear:g}" ctrllimited="true" ctrlrange="-1 1"/>'
        for j in joints
    )


def _mujoco(model: str, option: str, default: str, body: str, motors: str) -> str:
    return f"""<mujoco model="{model}">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option {option} integrator="RK4"/>
  <default>
    {default}
  </default>
  <worldbody>
    <light directional="true" pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="200 200 0.1" conaffinity="1" condim="3"
          rgba="0.8 0.9 0.8 1"/>
    {body}
  </worldbody>
  <actuator>
    {motors}
  </actuator>
</mujoco>
"""


def hip_offsets(legs: int) -> list[float]:
    """The x position of each planar leg's hip on the torso, rearmost first."""
    return [HIP_SPACING * (k - (legs - 1) / 2) for k in range(legs)]


def planar_joints(legs: int) -> list[str]:
    """The actuated joints of a planar robot, in actuator order (leg by leg)."""
    return [f"{part}_{k}_joint" for k in range(legs) for part in ("thigh", "leg", "foot")]


def planar_start_height(thigh: float = 1.0, leg: float = 1.0) -> float:
    """The torso's start height: feet ``FOOT_CLEARANCE`` above the floor."""
    t, lg, _ = PLANAR_LIMBS
    return PLANAR_TORSO_HALF + t * thigh + lg * leg + FOOT_CLEARANCE


def _planar_leg(k: int, x: float, t: float, lg: float, f: float) -> str:
    """Thigh, leg and forward foot of leg k, hinged at a hip at x on the torso's end."""
    return f"""
      <body name="thigh_{k}" pos="{x:g} 0 {-PLANAR_TORSO_HALF:g}">
        <joint name="thigh_{k}_joint" type="hinge" axis="0 -1 0" range="-150 0"/>
        <geom name="thigh_{k}_geom" type="capsule" fromto="0 0 0 0 0 {-t:g}" size="0.05"/>
        <body name="leg_{k}" pos="0 0 {-t:g}">
          <joint name="leg_{k}_joint" type="hinge" axis="0 -1 0" range="-150 0"/>
          <geom name="leg_{k}_geom" type="capsule" fromto="0 0 0 0 0 {-lg:g}" size="0.04"/>
          <body name="foot_{k}" pos="0 0 {-lg:g}">
            <joint name="foot_{k}_joint" type="hinge" axis="0 -1 0" range="-45 45"/>
            <geom name="foot_{k}_geom" type="capsule" fromto="0 0 0 {f:g} 0 0" size="0.06"
                  friction="1.9"/>
          </body>
        </body>
      </body>"""


def planar_xml(
    legs: int = 2,
    thigh: float = 1.0,
    leg: float = 1.0,
    foot: float = 1.0,
    gear: float = PLANAR_GEAR,
) -> str:
    """The MJCF text of a planar robot (see the module docstring).

    Args:
        legs: Number of legs, 1 to ``MAX_PLANAR_LEGS``.
        thigh: Scale of the thigh length (Walker2d's 0.45).
        leg: Scale of the lower leg length (0.5).
        foot: Scale of the foot length (0.2).
        gear: Gear of every motor.
    """
    if not isinstance(legs, int) or not 1 <= legs <= MAX_PLANAR_LEGS:
        raise ConfigError(f"a planar robot has 1 to {MAX_PLANAR_LEGS} legs, got {legs!r}.")
    _check_scales(thigh=thigh, leg=leg, foot=foot, gear=gear)
    t, lg, f = (base * s for base, s in zip(PLANAR_LIMBS, (thigh, leg, foot), strict=True))
    h = planar_start_height(thigh, leg)
    xs = hip_offsets(legs)
    root = 'armature="0" damping="0" limited="false"'
    # A bar between the outer hips, so that every hip sits on the torso's geometry.
    bar = (
        f'\n      <geom name="hip_bar_geom" type="capsule" size="0.05" friction="0.9" '
        f'fromto="{xs[0]:g} 0 {-PLANAR_TORSO_HALF:g} {xs[-1]:g} 0 {-PLANAR_TORSO_HALF:g}"/>'
        if legs > 1
        else ""
    )
    body = f"""<body name="torso" pos="0 0 {h:g}">
      <joint name="rootx" type="slide" axis="1 0 0" {root}/>
      <joint name="rootz" type="slide" axis="0 0 1" ref="{h:g}" {root}/>
      <joint name="rooty" type="hinge" axis="0 1 0" {root}/>
      <geom name="torso_geom" type="capsule" size="0.05" friction="0.9"
            fromto="0 0 {PLANAR_TORSO_HALF:g} 0 0 {-PLANAR_TORSO_HALF:g}"/>{bar}{
        "".join(_planar_leg(k, x, t, lg, f) for k, x in enumerate(xs))
    }
    </body>"""
    # Walker2d-v5's defaults; limbs do not collide with each other (conaffinity 0).
    default = """<joint armature="0.01" damping="0.1" limited="true"/>
    <geom type="capsule" conaffinity="0" condim="3" contype="1" density="1000" friction="0.9"
          rgba="0.8 0.6 0.4 1"/>"""
    return _mujoco(
        f"planar_{legs}", 'timestep="0.002"', default, body, _motors(planar_joints(legs), gear)
    )


def quadruped_joints() -> list[str]:
    """The actuated joints of a quadruped, in actuator order (hip, ankle per leg)."""
    return [f"{j}_{leg}" for leg in QUADRUPED_LEGS for j in ("hip", "ankle")]


def _quadruped_leg(leg: str, thigh: float, shin: float) -> str:
    sx, sy, axis, ankle_range = QUADRUPED_LEGS[leg]
    m, t, s = QUADRUPED_MOUNT, QUADRUPED_THIGH * thigh, QUADRUPED_SHIN * shin
    return f"""
      <geom name="{leg}_mount_geom" fromto="0 0 0 {m * sx:g} {m * sy:g} 0"/>
      <body name="{leg}_thigh" pos="{m * sx:g} {m * sy:g} 0">
        <joint name="hip_{leg}" type="hinge" axis="0 0 1" range="-30 30"/>
        <geom name="{leg}_thigh_geom" fromto="0 0 0 {t * sx:g} {t * sy:g} 0"/>
        <body name="{leg}_shin" pos="{t * sx:g} {t * sy:g} 0">
          <joint name="ankle_{leg}" type="hinge" axis="{axis}" range="{ankle_range}"/>
          <geom name="{leg}_shin_geom" fromto="0 0 0 {s * sx:g} {s * sy:g} 0"/>
        </body>
      </body>"""


def quadruped_xml(thigh: float = 1.0, shin: float = 1.0, gear: float = QUADRUPED_GEAR) -> str:
    """The MJCF text of a quadruped (see the module docstring).

    Args:
        thigh: Scale of every thigh's length (Ant's 0.28; the hip mount keeps its length).
        shin: Scale of every shin's length (Ant's 0.57).
        gear: Gear of every motor.
    """
    _check_scales(thigh=thigh, shin=shin, gear=gear)
    legs = "".join(_quadruped_leg(leg, thigh, shin) for leg in QUADRUPED_LEGS)
    body = f"""<body name="torso" pos="0 0 0.75">
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25"/>{legs}
    </body>"""
    # Ant-v5's defaults: light limbs (density 5) that collide only with the floor.
    default = """<joint armature="1" damping="1" limited="true"/>
    <geom type="capsule" size="0.08" conaffinity="0" condim="3" density="5"
          friction="1 0.5 0.5" margin="0.01" rgba="0.8 0.6 0.4 1"/>"""
    return _mujoco("quadruped", 'timestep="0.01"', default, body, _motors(quadruped_joints(), gear))


class PlanarEnv(LocomotionEnv):
    """A planar robot of 1 to 3 legs walking along +x (see the module docstring).

    Args:
        legs, thigh, leg, foot, gear: The body (see ``planar_xml``).
        name: Robot name (default ``Planar-<legs>``).
        obs_mode: ``"graph"`` or ``"flat"``; the flat observation is ``qpos[1:]`` (the
            height stays, as in Hopper and Walker2d), ``qvel``, ``clip(cfrc_ext[1:])``.
        healthy_z_range: Open interval for the torso height; None: the body's default.
        healthy_angle_range: Open interval for the torso pitch (rad); None: the default.
        healthy_state_range: Open interval for every ``qpos[2:]`` and ``qvel``; None: the
            default, (-100, 100) for one leg and unbounded otherwise.
        **kwargs: ``LocomotionEnv``'s arguments (reward weights, ``frame_skip``, ...).
    """

    def __init__(
        self,
        legs: int = 2,
        thigh: float = 1.0,
        leg: float = 1.0,
        foot: float = 1.0,
        gear: float = PLANAR_GEAR,
        *,
        name: str | None = None,
        obs_mode: str = "graph",
        healthy_z_range: tuple[float, float] | None = None,
        healthy_angle_range: tuple[float, float] | None = None,
        healthy_state_range: tuple[float, float] | None = None,
        **kwargs,
    ):
        model = load_model(planar_xml(legs, thigh, leg, foot, gear), from_string=True)
        h = planar_start_height(thigh, leg)
        hopper = legs == 1
        if healthy_z_range is None:
            low, high = WALKER_Z_FRACTIONS
            healthy_z_range = (HOPPER_Z_FRACTION * h, np.inf) if hopper else (low * h, high * h)
        if healthy_angle_range is None:
            healthy_angle_range = (-0.2, 0.2) if hopper else (-1.0, 1.0)
        if healthy_state_range is None:
            healthy_state_range = (-100.0, 100.0) if hopper else (-np.inf, np.inf)
        self.healthy_angle_range = tuple(healthy_angle_range)
        self.healthy_state_range = tuple(healthy_state_range)
        self._pitch_qpos = int(model.jnt_qposadr[model.joint("rooty").id])
        defaults = {
            "frame_skip": 4,
            "ctrl_cost_weight": 1e-3,
            "contact_cost_weight": 0.0,
            "reset_noise_scale": 5e-3,
        }
        super().__init__(
            model,
            name or f"Planar-{legs}",
            obs_mode=obs_mode,
            healthy_z_range=tuple(healthy_z_range),
            **{**defaults, **kwargs},
        )
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}
        if obs_mode == "flat":
            size = (model.nq - 1) + model.nv + 6 * (model.nbody - 1)
            self.observation_space = spaces.Box(-np.inf, np.inf, (size,), dtype=np.float64)

    def _get_obs(self) -> np.ndarray:
        if self.obs_mode == "graph":
            return super()._get_obs()
        d = self.data
        cfrc = np.clip(d.cfrc_ext[1:], -CFRC_CLIP, CFRC_CLIP).ravel()
        return np.concatenate((d.qpos[1:], d.qvel, cfrc))

    def unhealthy_reason(self) -> str | None:
        """``LocomotionEnv``'s reasons, then ``"root_angle"`` and ``"state_range"``."""
        reason = super().unhealthy_reason()
        if reason is not None:
            return reason
        d = self.data
        low, high = self.healthy_angle_range
        if not low < d.qpos[self._pitch_qpos] < high:
            return "root_angle"
        low, high = self.healthy_state_range
        if np.isfinite(low) or np.isfinite(high):
            state = np.concatenate((d.qpos[2:], d.qvel))
            if not ((low < state) & (state < high)).all():
                return "state_range"
        return None


class QuadrupedEnv(LocomotionEnv):
    """An Ant-like quadruped walking along +x (see the module docstring).

    Args:
        thigh, shin, gear: The body (see ``quadruped_xml``).
        name: Robot name (default ``Quadruped``).
        obs_mode: ``"graph"`` or ``"flat"`` (``LocomotionEnv``'s, Ant's layout).
        **kwargs: ``LocomotionEnv``'s arguments; Ant-v5's values are the defaults.
    """

    def __init__(
        self,
        thigh: float = 1.0,
        shin: float = 1.0,
        gear: float = QUADRUPED_GEAR,
        *,
        name: str | None = None,
        obs_mode: str = "graph",
        **kwargs,
    ):
        model = load_model(quadruped_xml(thigh, shin, gear), from_string=True)
        defaults = {
            "frame_skip": 5,
            "ctrl_cost_weight": 0.5,
            "contact_cost_weight": 5e-4,
            "healthy_z_range": QUADRUPED_Z_RANGE,
            "reset_noise_scale": 0.1,
        }
        super().__init__(model, name or "Quadruped", obs_mode=obs_mode, **{**defaults, **kwargs})


def make_planar(
    legs: int, length_scale: float = 1.0, gear_scale: float = 1.0, **kwargs
) -> PlanarEnv:
    """A planar robot whose limbs are all ``length_scale`` times Walker2d's and whose gear
    is ``gear_scale`` times ``PLANAR_GEAR``; ``kwargs`` go to ``PlanarEnv`` and win over
    those body parameters."""
    s = length_scale
    body = {"thigh": s, "leg": s, "foot": s, "gear": PLANAR_GEAR * gear_scale}
    return PlanarEnv(**{"legs": legs, **body, **kwargs})


def make_quadruped(length_scale: float = 1.0, gear_scale: float = 1.0, **kwargs) -> QuadrupedEnv:
    """A quadruped whose thighs and shins are ``length_scale`` times Ant's and whose gear is
    ``gear_scale`` times ``QUADRUPED_GEAR``; ``kwargs`` go to ``QuadrupedEnv``."""
    body = {"thigh": length_scale, "shin": length_scale, "gear": QUADRUPED_GEAR * gear_scale}
    return QuadrupedEnv(**{**body, **kwargs})
