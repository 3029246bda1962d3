"""Env ids, ``turret.make`` and Gymnasium registration.

Accepted ids: ``"Centipede-8"`` (any n >= 2), ``"Hopper"``, ``"Walker2d"``,
``"HalfCheetah"``, ``"Ant"``, ``"Humanoid"`` (also as Gymnasium's ``"Hopper-v5"``), the
body variants of ``turret.envs.variants`` (``"Planar-2"``, ``"Quadruped-long-strong"``, see
``VARIANT_GRAMMAR``), the registered Gymnasium ids ``"turret/Centipede-8-v0"``,
``"turret/Hopper-v0"``, ``"turret/Planar-2-v0"``, ..., and a path to any MJCF ``.xml`` file.

Body variant names: ``Planar-<legs>`` (1, 2 or 3 legs) or ``Quadruped``, then at most one
length modifier and then at most one gear modifier, each scaling every limb or every motor
of the default body (``LENGTH_MODIFIERS``, ``GEAR_MODIFIERS``)::

    short = 0.75 x limb lengths    long   = 1.3 x limb lengths
    weak  = 0.5 x motor gear       strong = 1.5 x motor gear
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import itertools
import os
import re

import gymnasium as gym
import numpy as np

from turret.errors import UnknownEnvError

NAMESPACE = "turret"
#: The Gymnasium v5 robots, by name (``turret.envs.standard.STANDARD_ROBOTS``'s keys; named
#: here so that registering them, at ``import turret``, does not import MuJoCo).
STANDARD_NAMES = ("Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid")
MAX_EPISODE_STEPS = 1000
PAPER_CENTIPEDES = (4, 6, 8, 10, 12, 16, 20)
_REGISTERED_CENTIPEDES = range(2, 41)
_CENTIPEDE = re.compile(r"^(?:turret/)?Centipede-(\d+)(?:-v0)?$")

#: Body variants (``turret.envs.variants``): the modifiers a name may carry, and the factor
#: each applies to every limb length or to every motor gear of the family's default body.
PLANAR_LEGS = (1, 2, 3)
LENGTH_MODIFIERS = {"short": 0.75, "long": 1.3}
GEAR_MODIFIERS = {"weak": 0.5, "strong": 1.5}
VARIANT_GRAMMAR = (
    "Planar-<1|2|3>[-short|-long][-weak|-strong] or Quadruped[-short|-long][-weak|-strong] "
    "(short = 0.75x limb lengths, long = 1.3x, weak = 0.5x motor gear, strong = 1.5x)"
)


@dataclasses.dataclass(frozen=True)
class Variant:
    """A body variant parsed from its name (``parse_variant``).

    Attributes:
        name: The canonical name, e.g. ``"Planar-3-short-weak"``.
        legs: Number of legs of a planar robot; None for the quadruped.
        length_scale: Factor on every limb length (``LENGTH_MODIFIERS``).
        gear_scale: Factor on every motor gear (``GEAR_MODIFIERS``).
    """

    name: str
    legs: int | None
    length_scale: float = 1.0
    gear_scale: float = 1.0


def variant_names() -> list[str]:
    """Every body-variant name: each family with no, one or both modifiers."""
    bases = [*(f"Planar-{n}" for n in PLANAR_LEGS), "Quadruped"]
    lengths, gears = ["", *LENGTH_MODIFIERS], ["", *GEAR_MODIFIERS]
    return [
        "-".join(p for p in (b, ln, g) if p)
        for b, ln, g in itertools.product(bases, lengths, gears)
    ]


def _bad_variant(name: str, why: str) -> UnknownEnvError:
    return UnknownEnvError(f"{name!r}: {why}. Body variants are named {VARIANT_GRAMMAR}.")


def _modifiers(name: str, mods: list[str]) -> tuple[str | None, str | None]:
    """The length and the gear modifier of a variant name (None where it has none)."""
    length = gear = None
    for mod in mods:
        if mod in LENGTH_MODIFIERS and length is None and gear is None:
            length = mod
        elif mod in GEAR_MODIFIERS and gear is None:
            gear = mod
        elif mod in LENGTH_MODIFIERS:
            why = "at most one length modifier" if length else f"{mod!r} goes before {gear!r}"
            raise _bad_variant(name, why)
        elif mod in GEAR_MODIFIERS:
            raise _bad_variant(name, "at most one gear modifier")
        else:
            raise _bad_variant(name, f"unknown modifier {mod!r}")
    return length, gear


def parse_variant(name: str) -> Variant | None:
    """The body variant ``name`` names, or None if it is not of a variant family.

    Raises:
        UnknownEnvError: ``name`` starts like a variant (``Planar-``, ``Quadruped``) but
            does not follow ``VARIANT_GRAMMAR``; the message says what is wrong.
    """
    parts = name.removeprefix(f"{NAMESPACE}/").removesuffix("-v0").split("-")
    if parts[0] == "Planar":
        if len(parts) < 2 or not parts[1].isdigit():
            raise _bad_variant(name, "a planar robot's name gives its number of legs")
        legs, mods = int(parts[1]), parts[2:]
        if legs not in PLANAR_LEGS:
            raise _bad_variant(name, f"a planar robot has 1, 2 or 3 legs, not {legs}")
    elif parts[0] == "Quadruped":
        legs, mods = None, parts[1:]
    else:
        return None
    length, gear = _modifiers(name, mods)
    base = "Quadruped" if legs is None else f"Planar-{legs}"
    return Variant(
        name="-".join(p for p in (base, length, gear) if p),
        legs=legs,
        length_scale=LENGTH_MODIFIERS.get(length, 1.0),
        gear_scale=GEAR_MODIFIERS.get(gear, 1.0),
    )


def _centipede_entry(n: int, obs_mode: str = "graph", **kwargs):
    from turret.envs.centipede import make_centipede

    return make_centipede(n, obs_mode=obs_mode, **kwargs)


def _standard_entry(robot: str, obs_mode: str = "graph", **kwargs):
    from turret.envs.standard import make_standard

    return make_standard(robot, obs_mode=obs_mode, **kwargs)


def _variant_entry(robot: str, obs_mode: str = "graph", **kwargs):
    from turret.envs.variants import make_planar, make_quadruped

    v = parse_variant(robot)
    scales = {"length_scale": v.length_scale, "gear_scale": v.gear_scale}
    if v.legs is None:
        return make_quadruped(**scales, name=v.name, obs_mode=obs_mode, **kwargs)
    return make_planar(v.legs, **scales, name=v.name, obs_mode=obs_mode, **kwargs)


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


def _register_variant(name: str) -> str:
    return _register(f"{NAMESPACE}/{name}-v0", "_variant_entry", robot=name)


def register_envs() -> None:
    """Registers every turret robot with Gymnasium (idempotent)."""
    for n in _REGISTERED_CENTIPEDES:
        _register_centipede(n)
    for name in variant_names():
        _register_variant(name)
    for robot in STANDARD_NAMES:
        _register(f"{NAMESPACE}/{robot}-v0", "_standard_entry", robot=robot)
    _register(f"{NAMESPACE}/MJCF-v0", "_mjcf_entry")


#: Examples of each body-variant family that ``list_robots(variants=True)`` shows.
VARIANT_EXAMPLES = (
    ("Planar-1", "planar hopper: torso + 1 leg (thigh, leg, foot), Hopper's rules"),
    ("Planar-2", "planar walker, 2 legs at hips 0.2 apart, Walker2d's rules"),
    ("Planar-3", "planar walker, 3 legs at hips 0.2 apart, Walker2d's rules"),
    ("Planar-2-long", "Planar-2 with 1.3x limb lengths"),
    ("Planar-3-short-weak", "Planar-3 with 0.75x limb lengths and 0.5x motor gear"),
    ("Quadruped", "Ant-like quadruped (hip + ankle per leg), Ant's rules"),
    ("Quadruped-long-strong", "Quadruped with 1.3x leg lengths and 1.5x motor gear"),
)


def list_robots(variants: bool = False) -> list[tuple[str, str]]:
    """``(name, description)`` of the built-in robots.

    Args:
        variants: Also list examples of the body-variant families (``VARIANT_EXAMPLES``;
            every name of ``VARIANT_GRAMMAR`` works). Off by default: the other rows are
            the fixed set of robots that zoo entries are measured against.
    """
    rows = [
        (f"Centipede-{n}", f"NerveNet Centipede, {n} legs (any n >= 2 works)")
        for n in PAPER_CENTIPEDES
    ]
    rows += [
        (r, f"Gymnasium {r}-v5 (model, reward, termination unchanged)") for r in STANDARD_NAMES
    ]
    if variants:
        rows += list(VARIANT_EXAMPLES)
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
    variant = parse_variant(env_id)
    if variant is not None:
        return _register_variant(variant.name), {}
    name = env_id.removeprefix(f"{NAMESPACE}/").removesuffix("-v0").removesuffix("-v5")
    if name in STANDARD_NAMES:
        return f"{NAMESPACE}/{name}-v0", {}
    known = [r for r, _ in list_robots()]
    candidates = [*known, *(f"{k}-v5" for k in STANDARD_NAMES), *variant_names()]
    close = difflib.get_close_matches(env_id, candidates, n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise UnknownEnvError(
        f"unknown env id {env_id!r}.{hint} Known robots: {', '.join(known)} "
        f"(Centipede-n for any n >= 2), the body variants {VARIANT_GRAMMAR}, "
        "or a path to an MJCF .xml file."
    )


def constructor_arguments(env_id: str) -> list[str]:
    """Keyword arguments the env class behind ``env_id`` accepts (reward weights,
    ``healthy_z_range``, ...), following ``**kwargs`` into its base classes.

    ``env_id`` may also be a plain gymnasium id. Used to say what ``--env-kwargs`` may hold.
    """
    from turret.envs.locomotion import LocomotionEnv
    from turret.envs.standard import STANDARD_ROBOTS
    from turret.envs.variants import PlanarEnv, QuadrupedEnv

    # Every turret robot takes ``features`` (a Gymnasium robot's class does not name it)
    # and ``action_gear`` (``TorqueUnits``, applied by ``make``).
    extra = ["features", "action_gear"]
    try:
        gym_id, _ = resolve(env_id)
        name = gym_id.removeprefix(f"{NAMESPACE}/").removesuffix("-v0")
        variant = parse_variant(name)
        if variant is not None:
            cls = QuadrupedEnv if variant.legs is None else PlanarEnv
        else:
            cls = STANDARD_ROBOTS.get(name, LocomotionEnv)
    except UnknownEnvError:
        cls = gym.envs.registration.load_env_creator(gym.spec(env_id).entry_point)
        extra = []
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
    return names + [e for e in extra if e not in names]


def make(env_id: str, obs_mode: str = "graph", **kwargs) -> gym.Env:
    """Makes a turret env: ``turret.make("Centipede-8")``, ``turret.make("Hopper",
    obs_mode="flat")``, ``turret.make("robot.xml", healthy_z_range=(0.3, 2.0))``.

    Args:
        env_id: Robot name, registered id or MJCF path (see the module docstring).
        obs_mode: ``"graph"`` (float32 ``[N, F]`` node features) or ``"flat"``.
        **kwargs: Passed to the env constructor (reward weights, ``render_mode``,
            ``features="descriptors"`` for the node feature set with hardware descriptors,
            ...) and to ``gymnasium.make`` (``max_episode_steps``, ...).
    """
    gym_id, extra = resolve(env_id)
    gear = kwargs.pop("action_gear", None)
    env = gym.make(gym_id, obs_mode=obs_mode, **extra, **kwargs)
    return env if gear is None else TorqueUnits(env, float(gear))


class TorqueUnits(gym.ActionWrapper):
    """Actions in the torque units of another robot: ``action_gear`` (an env argument)
    makes action ``a`` on actuator ``j`` the torque ``a * action_gear``, that is the env's
    action ``a * action_gear / gear_j`` (clipped to the actuator's range as always).

    A policy trained on Hopper (gear 200) acts on Walker2d (gear 100) with the torques it
    learned under ``--env-kwargs '{"action_gear": 200}'``: the same action, twice the
    command, up to Walker2d's limit.
    """

    def __init__(self, env: gym.Env, action_gear: float):
        super().__init__(env)
        if not action_gear > 0:
            raise ValueError(f"action_gear must be a positive gear, got {action_gear}")
        gears = env.unwrapped.model.actuator_gear[:, 0]
        self.scale = (action_gear / gears).astype(np.float64)
        self.action_gear = action_gear

    def action(self, action):
        space = self.env.action_space
        return np.clip(np.asarray(action, dtype=np.float64) * self.scale, space.low, space.high)
