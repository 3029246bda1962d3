"""The ``Policy`` protocol that every method implements, and the information it is built from.

PPO never looks inside a policy: it calls ``distribution`` and ``value`` on raw
observations and updates ``obs_normalizer`` with the raw rollout batch. The MLP baseline,
the TURRET structured network, the transfer wrapper and later baselines all plug in here.

Optional hook: a policy that defines ``set_training_progress(fraction: float)`` is told,
before each update's rollout, the fraction of training done (``0`` at the start, ``< 1``
at the last update); a transfer policy drives its ``p`` schedule from it. A policy that
defines ``training_metrics() -> dict[str, float]`` has those values logged every update.
Both must be functions of the training state alone so that a resumed run matches.
A policy that defines ``rollout_aux(obs [B, ...]) -> Tensor [B, K] | None`` computes
per-sample inputs once per rollout (a transfer's frozen sources); PPO shuffles them with
their samples and passes them to ``evaluate_actions(obs, actions, aux)``. A policy that
defines ``auxiliary_loss(obs [B, ...], aux [B, K] | None) -> Tensor | None`` has that scalar
added to each minibatch's PPO loss, right after ``evaluate_actions`` on the same ``obs`` (CAT's
losses, a transfer's distillation).

Methods are registered by name with ``register_method(MethodSpec(...))``; ``get_method``
finds them (see ``BUILTIN_METHOD_MODULES``), also by another name (``METHOD_ALIASES``:
``mlp`` is the MLP baseline, whose name in configs and run directories is ``ppo``).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any, Literal, Protocol, runtime_checkable

import torch
from torch import Tensor
from torch.distributions import Normal

from turret.algos.normalize import RunningNorm
from turret.envs.morphology import Morphology
from turret.envs.robot_set import RobotSet
from turret.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class EnvInfo:
    """What a policy factory needs to know about its environment."""

    env_id: str
    """The turret env id the policy acts in."""
    obs_shape: tuple[int, ...]
    """Observation shape: ``(D,)`` flat or ``(N, F)`` graph."""
    action_dim: int
    """Number of actuators ``A``."""
    morphology: Morphology | None
    """The robot's graph (edges, node types); used by structured policies. ``None`` for an
    env without one (e.g. a plain gymnasium task), which only flat methods accept."""
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Env constructor arguments the env was made with (``RunConfig.env_kwargs``)."""
    robots: RobotSet | None = None
    """The robots of a multi-robot run (``env_id`` names a set; ``morphology`` is its first
    robot's), or None for one robot."""


@runtime_checkable
class Policy(Protocol):
    """A Gaussian actor-critic over raw observations ``[B, *obs_shape]``."""

    obs_normalizer: RunningNorm

    def distribution(self, obs: Tensor) -> Normal:
        """Action distribution with mean and std of shape ``[B, A]``."""
        ...

    def value(self, obs: Tensor) -> Tensor:
        """State values ``[B]``."""
        ...


# --------------------------------------------------------------------------- methods

#: Modules that register the built-in methods when imported (``register_method`` at module
#: level). ``get_method`` imports them on first use, so importing this file stays cheap
#: and free of import cycles. Add a module here to make its method known by name.
BUILTIN_METHOD_MODULES: list[str] = [
    "turret.algos.mlp_policy",
    "turret.nn.turret_method",
    "turret.nn.nervenet",
    "turret.nn.swat",
    "turret.transfer.sources",
    "turret.transfer.cat",
]


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """A training method: how to build its policy and what observations it reads."""

    name: str
    """Name used on the command line and in run directories (``"ppo"``, ``"turret"``)."""
    obs_mode: Literal["flat", "graph"]
    """Observation layout the policy consumes; passed to ``turret.make``."""
    config_cls: type
    """Frozen dataclass of the model's hyperparameters; ``config_cls()`` is the default."""
    factory: Callable[[EnvInfo, Any], Policy]
    """``factory(env_info, model_config) -> Policy``."""
    description: str = ""
    """One line for ``--help`` and listings."""


_METHODS: dict[str, MethodSpec] = {}

#: Other names of registered methods -> their names. The MLP baseline trains with PPO as
#: every method does, so ``mlp`` names it; ``ppo`` stays its name in saved configs.
METHOD_ALIASES: dict[str, str] = {"mlp": "ppo"}


def register_method(spec: MethodSpec, *, overwrite: bool = False) -> MethodSpec:
    """Makes ``spec`` available to ``get_method(spec.name)``; returns it."""
    if not dataclasses.is_dataclass(spec.config_cls):
        raise TypeError(f"method {spec.name!r}: config_cls must be a dataclass")
    if spec.name in _METHODS and not overwrite and _METHODS[spec.name] is not spec:
        raise ValueError(f"method {spec.name!r} is already registered")
    _METHODS[spec.name] = spec
    return spec


def _import_builtins() -> None:
    for module in BUILTIN_METHOD_MODULES:
        importlib.import_module(module)


