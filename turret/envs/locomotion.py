"""A MuJoCo locomotion environment for any MJCF robot: Centipede-n and user models.

Reward per step (every weight a constructor argument, every term reported in ``info``)::

    reward = forward_reward_weight * x_velocity(forward_body)
           + healthy_reward                      (while healthy)
           - ctrl_cost_weight * sum(action ** 2)
           - contact_cost_weight * sum(clip(cfrc_ext, -1, 1) ** 2)

Termination: a non-finite state (or MuJoCo's instability auto-reset), or an unhealthy
state when ``terminate_when_unhealthy``: the root height leaves ``healthy_z_range``, or
a robot-specific ``health_check`` (Centipede's torso rules) fails. Time limits are
handled by Gymnasium's ``TimeLimit`` wrapper added at registration.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from turret.envs.features import BASE
from turret.envs.morphology import CFRC_CLIP, Morphology, NodeFeatures, extract_morphology
from turret.errors import ConfigError, MJCFNotFoundError, UnsupportedModelError

#: ``health_check(data) -> reason or None``: why the state is unhealthy, or None.
HealthCheck = Callable[[mujoco.MjData], "str | None"]


def load_model(xml: str | os.PathLike, *, from_string: bool = False) -> mujoco.MjModel:
    """Compiles an MJCF file (or string) and turns MuJoCo's errors into clear ones.

    Raises:
        MJCFNotFoundError: the file does not exist.
        UnsupportedModelError: the XML does not parse or compile.
    """
    if from_string:
        try:
            return mujoco.MjModel.from_xml_string(str(xml))
        except ValueError as e:
            raise UnsupportedModelError(f"the generated MJCF does not compile: {e}") from e
    path = os.fspath(xml)
    if not os.path.isfile(path):
        raise MJCFNotFoundError(
            f"MJCF file not found: '{path}'. Pass the path of an existing MuJoCo .xml model "
            "(relative paths are taken from the current directory), or a robot name from "
            "`turret robots`."
        )
    try:
        return mujoco.MjModel.from_xml_path(path)
    except ValueError as e:
        raise UnsupportedModelError(
            f"'{path}' is not a valid MJCF model: {str(e).strip()}. Fix the XML so that "
            "`python -m mujoco.viewer --mjcf PATH` (or mujoco.MjModel.from_xml_path) loads it."
        ) from e


class LocomotionEnv(gym.Env):
    """Forward-locomotion task on a compiled MuJoCo model, with graph or flat observations.

    Args:
        model: The compiled model (see ``load_model``); its root body and motor-actuated
            hinge joints define the morphology graph.
        name: Robot name, used in the morphology and in error messages.
        obs_mode: ``"graph"`` gives float32 ``[N, F]`` node features; ``"flat"`` gives
            ``qpos[2:], qvel, clip(cfrc_ext[1:], -1, 1)`` (float64).
        features: Node feature set of the graph observation (``turret.envs.features``):
            ``"base"`` (``F = 33``) or ``"descriptors"`` (``F = 47``, the base slots plus
            static hardware descriptors). Recorded in the morphology; the flat
            observation does not depend on it.
        frame_skip: MuJoCo steps per env step.
        forward_reward_weight: Weight of the forward x-velocity.
        healthy_reward: Alive bonus per step while healthy.
        ctrl_cost_weight: Weight of ``sum(action ** 2)``.
        contact_cost_weight: Weight of ``sum(clip(cfrc_ext, -1, 1) ** 2)`` over all bodies.
        healthy_z_range: ``(low, high)`` open interval for the root body's height, or None.
        terminate_when_unhealthy: End the episode when unhealthy.
        reset_noise_scale: ``qpos += U(-s, s)``, ``qvel += s * N(0, 1)`` at reset.
        forward_body: Body whose x-velocity is rewarded (default: the root body).
        health_check: Extra robot-specific health rule (see ``HealthCheck``).
        resample_until_healthy: Redraw the reset noise until the state is healthy.
        render_mode: ``"rgb_array"``, ``"depth_array"``, ``"human"`` or None.
    """

    metadata: ClassVar[dict] = {
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 20,
    }

    def __init__(
        self,
        model: mujoco.MjModel,
        name: str = "robot",
        *,
        obs_mode: str = "graph",
        features: str = BASE,
        frame_skip: int = 5,
        forward_reward_weight: float = 1.0,
        healthy_reward: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        contact_cost_weight: float = 0.0,
        healthy_z_range: tuple[float, float] | None = None,
        terminate_when_unhealthy: bool = True,
        reset_noise_scale: float = 0.1,
        forward_body: str | None = None,
        health_check: HealthCheck | None = None,
        resample_until_healthy: bool = False,
        render_mode: str | None = None,
    ):
        if obs_mode not in ("graph", "flat"):
            raise ConfigError(f"obs_mode must be 'graph' or 'flat', got {obs_mode!r}.")
        if frame_skip < 1:
            raise ConfigError(f"frame_skip must be >= 1, got {frame_skip}.")
        if healthy_z_range is not None and not healthy_z_range[0] < healthy_z_range[1]:
            raise ConfigError(
                f"healthy_z_range must be (low, high), low < high; got {healthy_z_range}."
            )
        self.model = model
        self.data = mujoco.MjData(model)
        self.morphology: Morphology = extract_morphology(model, name, features)
        self.obs_mode = obs_mode
        self.frame_skip = frame_skip
        self.forward_reward_weight = forward_reward_weight
        self.healthy_reward = healthy_reward
        self.ctrl_cost_weight = ctrl_cost_weight
        self.contact_cost_weight = contact_cost_weight
        self.healthy_z_range = healthy_z_range
        self.terminate_when_unhealthy = terminate_when_unhealthy
        self.reset_noise_scale = reset_noise_scale
        self.health_check = health_check
        self.resample_until_healthy = resample_until_healthy
        self.render_mode = render_mode
        root = self.morphology.root_body
        if forward_body is None:
            self._forward_body = root
        else:
            self._forward_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, forward_body)
            if self._forward_body < 0:
                raise ConfigError(f"forward_body {forward_body!r} is not a body of the model.")
        self._features = NodeFeatures(model, self.morphology)
        self.init_qpos = model.qpos0.copy()
        self.init_qvel = np.zeros(model.nv)

        lo, hi = model.actuator_ctrlrange.T.astype(np.float32)
        limited = model.actuator_ctrllimited.astype(bool)
        lo, hi = np.where(limited, lo, -np.inf), np.where(limited, hi, np.inf)
        self.action_space = spaces.Box(
            lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32
        )
        if obs_mode == "graph":
            shape = (self.morphology.num_nodes, self.morphology.feature_dim)
            self.observation_space = spaces.Box(-np.inf, np.inf, shape, dtype=np.float32)
        else:
            size = (model.nq - 2) + model.nv + 6 * (model.nbody - 1)
            self.observation_space = spaces.Box(-np.inf, np.inf, (size,), dtype=np.float64)
        self._renderer = None

    @property
    def dt(self) -> float:
        return self.model.opt.timestep * self.frame_skip

    # ----------------------------------------------------------------- observation
    def _get_obs(self) -> np.ndarray:
        if self.obs_mode == "graph":
            return self._features(self.data)
        d = self.data
        cfrc = np.clip(d.cfrc_ext[1:], -CFRC_CLIP, CFRC_CLIP).ravel()
        return np.concatenate((d.qpos[2:], d.qvel, cfrc))

    # ----------------------------------------------------------------- health
    def unhealthy_reason(self) -> str | None:
        """Why the current state is unhealthy (``"non_finite"``, ``"root_height"`` or the
        robot's own rule), or None if it is healthy."""
        d = self.data
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            return "non_finite"
        if self.healthy_z_range is not None:
            z = d.xpos[self.morphology.root_body, 2]
            if not self.healthy_z_range[0] < z < self.healthy_z_range[1]:
                return "root_height"
        return self.health_check(d) if self.health_check is not None else None

    # ----------------------------------------------------------------- dynamics
    _BAD_STATE_WARNINGS = (
        mujoco.mjtWarning.mjWARN_BADQPOS,
        mujoco.mjtWarning.mjWARN_BADQVEL,
        mujoco.mjtWarning.mjWARN_BADQACC,
    )

    def _instability_count(self) -> int:
        """How often MuJoCo has met a NaN/inf/huge state and reset the data itself."""
        return sum(self.data.warning[w].number for w in self._BAD_STATE_WARNINGS)

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.model.nu,):
            raise ValueError(f"action must have shape ({self.model.nu},), got {action.shape}.")
        d = self.data
        x_before = d.xpos[self._forward_body, 0]
        bad_before = self._instability_count()
        d.ctrl[:] = action
        mujoco.mj_step(self.model, d, nstep=self.frame_skip)
        # cfrc_ext is only filled by mj_rnePostConstraint (MuJoCo >= 2.0).
        mujoco.mj_rnePostConstraint(self.model, d)
        x_velocity = (d.xpos[self._forward_body, 0] - x_before) / self.dt

        unstable = self._instability_count() > bad_before
        reason = "non_finite" if unstable else self.unhealthy_reason()
        healthy = reason is None
        cfrc = np.clip(d.cfrc_ext, -CFRC_CLIP, CFRC_CLIP)
        terms = {
            "reward_forward": self.forward_reward_weight * x_velocity,
            "reward_survive": self.healthy_reward if healthy else 0.0,
            "reward_ctrl": -self.ctrl_cost_weight * float(np.square(action).sum()),
            "reward_contact": -self.contact_cost_weight * float(np.square(cfrc).sum()),
        }
        reward = float(sum(terms.values()))
        terminated = reason == "non_finite" or (not healthy and self.terminate_when_unhealthy)
        if not np.isfinite(reward):
            reward, terminated, reason = 0.0, True, "non_finite"
        info = {
            **terms,
            "x_position": float(d.xpos[self._forward_body, 0]),
            "x_velocity": float(x_velocity),
            "unhealthy_reason": reason,
        }
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, terminated, False, info

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Sets the physics state and recomputes derived quantities (incl. cfrc_ext)."""
        d = self.data
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        if self.model.na:
            d.act[:] = 0
        mujoco.mj_forward(self.model, d)
        mujoco.mj_rnePostConstraint(self.model, d)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        s = self.reset_noise_scale
        for _ in range(1000):
            qpos = self.init_qpos + self.np_random.uniform(-s, s, size=self.model.nq)
            qvel = self.init_qvel + s * self.np_random.standard_normal(self.model.nv)
            self.set_state(qpos, qvel)
            if not self.resample_until_healthy or self.unhealthy_reason() is None:
                break
        else:
            raise UnsupportedModelError(
                f"{self.morphology.name}: no healthy initial state in 1000 draws; widen the "
                "health limits or lower reset_noise_scale."
            )
        return self._get_obs(), {"x_position": float(self.data.xpos[self._forward_body, 0])}

    # ----------------------------------------------------------------- rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'.")
            return None
        if self._renderer is None:
            from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

            self._renderer = MujocoRenderer(self.model, self.data)
        return self._renderer.render(self.render_mode)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
