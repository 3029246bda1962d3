"""Several robots in one batch of envs: robot sets, padded observations and actions.

One structured policy can train on several robots at once (``turret train --env Hopper
--env Ant``, the id ``Hopper+Ant``, or a named set of ``ROBOT_SETS``). The run's envs are
split between the robots in equal shares (``RobotSet.env_robots``). Each env's graph
observation ``[N_k, F]`` is padded with zero nodes to the set's largest ``N`` and gets one
row more, the *header*, whose first slot holds the robot's index in the set, so that a
shuffled minibatch still knows which robot each sample comes from:

    obs[:N]     node observations; rows N_k .. N - 1 of robot k are zeros
    obs[N, 0]   k, the robot's index in the set (a float; the rest of the row is 0)

Actions are padded the same way to ``A = N - 1``: robot ``k`` acts on its first ``A_k``.
Node ``a + 1`` is actuator ``a``'s joint in every turret robot (docs/spec.md §2), so the
padding at the end keeps every robot's actions on its own joints. ``RobotSet`` also gives
the masks a policy needs (which nodes and actions of a padded sample are real).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from turret.envs.morphology import Morphology
from turret.errors import ConfigError

#: Joins the robots of a set in one env id: ``Hopper+Ant``.
SEPARATOR = "+"

#: Named robot sets (``turret train --env universal``).
ROBOT_SETS: dict[str, tuple[str, ...]] = {
    # No Walker2d, Humanoid or Centipede, nor a Planar-2 (Walker2d's body plan): each of
    # the three is a body the set never saw. One and three planar legs, two quadrupeds.
    "universal": (
        "Hopper", "HalfCheetah", "Ant", "Planar-1-long", "Planar-3", "Planar-3-short-weak",
        "Quadruped", "Quadruped-long-strong",
    ),
    # Every named robot of each family, for users who want one policy for all of them.
    "everything": (
        "Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid", "Centipede-4", "Centipede-6",
        "Centipede-8", "Planar-1", "Planar-2", "Planar-3", "Quadruped",
    ),
}  # fmt: skip


def robot_names(env_id: str) -> tuple[str, ...] | None:
    """The robots of a set's id (``"Hopper+Ant"`` or a ``ROBOT_SETS`` name); None for one
    robot.

    Raises:
        ConfigError: an empty name in ``A+B``, a robot named twice, or a set of one robot.
    """
    if env_id in ROBOT_SETS:
        return ROBOT_SETS[env_id]
    if SEPARATOR not in env_id:
        return None
    names = tuple(n.strip() for n in env_id.split(SEPARATOR))
    if "" in names:
        raise ConfigError(f"robot set {env_id!r} has an empty name; write A+B+C")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(
            f"robot set {env_id!r} names {', '.join(twice)} twice; every robot of a set gets "
            "an equal share of the envs already"
        )
    if len(names) < 2:
        raise ConfigError(f"robot set {env_id!r} has one robot; train on it with --env alone")
    return names


@dataclasses.dataclass(frozen=True, eq=False)
class RobotSet:
    """The robots of one multi-robot run and their padded layout.

    Attributes:
        names: ``[K]`` env ids, in the order of their index.
        morphologies: ``[K]`` their graphs.
    """

    names: tuple[str, ...]
    morphologies: tuple[Morphology, ...]

    @classmethod
    def build(cls, names: tuple[str, ...], env_kwargs: dict[str, Any] | None = None) -> RobotSet:
        """Makes each robot once to read its graph.

        Raises:
            ConfigError: the robots read different node feature sets.
            UnknownEnvError: a name is no robot.
        """
        morphologies = []
        for name in names:
            env = _graph_env(name, env_kwargs)
            morphologies.append(env.unwrapped.morphology)
            env.close()
        robots = cls(tuple(names), tuple(morphologies))
        widths = {m.features for m in morphologies}
        if len(widths) > 1:
            raise ConfigError(
                f"the robots of a set must read one node feature set; got "
                f"{dict(zip(names, (m.features for m in morphologies), strict=True))}"
            )
        return robots

    @property
    def num_robots(self) -> int:
        return len(self.names)

    @property
    def max_nodes(self) -> int:
        """``N``: the most nodes of any robot of the set."""
        return max(m.num_nodes for m in self.morphologies)

    @property
    def max_actions(self) -> int:
        """``A = N - 1``: the padded action width."""
        return self.max_nodes - 1

    @property
    def feature_dim(self) -> int:
        return self.morphologies[0].feature_dim

    @property
    def obs_shape(self) -> tuple[int, int]:
        """``(N + 1, F)``: the nodes and the header row."""
        return self.max_nodes + 1, self.feature_dim

    def node_mask(self) -> np.ndarray:
        """Bool ``[K, N]``: ``mask[k, n]`` True where node ``n`` is one of robot ``k``'s."""
        counts = np.array([m.num_nodes for m in self.morphologies])
        return np.arange(self.max_nodes)[None, :] < counts[:, None]

    def action_mask(self) -> np.ndarray:
        """Bool ``[K, A]``: True for robot ``k``'s own actions."""
        return self.node_mask()[:, 1:]

    def adjacency(self) -> np.ndarray:
        """Bool ``[K, N, N]``: each robot's adjacency (self loops) padded with empty rows."""
        out = np.zeros((self.num_robots, self.max_nodes, self.max_nodes), dtype=bool)
        for k, m in enumerate(self.morphologies):
            out[k, : m.num_nodes, : m.num_nodes] = m.adjacency(self_loops=True)
        return out

    def env_robots(self, num_envs: int) -> np.ndarray:
        """``[E]`` the robot index of each env: equal shares, in blocks (env ``i`` is robot
        ``i // (E / K)``).

        Raises:
            ConfigError: ``num_envs`` is not a multiple of the number of robots.
        """
        k = self.num_robots
        if num_envs % k:
            raise ConfigError(
                f"--num-envs {num_envs} cannot be split equally between {k} robots "
                f"({', '.join(self.names)}); use a multiple of {k}, e.g. {k * max(1, num_envs // k)}"
            )
        return np.repeat(np.arange(k), num_envs // k)

    def index(self, name: str) -> int | None:
        """The index of robot ``name`` in the set (by env id or graph name), or None."""
        for k, (n, m) in enumerate(zip(self.names, self.morphologies, strict=True)):
            if name in (n, m.name):
                return k
        return None

    def to_dict(self) -> dict[str, Any]:
        """JSON for ``model.json`` (``from_dict`` rebuilds it without any env)."""
        return {"names": list(self.names), "morphologies": [m.to_dict() for m in self.morphologies]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotSet:
        morphologies = tuple(Morphology.from_dict(m) for m in d["morphologies"])
        return cls(tuple(d["names"]), morphologies)


def split_header(obs: Any) -> tuple[Any, Any]:
    """``(nodes [..., N, F], robot index [...])`` of padded observations ``[..., N + 1, F]``
    (numpy or torch; the index as the header's float)."""
    return obs[..., :-1, :], obs[..., -1, 0]


class PaddedRobot(gym.Wrapper):
    """One robot of a set, with the set's padded observation and action spaces.

    Args:
        env: The robot's graph-observation env.
        index: Its index in ``robots``.
        robots: The set.
    """

    def __init__(self, env: gym.Env, index: int, robots: RobotSet):
        super().__init__(env)
        self.index, self.robots = index, robots
        self.num_nodes = robots.morphologies[index].num_nodes
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, robots.obs_shape, np.float32)
        low = np.full(robots.max_actions, -1.0, dtype=np.float32)
        high = np.ones(robots.max_actions, dtype=np.float32)
        low[: self.num_nodes - 1] = env.action_space.low
        high[: self.num_nodes - 1] = env.action_space.high
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)

    def _pad(self, obs: np.ndarray) -> np.ndarray:
        out = np.zeros(self.robots.obs_shape, dtype=np.float32)
        out[: self.num_nodes] = obs
        out[-1, 0] = self.index
        return out

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._pad(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action[: self.num_nodes - 1])
        return self._pad(obs), reward, terminated, truncated, info


def _graph_env(name: str, env_kwargs: dict[str, Any] | None) -> gym.Env:
    """Robot ``name`` with graph observations, as a run makes its envs."""
    from turret.envs.registry import make

    return make(name, obs_mode="graph", disable_env_checker=True, **dict(env_kwargs or {}))


def make_robot_env(
    robots: RobotSet, index: int, env_kwargs: dict[str, Any] | None = None
) -> PaddedRobot:
    """Robot ``index`` of the set as an env of the set's batch."""
    return PaddedRobot(_graph_env(robots.names[index], env_kwargs), index, robots)