def list_methods() -> list[str]:
    """Names of all registered methods, sorted."""
    _import_builtins()
    return sorted(_METHODS)


def get_method(name: str) -> MethodSpec:
    """The registered method called ``name`` (or an alias of it: ``METHOD_ALIASES``).

    Raises:
        ConfigError: no method of that name; the message lists the known ones.
    """
    _import_builtins()
    spec = _METHODS.get(METHOD_ALIASES.get(name, name))
    if spec is None:
        aliases = {target: alias for alias, target in METHOD_ALIASES.items()}
        names = sorted(f"{aliases[n]} (= {n})" if n in aliases else n for n in _METHODS)
        raise ConfigError(f"unknown method {name!r}; known methods: {', '.join(names) or '-'}")
    return spec


def evaluate_actions(
    policy: Policy, obs: Tensor, actions: Tensor, aux: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """``(log_prob [B], entropy [B], value [B])`` of ``actions [B, A]`` in raw ``obs``.

    A policy may define ``evaluate_actions(obs, actions)`` itself to share work between
    actor and critic (normalise once); otherwise ``distribution`` and ``value`` are used.
    ``aux [B, K]`` is what the policy's optional ``rollout_aux(obs)`` returned for these
    samples (passed only when it is not None).
    """
    if aux is not None:
        return policy.evaluate_actions(obs, actions, aux)
    if hasattr(policy, "evaluate_actions"):
        return policy.evaluate_actions(obs, actions)
    dist = policy.distribution(obs)
    return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), policy.value(obs)


@dataclasses.dataclass(frozen=True)
class RolloutEvaluation:
    """What PPO needs of a rollout before its epochs, from ``evaluate_rollout``."""

    aux: Tensor | None
    """``[T*E, K]`` from the policy's ``rollout_aux``, or None (no hook, or it declined)."""
    log_probs: Tensor
    """``[T*E]`` log-probabilities of the rollout's actions."""
    values: Tensor
    """``[T, E]`` ``V(s_t)``."""
    next_values: Tensor
    """``[T, E]`` ``V(s_{t+1})`` of the observation after each step (the final one where
    an episode ended)."""


@torch.no_grad()
def evaluate_rollout(
    policy: Policy,
    obs: Tensor,
    actions: Tensor,
    next_obs: Tensor,
    dones: Tensor,
    chunk: int,
) -> RolloutEvaluation:
    """Log-probabilities and values of a rollout, and the value after every step.

    The networks run on chunks of ``chunk`` samples: on CPU a structured network's
    per-sample cost at a batch of 2048 is about a third above that at 64 (cache; measured
    on Centipede-12), and chunks bound the memory of the attention tensors.

    ``V(s_{t+1})`` is not recomputed where the episode goes on: there ``next_obs[t]`` is
    ``obs[t + 1]``, the same input, so its value is ``values[t + 1]``. The value network
    runs only on the last step's next observations and on the final observations of the
    episodes that ended. For a transfer policy that skips a second pass of every source.

    Args:
        policy: The policy, with its normaliser already updated for this rollout.
        obs: ``[T, E, *obs_shape]`` raw observations the actions were taken in.
        actions: ``[T, E, A]``.
        next_obs: ``[T, E, *obs_shape]`` the observation each step returned; must equal
            ``obs[t + 1]`` wherever ``dones[t]`` is False (``VecEnv`` guarantees it).
        dones: ``[T, E]`` bool, the episode ended (terminated or truncated) at step t.
        chunk: Samples per network call.

    Returns:
        A ``RolloutEvaluation``; its ``aux`` travels with its samples to the minibatches.
    """
    T, E = dones.shape
    flat_obs = obs.reshape(T * E, *obs.shape[2:])
    obs_chunks = flat_obs.split(chunk)
    rollout_aux = getattr(policy, "rollout_aux", None)
    aux_chunks = [rollout_aux(o) for o in obs_chunks] if rollout_aux is not None else []
    if not aux_chunks or aux_chunks[0] is None:  # no hook, or it declined (a transfer at p=1)
        aux_chunks = [None] * len(obs_chunks)
    aux = None if aux_chunks[0] is None else torch.cat(aux_chunks)
    parts = zip(obs_chunks, actions.reshape(T * E, -1).split(chunk), aux_chunks, strict=True)
    evaluated = [evaluate_actions(policy, o, a, x) for o, a, x in parts]
    log_probs = torch.cat([e[0] for e in evaluated])
    values = torch.cat([e[2] for e in evaluated]).reshape(T, E)

    fresh = dones.clone()
    fresh[-1] = True
    next_values = torch.empty_like(values)
    next_values[:-1] = values[1:]
    where = fresh.nonzero(as_tuple=True)
    next_values[where] = torch.cat([policy.value(o) for o in next_obs[where].split(chunk)])
    return RolloutEvaluation(aux, log_probs, values, next_values)
