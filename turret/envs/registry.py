"""Env ids, ``turret.make`` and Gymnasium registration.

Accepted ids: ``"Centipede-8"`` (any n >= 2), ``"Hopper"``, ``"Walker2d"``,
``"HalfCheetah"``, ``"Ant"``, ``"Humanoid"`` (also as Gymnasium's ``"Hopper-v5"``), the
registered Gymnasium ids ``"turret/Centipede-8-v0"``, ``"turret/Hopper-v0"``, ..., and a
path to any MJCF ``.xml`` file.
"""

from __future__ import annotations

import difflib
import inspect
import os
import re

import gymnasium as gym

from turret.errors import UnknownEnvError

NAMESPACE = "turret"
#: The Gymnasium v5 robots, by name (``turret.envs.standard.STANDARD_ROBOTS``'s keys; named
#: here so that registering them, at ``import turret``, does not import MuJoCo).
STANDARD_NAMES = ("Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid")
MAX_EPISODE_STEPS = 1000
PAPER_CENTIPEDES = (4, 6, 8, 10, 12, 16, 20)
_REGISTERED_CENTIPEDES = range(2, 41)
_CENTIPEDE = re.compile(r"^(?:turret/)?Centipede-(\d+)(?:-v0)?$")


def _centipede_entry(n: int, obs_mode: str = "graph", **kwargs):
    from turret.envs.centipede import make_centipede

    return make_centipede(n, obs_mode=obs_mode, **kwargs)


def _standard_entry(robot: str, obs_mode: str = "graph", **kwargs):
    from turret.envs.standard import make_standard

    return make_standard(robot, obs_mode=obs_mode, **kwargs)


def _mjcf_entry(path: str, obs_mode: str = "graph", **kwargs):
    from turret.envs.locomotion import LocomotionEnv, load_model

    name = os.path.splitext(os.path.basename(path))[0]
    return LocomotionEnv(load_model(path), name, obs_mode=obs_mode, **kwargs)


def _register(env_id: str, entry: str, **kwargs) -> str:
    """Registers ``env_id`` once (importing turret twice must not re-register)."""
    if env_id not in gym.registry:
        gym.register(
            env_id,
            entry_point=f"turret.envs.registry:{entry}",
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs=kwargs,
        )
    return env_id


def _register_centipede(n: int) -> str:
    return _register(f"{NAMESPACE}/Centipede-{n}-v0", "_centipede_entry", n=n)


def register_envs() -> None:
    """Registers every turret robot with Gymnasium (idempotent)."""
    for n in _REGISTERED_CENTIPEDES:
        _register_centipede(n)
    for robot in STANDARD_NAMES:
        _register(f"{NAMESPACE}/{robot}-v0", "_standard_entry", robot=robot)
    _register(f"{NAMESPACE}/MJCF-v0", "_mjcf_entry")


def list_robots() -> list[tuple[str, str]]:
    """``(name, description)`` of the built-in robots."""
    rows = [
        (f"Centipede-{n}", f"NerveNet Centipede, {n} legs (any n >= 2 works)")
        for n in PAPER_CENTIPEDES
    ]
    rows += [
        (r, f"Gymnasium {r}-v5 (model, reward, termination unchanged)") for r in STANDARD_NAMES
    ]
    return rows


def is_mjcf_path(env_id: str) -> bool:
    return env_id.lower().endswith(".xml")


def resolve(env_id: str) -> tuple[str, dict]:
    """Maps a turret env id to ``(gymnasium id, extra kwargs)``.

    Raises:
        UnknownEnvError: the id names no robot; the message lists close matches.
    """
    if is_mjcf_path(env_id):
        return f"{NAMESPACE}/MJCF-v0", {"path": env_id}
    match = _CENTIPEDE.match(env_id)
    if match:
        n = int(match.group(1))
        if n < 2:
            raise UnknownEnvError(
                f"Centipede-{n}: a Centipede needs n >= 2 legs, e.g. Centipede-4."
            )
        return _register_centipede(n), {}
    name = env_id.removeprefix(f"{NAMESPACE}/").removesuffix("-v0").removesuffix("-v5")
    if name in STANDARD_NAMES:
        return f"{NAMESPACE}/{name}-v0", {}
    known = [r for r, _ in list_robots()]
    close = difflib.get_close_matches(env_id, [*known, *(f"{k}-v5" for k in STANDARD_NAMES)], n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise UnknownEnvError(
        f"unknown env id {env_id!r}.{hint} Known robots: {', '.join(known)} "
        "(Centipede-n for any n >= 2), or a path to an MJCF .xml file."
    )


def constructor_arguments(env_id: str) -> list[str]:
    """Keyword arguments the env class behind ``env_id`` accepts (reward weights,
    ``healthy_z_range``, ...), following ``**kwargs`` into its base classes.

    ``env_id`` may also be a plain gymnasium id. Used to say what ``--env-kwargs`` may hold.
    """
    from turret.envs.locomotion import LocomotionEnv
    from turret.envs.standard import STANDARD_ROBOTS

    try:
        gym_id, _ = resolve(env_id)
        name = gym_id.removeprefix(f"{NAMESPACE}/").removesuffix("-v0")
        cls = STANDARD_ROBOTS.get(name, LocomotionEnv)
    except UnknownEnvError:
        cls = gym.envs.registration.load_env_creator(gym.spec(env_id).entry_point)
    skip = {"self", "model", "name", "obs_mode"}  # set by turret.make itself
    names: list[str] = []
    for klass in getattr(cls, "__mro__", (cls,)):
        if klass is object or "__init__" not in vars(klass):
            continue
        params = inspect.signature(vars(klass)["__init__"]).parameters.values()
        kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        names += [p.name for p in params if p.kind in kinds and p.name not in {*skip, *names}]
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
            break
    return names


def make(env_id: str, obs_mode: str = "graph", **kwargs) -> gym.Env:
    """Makes a turret env: ``turret.make("Centipede-8")``, ``turret.make("Hopper",
    obs_mode="flat")``, ``turret.make("robot.xml", healthy_z_range=(0.3, 2.0))``.

    Args:
        env_id: Robot name, registered id or MJCF path (see the module docstring).
        obs_mode: ``"graph"`` (float32 ``[N, F]`` node features) or ``"flat"``.
        **kwargs: Passed to the env constructor (reward weights, ``render_mode``, ...)
            and to ``gymnasium.make`` (``max_episode_steps``, ...).
    """
    gym_id, extra = resolve(env_id)
    return gym.make(gym_id, obs_mode=obs_mode, **extra, **kwargs)
