"""Gymnasium's MuJoCo v5 robots (Hopper, Walker2d, HalfCheetah, Ant, Humanoid) as graphs.

Models, rewards and terminations are Gymnasium's own: in flat mode the env *is*
Gymnasium's env class; in graph mode a thin subclass replaces only ``_get_obs`` (and the
observation space) with the morphology's node features, so the flat observation is not
computed at all and the graph env costs no more than Gymnasium's.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

from turret.envs.features import BASE
from turret.envs.morphology import NodeFeatures, extract_morphology
from turret.errors import ConfigError

#: Robot name -> Gymnasium v5 env class.
STANDARD_ROBOTS: dict[str, type[MujocoEnv]] = {
    "Hopper": HopperEnv,
    "Walker2d": Walker2dEnv,
    "HalfCheetah": HalfCheetahEnv,
    "Ant": AntEnv,
    "Humanoid": HumanoidEnv,
}


@functools.cache
def _graph_class(base: type[MujocoEnv]) -> type[MujocoEnv]:
    """A subclass of ``base`` whose observations are node features ``[N, F]``."""

    def _get_obs(self):
        return self._features(self.data)

    def reset_model(self):
        base.reset_model(self)
        # cfrc_ext is stale after a reset until mj_rnePostConstraint runs again.
        mujoco.mj_rnePostConstraint(self.model, self.data)
        return self._get_obs()

    return type(
        f"Graph{base.__name__}", (base,), {"_get_obs": _get_obs, "reset_model": reset_model}
    )


def make_standard(name: str, obs_mode: str = "graph", features: str = BASE, **kwargs) -> MujocoEnv:
    """Builds a Gymnasium v5 robot; ``kwargs`` go to Gymnasium's constructor unchanged.

    Args:
        features: Node feature set of the graph observation (``turret.envs.features``).
    """
    if obs_mode not in ("graph", "flat"):
        raise ConfigError(f"obs_mode must be 'graph' or 'flat', got {obs_mode!r}.")
    base = STANDARD_ROBOTS[name]
    env = (_graph_class(base) if obs_mode == "graph" else base)(**kwargs)
    # MujocoEnv.__init__ neither resets nor observes, so the graph parts can follow it.
    env.morphology = extract_morphology(env.model, name, features)
    env.obs_mode = obs_mode
    if obs_mode == "graph":
        env._features = NodeFeatures(env.model, env.morphology)
        shape = (env.morphology.num_nodes, env.morphology.feature_dim)
        env.observation_space = spaces.Box(-np.inf, np.inf, shape, dtype=np.float32)
    return env
