"""The ``turret`` method: TURRET's structured policy on one robot or on a robot set.

``make_policy`` builds a ``TurretPolicy`` for one robot (``turret.nn.structured``) and a
``MultiRobotPolicy`` for several (``turret.nn.multi_robot``, an env id that names a robot
set); the method is registered here, so that neither of them imports the other's users.
"""

from __future__ import annotations

from turret.algos.policy import EnvInfo, MethodSpec, register_method
from turret.nn.config import StructuredConfig
from turret.nn.multi_robot import MultiRobotPolicy
from turret.nn.structured import TurretPolicy, make_turret_policy


def make_policy(env_info: EnvInfo, cfg: StructuredConfig | None = None) -> TurretPolicy:
    """Factory of the ``turret`` method (``factory(env_info, model_config) -> Policy``)."""
    if env_info.robots is not None:  # several robots at once (turret.envs.robot_set)
        return MultiRobotPolicy(env_info.robots, cfg or StructuredConfig())
    return make_turret_policy(env_info, cfg)


register_method(
    MethodSpec(
        name="turret",
        obs_mode="graph",
        config_cls=StructuredConfig,
        factory=make_policy,
        description="TURRET structured policy: GAT propagation + Set Transformer readout "
        "(no transfer)",
    )
)
