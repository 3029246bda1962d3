"""The Python API, in Stable-Baselines3's habits: load a policy and act, train, transfer.

::

    import turret

    policy = turret.load("Centipede-6-pjl2m-tkl", env="Centipede-8")  # a zoo name or run dir
    obs, _ = turret.make("Centipede-8").reset(seed=0)  # or policy.make_env()
    action, _ = policy.predict(obs, deterministic=True)  # numpy in, numpy out
    run = turret.train("Hopper", "mlp", total_timesteps=4096, run_dir="runs/hopper_mlp")
    run = turret.transfer("Centipede-8", ["Centipede-6-pjl2m-tkl"], total_timesteps=2048)

``train`` and ``transfer`` run what ``turret train`` and ``turret transfer`` run (the
commands call them), take the options of those commands as keyword arguments named as
the config fields (``turret.persist.config.RunConfig``, ``PPOConfig`` as ``ppo=``,
``TransferConfig``, ``CATConfig``), and return a ``Run``: its directory, its metrics and
its trained policy. This module sits above ``experiments`` and below ``cli``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from turret.errors import ConfigError

log = logging.getLogger(__name__)


class Agent:
    """A trained policy bound to one robot: ``predict`` maps its observations to actions.

    Attributes:
        policy: The ``torch.nn.Module`` (``turret.algos.policy.Policy``), in eval mode.
        meta: The checkpoint's ``model.json`` (method, model config, env, steps trained).
        env_id: The robot it acts on (the one it was trained on, or ``load``'s ``env``).
        env_kwargs: Constructor arguments of that env.
        obs_shape: One observation's shape, ``(N, F)`` for graph and ``(D,)`` for flat obs.
    """

    def __init__(self, policy: nn.Module, meta: dict[str, Any], env_id: str, env_kwargs: dict):
        from turret.algos.vec_env import make_env

        self.meta, self.env_id, self.env_kwargs = meta, env_id, dict(env_kwargs)
        probe = make_env(env_id, self.obs_mode, self.env_kwargs)
        try:
            if self.obs_mode == "graph":
                _check_feature_set(meta, probe.unwrapped.morphology)
            if env_id != meta["env"]["env_id"] and hasattr(policy, "for_morphology"):
                policy = policy.for_morphology(probe.unwrapped.morphology)  # zero-shot
            self.obs_shape = tuple(probe.observation_space.shape)
            self._low, self._high = probe.action_space.low, probe.action_space.high
        finally:
            probe.close()
        if self.obs_shape != tuple(meta["env"]["obs_shape"]) and not hasattr(
            policy, "for_morphology"
        ):
            raise ConfigError(
                f"a {self.method} policy reads {meta['env']['env_id']}'s observations "
                f"{tuple(meta['env']['obs_shape'])} only, not {env_id}'s {self.obs_shape}; "
                "graph methods (turret with a per-joint decoder, nervenet, snowflake) "
                "act on other robots"
            )
        self.policy = policy.eval()

    @property
    def method(self) -> str:
        """The training method (``ppo`` is the MLP, ``turret``, ``nervenet``, ...)."""
        return self.meta["method"]

    @property
    def obs_mode(self) -> str:
        """``"graph"`` or ``"flat"``: the observations of ``turret.make`` it reads."""
        return self.meta["env"]["obs_mode"]

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    def make_env(self, **kwargs: Any) -> Any:
        """A fresh env of this policy's robot: ``turret.make(env_id, obs_mode, **env_kwargs)``
        (``kwargs`` override the env's arguments, e.g. ``render_mode="rgb_array"``)."""
        from turret.algos.vec_env import make_env

        return make_env(self.env_id, self.obs_mode, {**self.env_kwargs, **kwargs})

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """The action for ``observation``, as Stable-Baselines3's ``predict``.

        Args:
            observation: ``obs_shape`` (one) or ``[B, *obs_shape]`` (a batch), as
                ``make_env()`` returns them.
            state, episode_start: Ignored (the policies have no memory); for SB3's signature.
            deterministic: The distribution's mean (what ``turret eval`` acts with), else a
                sample from the global torch RNG. SB3's default is False.

        Returns:
            ``(action, None)``: ``[A]`` (or ``[B, A]``) float64, clipped to the action
            space as the envs clip it.

        Raises:
            ConfigError: an observation of another shape (another robot, or the other
                ``obs_mode``).
        """
        obs = np.asarray(observation, dtype=np.float32)
        single = obs.shape == self.obs_shape
        if not single and obs.shape[1:] != self.obs_shape:
            raise ConfigError(
                f"an observation of shape {obs.shape}: this policy acts on {self.env_id}'s "
                f"{self.obs_mode} observations {self.obs_shape} (or a batch of them); make its "
                "env with policy.make_env(), or load it for another robot with "
                "turret.load(..., env=ROBOT)"
            )
        batch = torch.from_numpy(obs[None] if single else obs).to(self.device)
        with torch.no_grad():
            dist = self.policy.distribution(batch)
            action = (dist.mean if deterministic else dist.sample()).cpu().numpy()
        # float64 as training and `turret eval` step the envs: an env computes its control
        # cost in the action's dtype, so a float32 action changes the reward's last bits.
        action = np.clip(action.astype(np.float64), self._low, self._high)
        return (action[0] if single else action), None

    def __repr__(self) -> str:
        steps = self.meta.get("global_step", "?")
        return f"Agent({self.method} on {self.env_id}, {steps} steps trained)"


def load(
    name_or_run_dir: str | os.PathLike,
    env: str | None = None,
    *,
    env_kwargs: dict[str, Any] | None = None,
    device: str = "cpu",
) -> Agent:
    """A trained policy, ready to ``predict``: ``turret eval``'s policy.

    Args:
        name_or_run_dir: A zoo name (``turret zoo``), a run directory or a checkpoint.
        env: Act on this robot instead of the one it was trained on (graph methods rebind
            their weights to its graph, as ``turret eval --env`` does); a policy trained on
            several robots acts on the first of them unless told another.
        env_kwargs: Env constructor arguments (default: those of training; for another
            robot ``env``, none but the node feature set the policy was trained with).
        device: Where the network runs (``"cpu"``, ``"cuda"``).

    Raises:
        CheckpointError: neither a run directory nor a zoo name, or broken files.
        ConfigError: the policy cannot act on ``env``.
    """
    from turret.algos.loading import load_policy, resolve_source

    path = Path(name_or_run_dir)
    policy, meta = load_policy(path if path.exists() else resolve_source(str(name_or_run_dir)))
    trained = meta["env"]["env_id"]
    robots = (meta["env"].get("robots") or {}).get("names", [])
    env_id = env or (robots[0] if robots else trained)  # a robot set's policy: its first
    if env_kwargs is None and (env_id == trained or env_id in robots):
        env_kwargs = meta["env"].get("env_kwargs", {})
    elif env_kwargs is None:
        # another robot, made as turret.make makes it, but with the policy's feature set
        features = _trained_features(meta)
        env_kwargs = {} if features == "base" else {"features": features}
    return Agent(policy.to(device), meta, env_id, env_kwargs)


def _trained_features(meta: dict[str, Any]) -> str:
    """The node feature set a policy was trained with (the base set before sets existed)."""
    return (meta["env"].get("morphology") or {}).get("features", "base")


def _check_feature_set(meta: dict[str, Any], morphology: Any) -> None:
    """A graph policy reads only the node feature set it was trained with."""
    trained = _trained_features(meta)
    if morphology.features != trained:
        flag = json.dumps({"features": trained})
        raise ConfigError(
            f"this policy was trained on node feature set {trained!r}; the env "
            f"{morphology.name!r} gives {morphology.features!r}: pass env_kwargs="
            f"{{'features': {trained!r}}} (turret eval --env-kwargs '{flag}')"
        )


@dataclasses.dataclass(frozen=True)
class Run:
    """A training run that ``train`` or ``transfer`` made (or continued)."""

    path: Path
    """Its run directory (``config.json``, ``metrics.csv``, ``model.*``, checkpoints)."""
    policy: Agent
    """Its trained policy, as ``turret.load(path)`` returns it."""
    metrics: list[dict[str, Any]]
    """The metrics rows of the updates this call trained (``metrics.csv`` has them all)."""
    stopped_by: str | None = None
    """The signal (``SIGINT``, ``SIGTERM``) that stopped it early, with a checkpoint."""


def _split(options: dict[str, Any], *classes: type) -> list[dict[str, Any]]:
    """``options`` by the config class whose field each one is (the first that has it).

    Raises:
        ConfigError: an option that none of ``classes`` has.
    """
    names = [{f.name for f in dataclasses.fields(c)} for c in classes]
    unknown = sorted(set(options) - set().union(*names))
    if unknown:
        known = ", ".join(sorted(set().union(*names)))
        raise ConfigError(f"unknown option(s) {unknown}; the options are: {known}")
    parts: list[dict[str, Any]] = [{} for _ in classes]
    for key, value in options.items():
        parts[next(i for i, n in enumerate(names) if key in n)][key] = value
    return parts


def _config(cls: type, value: Any, what: str) -> Any:
    """``value`` as a ``cls``: ``None`` is the default, a dict its fields."""
    if value is None:
        return cls()
    if isinstance(value, dict):
        return cls(**_split(value, cls)[0])
    if not isinstance(value, cls):
        raise ConfigError(f"{what} must be a {cls.__name__} or a dict of its fields, got {value!r}")
    return value


def run_config(env: str, method: str, options: dict[str, Any]) -> Any:
    """The ``RunConfig`` of ``env``, ``method`` and ``RunConfig`` field values."""
    from turret.persist.config import PPOConfig, RunConfig

    options = dict(options)
    options["ppo"] = _config(PPOConfig, options.get("ppo"), "ppo")
    return RunConfig(env=env, method=method, **_split(options, RunConfig)[0])


def _finish(run: Any, model: Any, callback: Any) -> Run:
    from turret.algos.ppo import train as ppo_train

    result = ppo_train(run, model, callback)
    agent = load(result.run_dir.path)
    return Run(result.run_dir.path, agent, result.metrics, result.stopped_by)


def train(
    env: str = "Hopper",
    method: str = "mlp",
    *,
    network: Any = None,
    callback: Any = None,
    **options: Any,
) -> Run:
    """Trains ``method`` on ``env`` with PPO, as ``turret train`` does.

    Args:
        env: A robot name (``turret robots``), a registered gymnasium id or an MJCF path.
        method: ``mlp`` (alias ``ppo``), ``turret``, ``nervenet``, ``snowflake``, ``swat``.
        network: The method's network config (``MLPConfig``, ``StructuredConfig``, ...) or
            a dict of its fields; default: the method's default network.
        callback: Called with each update's metrics row.
        **options: ``RunConfig`` fields: ``total_timesteps``, ``seed``, ``num_envs``,
            ``run_dir``, ``resume``, ``init_from``, ..., and ``ppo`` (a ``PPOConfig`` or a
            dict of its fields).

    Raises:
        ConfigError: an unknown method or option, or an invalid value.
    """
    from turret.algos.policy import get_method

    spec = get_method(method)
    if spec.name in ("turret-transfer", "cat"):
        raise ConfigError(
            f"method {method!r} transfers from trained sources: use turret.transfer(env, "
            f"sources, method={method!r}) (`turret transfer --method {method}`)"
        )
    run = run_config(env, spec.name, options)
    return _finish(run, _config(spec.config_cls, network, "network"), callback)


def target_network(sources: tuple[str, ...], network: Any = None) -> tuple[Any, str | None]:
    """The target network of a TURRET transfer, and a note where the sources chose it.

    With ``network`` left at the default (``None``) and sources of one network, the target
    is that network, so that a start copied from a source (``init_target``, ``init_from``)
    acts as the source does: the default network is ``lean``, the zoo's Hopper is
    ``paper``, and a partial copy into another network starts as another policy. Otherwise,
    where the sources share one decoder, a target left at its preset's decoder gets
    theirs (lateral connections and a complete start need the sources' decoder).
    """
    from turret.experiments.zoo import source_network_config
    from turret.nn.config import PRESETS
    from turret.nn.structured import StructuredConfig
    from turret.persist.config import from_dict

    network = _config(StructuredConfig, network, "network")
    saved = [source_network_config(s) for s in sources]
    if not saved or any(n is None for n in saved):
        return network, None  # no source, or not a structured one: TransferConfig says so
    networks = [from_dict(StructuredConfig, n) for n in saved]
    if network == StructuredConfig() and all(n == networks[0] for n in networks):
        if networks[0] == network:
            return network, None
        note = (
            f"the target network is the sources' ({networks[0].preset} preset, "
            f"{networks[0].action_decoder} action decoder; --model.* options choose another)"
        )
        return networks[0], note
    decoder = networks[0].action_decoder
    shared = all(n.action_decoder == decoder for n in networks)
    if shared and decoder != network.action_decoder == PRESETS[network.preset]["action_decoder"]:
        note = f"the sources have {decoder} action decoders; so has the target network"
        return dataclasses.replace(network, action_decoder=decoder), note
    return network, None


def _model_class(method: str) -> type:
    if method == "cat":
        from turret.transfer.cat import CATConfig

        return CATConfig
    if method != "turret-transfer":
        raise ConfigError(f"transfer method must be turret-transfer or cat, got {method!r}")
    from turret.transfer.config import TransferConfig

    return TransferConfig


def _transfer_split(env: str, method: str, options: dict[str, Any]) -> tuple[Any, dict]:
    """The ``RunConfig`` of a transfer, and the options of its model (what the one knob of
    the start's std and of the KL-adaptive rate sets there added; see ``transfer_configs``)."""
    from turret.persist.config import PPOConfig, RunConfig

    taken = sorted({"sources", "target"} & set(options))
    if taken:
        raise ConfigError(
            f"{taken}: pass the sources as transfer's second argument and the target "
            "network as network="
        )
    mine, rest = _split(options, _model_class(method), RunConfig)
    ppo = _config(PPOConfig, rest.get("ppo"), "ppo")
    scale = rest.get("init_std_scale")
    rest |= {"ppo": ppo, "init_std_scale": 1.0 if scale is None else scale}
    if ppo.adaptive_kl == 0:  # PPO's annealed rate on every robot
        rest["ppo"] = dataclasses.replace(ppo, adaptive_kl=None)
        mine |= {"own_robot_kl": 0.0} if method == "turret-transfer" else {}
    if scale == 1.0 and method == "turret-transfer":  # the source's std on every robot
        mine["new_robot_std_scale"] = 1.0
    return run_config(env, method, rest), mine


def transfer_run_config(env: str, method: str = "turret-transfer", **options: Any) -> Any:
    """The ``RunConfig`` of a transfer (``transfer_configs``'s first half, no sources needed)."""
    return _transfer_split(env, method, options)[0]


def transfer_configs(
    env: str,
    sources: tuple[str, ...] | list[str],
    *,
    method: str = "turret-transfer",
    network: Any = None,
    **options: Any,
) -> tuple[Any, Any]:
    """``(RunConfig, model config)`` of a transfer; reads no checkpoint (see ``transfer``).

    ``init_std_scale`` and ``ppo.adaptive_kl`` are the one knob of the start's std and of
    the KL-adaptive rate: left at ``None`` they follow the preset (``TransferConfig``'s
    ``new_robot_std_scale`` and ``own_robot_kl``); a number applies on any robot, and
    ``adaptive_kl=0`` is PPO's annealed rate on every robot.
    """
    run, mine = _transfer_split(env, method, options)
    if method == "cat":
        from turret.algos.mlp_policy import MLPConfig

        if network is not None:
            mine["student"] = _config(MLPConfig, network, "network")
        return run, _model_class(method)(**mine, sources=tuple(sources))
    from turret.nn.structured import StructuredConfig

    target = _config(StructuredConfig, network, "network")
    return run, _model_class(method)(**mine, sources=tuple(sources), target=target)


def transfer(
    env: str,
    sources: tuple[str, ...] | list[str],
    *,
    method: str = "turret-transfer",
    network: Any = None,
    callback: Any = None,
    **options: Any,
) -> Run:
    """Trains ``env`` from frozen source policies, as ``turret transfer`` does.

    Args:
        env: The target robot.
        sources: Zoo names or run directories: of ``turret`` policies for TURRET's transfer,
            of ``mlp`` policies for ``method="cat"``.
        method: ``turret-transfer`` (TURRET, default preset ``finetune``) or ``cat``.
        network: The target's network: a ``StructuredConfig`` (default: the sources' one,
            ``target_network``), or CAT's student ``MLPConfig``; or a dict of its fields.
        callback: Called with each update's metrics row.
        **options: ``TransferConfig`` fields (``preset``, ``p_start``, ...; with ``cat``:
            ``CATConfig``'s) and ``RunConfig`` ones, as in ``train``; see
            ``transfer_configs`` for ``init_std_scale`` and ``ppo.adaptive_kl``.

    Raises:
        ConfigError: an unknown option, an invalid value, or sources of the wrong kind.
        CheckpointError: a source that is neither a run directory nor a zoo name.
    """
    if method == "turret-transfer":
        network, note = target_network(tuple(sources), network)
        if note:
            log.info(note)
    run, model = transfer_configs(env, sources, method=method, network=network, **options)
    return _finish(run, model, callback)
