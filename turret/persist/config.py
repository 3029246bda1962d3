"""Run configuration: frozen dataclasses whose field docstrings are the ``--help`` text.

``PPOConfig`` holds the algorithm's hyperparameters with docs/spec.md §5's defaults; ``RunConfig``
the experiment (env, method, budget, seed, run directory). Derived sizes are properties,
never stored. ``to_dict`` / ``from_dict`` give the JSON form written to ``config.json``
and checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal

from turret.errors import ConfigError

#: ``RunConfig.init_parts``: what ``--init-from`` copies (``turret.nn.init_from.INIT_PARTS``).
InitParts = Literal["all", "actor", "G", "std"]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (docs/spec.md §5; CleanRL's ``ppo_continuous_action`` defaults)."""

    steps_per_update: int = 2048
    """Environment steps collected per update, summed over all parallel envs."""
    learning_rate: float = 3e-4
    """Adam step size at the start of training."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over training."""
    lr_warmup: int = 0
    """Warm the learning rate up linearly over this many first updates (update k at (k+1)/N of its
    rate). 0: off.

    For fine-tuning a trained policy it is not enough: on Hopper self-transfer the policy still
    collapsed once the rate was full (docs/transfer_study.md); --ppo.adaptive-kl keeps it."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    update_epochs: int = 10
    """Passes over each rollout."""
    num_minibatches: int = 32
    """Minibatches per pass (minibatch size = steps_per_update / num_minibatches)."""
    clip_coef: float = 0.2
    """Surrogate clipping range."""
    clip_vloss: bool = False
    """Clip the value loss around the old values (PPO2/CleanRL option; SB3's default is off)."""
    ent_coef: float = 0.0
    """Entropy bonus weight."""
    vf_coef: float = 0.5
    """Value loss weight (the value loss is 0.5 * MSE, as in CleanRL)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clipping."""
    norm_adv: bool = True
    """Standardise advantages within each minibatch."""
    target_kl: float | None = None
    """Stop an update's epochs early once an epoch's mean approx KL exceeds this (None: never);
    metrics.csv's losses/epochs counts the epochs run.

    0.02 kept the structured network (method turret) in PPO's trust region in all five 2M-step
    sources (Hopper, HalfCheetah, Ant, Centipede-6, Centipede-4), where PPO's rate alone left it on
    Hopper and Centipede-6 (docs/transfer_study.md)."""
    adaptive_kl: float | None = None
    """Adapt the learning rate after every minibatch to keep its approx. KL near this value
    (the KL-adaptive schedule of rl_games and legged_gym); replaces --ppo.anneal-lr. Meant for
    fine-tuning a trained policy. None: off.

    The rate is divided by 1.5 when the KL exceeds twice the value, multiplied by 1.5 below half of
    it, and kept between learning_rate / 1000 and learning_rate. A trained policy's small std makes
    PPO's steps large (docs/transfer_study.md)."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    norm_obs: bool = True
    """Update the policy's observation normaliser from each rollout."""
    norm_reward: bool = True
    """Divide rewards by the running std of the discounted return."""
    reward_clip: float = 10.0
    """Scaled rewards are clipped to [-reward_clip, reward_clip]."""
    value_warmup: int = 0
    """Train only the value head for this many first updates, the policy and the representation kept as they started (0: off): a critic that is fresh or was trained on another robot learns this robot's returns before its advantages steer the policy."""

    @property
    def minibatch_size(self) -> int:
        return self.steps_per_update // self.num_minibatches


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One training run: ``turret train --env ENV --method METHOD ...``."""

    env: str = "Hopper"
    """Env id: a robot name (Hopper, Centipede-8, ...), a registered gymnasium id or an MJCF path; several robots train one policy (`--env A --env B`, the id `A+B`, or a set such as `universal`; docs/robots.md)."""
    env_kwargs: str = ""
    """Env constructor arguments as a JSON object, e.g. '{"healthy_z_range": [0.2, 1.0], "ctrl_cost_weight": 0.1}' for your own MJCF robot (docs/robots.md)."""
    method: str = "ppo"
    """Training method (see ``turret.algos.policy.list_methods``)."""
    total_timesteps: int = 1_000_000
    """Environment steps to train for (rounded up to whole updates)."""
    seed: int = 1
    """Seed of torch, the environments and everything else random."""
    num_envs: int = 16
    """Environments stepped in parallel (in this process, as one batch)."""
    run_dir: Path | None = None
    """Run directory (default: runs/ENV__METHOD__sSEED)."""
    resume: bool = False
    """Continue the run in the run directory (--out) from its last checkpoint."""
    init_from: str | None = None
    """Fine-tune: start from this trained policy's weights (a run directory or zoo name) wherever
    they fit; RUN/init_from.json lists what was copied. On the source's own robot add
    --ppo.adaptive-kl 0.01: PPO's usual rate wrecks a trained policy in its first updates.

    docs/transfer.md and docs/transfer_study.md; `turret transfer`'s default preset sets the
    adaptive rate by itself."""
    init_parts: InitParts = "all"
    """What --init-from copies: all (every weight whose role exists in the source), actor (all but the value network's own weights: a fresh critic), G (the structured network's representation models, normaliser and log-std; both heads fresh) or std (only the log-std: from scratch at a start's initial std, the fair control of a transfer). Needs --init-from and --method turret (docs/transfer.md)."""
    init_std_scale: float = 1.0
    """Multiply the action std that a start from a trained policy copies (--init-from, or a
    transfer's init_target) by this; 1 keeps the source's. Needs a start.

    Below 1 the first rollouts sample nearer the source's mean action: a std tuned on the source's
    robot makes a bigger robot fall (docs/transfer_study.md)."""
    init_renormalize: int = 0
    """Before training, re-estimate the observation normaliser on this robot from this many env steps of the start policy (0: keep the start's); needs a start (--init-from or a transfer's).

    A source's normaliser standardises its own robot's states; on another body the same slots
    have other means and spreads. The steps sample the start's actions on envs and an RNG of
    their own, so the training that follows is otherwise unchanged."""
    checkpoint_every: int = 10
    """Write a checkpoint every this many updates (and always after the last)."""
    env_threads: int = 0
    """Threads stepping the envs; 0 = measure 1 vs several at the start and keep the faster (MuJoCo releases the GIL in mj_step, which pays for heavy robots). Never changes results."""
    torch_threads: int = 1
    """torch intra-op threads, and numpy's BLAS threads during training (1 is fastest for small networks on few cores)."""
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    """Where the networks train: cpu (fastest for these small networks with few envs), cuda, or auto
    (cuda if torch sees a GPU). Environments always step on the CPU.

    A run may resume on another device; its numbers then differ from an uninterrupted run's in the
    last bits (other kernels, another sampling RNG)."""
    compile: bool = False
    """torch.compile the structured networks' representation models G (method turret and the
    transfer): the same math, 20-60 s of compiling at the start, then faster minibatches and
    rollouts. Methods without it ignore it.

    Off by default since short runs lose (docs/structured_policy.md)."""
    jumpstart_episodes: int = 0
    """Before the first update, run this many whole episodes of the initial policy and write their
    returns to RUN/jumpstart.json (training is unchanged). 0 = off.

    They sample, as training does, on envs and an RNG of their own: a transfer's jumpstart without
    the bias of the first update's few, mostly short, finished episodes."""
    eval_every: int = 0
    """Every this many updates (and after the last), run --eval-episodes whole episodes of the
    policy and log their mean return as metrics.csv's eval/return. 0 = off.

    Like the jumpstart, they sample on envs and an RNG of their own, so training is unchanged;
    with --jumpstart-episodes the jumpstart is the curve's point at step 0. The training
    return counts only the episodes that end inside an update: few once a robot walks."""
    eval_episodes: int = 8
    """Episodes of each --eval-every evaluation."""
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """PPO hyperparameters."""

    #: Fields that change how a run executes but not its results; ``--resume`` may differ.
    EXECUTION_FIELDS: typing.ClassVar[tuple[str, ...]] = (
        "run_dir",
        "resume",
        "checkpoint_every",
        "env_threads",
        "device",
        "compile",
        "jumpstart_episodes",
    )

    @property
    def env_kwargs_dict(self) -> dict[str, Any]:
        """``env_kwargs`` parsed (see ``parse_env_kwargs``)."""
        return parse_env_kwargs(self.env_kwargs)

    @property
    def steps_per_env(self) -> int:
        """Rollout length ``T`` of each env per update."""
        return self.ppo.steps_per_update // self.num_envs

    @property
    def num_updates(self) -> int:
        return math.ceil(self.total_timesteps / self.ppo.steps_per_update)

    @property
    def resolved_run_dir(self) -> Path:
        if self.run_dir is not None:
            return Path(self.run_dir)
        safe_env = self.env.replace("/", "_").replace("\\", "_")
        return Path("runs") / f"{safe_env}__{self.method}__s{self.seed}"


def parse_env_kwargs(text: str) -> dict[str, Any]:
    """``--env-kwargs`` JSON -> dict (``""`` -> ``{}``).

    Raises:
        ConfigError: not JSON, or not a JSON object.
    """
    if not text.strip():
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(
            f"--env-kwargs is not valid JSON ({e}): {text!r}; pass an object such as "
            """'{"healthy_z_range": [0.2, 1.0]}' (mind the shell quotes)"""
        ) from e
    if not isinstance(value, dict):
        raise ConfigError(
            f"--env-kwargs must be a JSON object of constructor arguments, got {text!r}"
        )
    return value


def validate(cfg: RunConfig) -> None:
    """Raises ``ConfigError`` naming the first invalid value and how to fix it."""
    cfg.env_kwargs_dict  # noqa: B018 (parses; raises on bad JSON)
    p = cfg.ppo
    positive = {
        "total_timesteps": cfg.total_timesteps,
        "num_envs": cfg.num_envs,
        "checkpoint_every": cfg.checkpoint_every,
        "torch_threads": cfg.torch_threads,
        "ppo.steps_per_update": p.steps_per_update,
        "ppo.update_epochs": p.update_epochs,
        "ppo.num_minibatches": p.num_minibatches,
        "ppo.learning_rate": p.learning_rate,
    }
    for name, value in positive.items():
        if not value > 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if p.adaptive_kl is not None and not p.adaptive_kl > 0:
        raise ConfigError(f"--ppo.adaptive-kl must be positive (or None: off), got {p.adaptive_kl}")
    if p.lr_warmup < 0:
        raise ConfigError(f"--ppo.lr-warmup must be >= 0 updates (0 = off), got {p.lr_warmup}")
    if p.lr_warmup and p.adaptive_kl is not None:
        raise ConfigError(
            "--ppo.lr-warmup and --ppo.adaptive-kl are two learning-rate schedules; use one"
        )
    if not cfg.init_std_scale > 0:
        raise ConfigError(
            f"--init-std-scale must be positive (1 = the source's std), got {cfg.init_std_scale}"
        )
    if cfg.init_parts not in typing.get_args(InitParts):
        *rest, last = typing.get_args(InitParts)
        choices = f"{', '.join(rest)} or {last}"
        raise ConfigError(f"--init-parts must be {choices}, got {cfg.init_parts!r}")
    if cfg.init_parts != "all" and not cfg.init_from:
        raise ConfigError(
            f"--init-parts {cfg.init_parts} says what --init-from copies, and this run starts "
            "from none: add --init-from, or leave --init-parts at all"
        )
    if cfg.init_renormalize < 0 or p.value_warmup < 0:
        raise ConfigError(
            f"--init-renormalize (steps) and --ppo.value-warmup (updates) must be >= 0 (0 = "
            f"off), got {cfg.init_renormalize} and {p.value_warmup}"
        )
    if cfg.eval_every < 0 or cfg.eval_episodes < 1:
        raise ConfigError(
            f"--eval-every must be >= 0 updates (0 = off) and --eval-episodes >= 1, got "
            f"{cfg.eval_every} and {cfg.eval_episodes}"
        )
    if cfg.jumpstart_episodes < 0:
        raise ConfigError(
            f"--jumpstart-episodes must be >= 0 (0 = off), got {cfg.jumpstart_episodes}"
        )
    if cfg.env_threads < 0:
        raise ConfigError(f"--env-threads must be >= 0 (0 = automatic), got {cfg.env_threads}")
    if p.steps_per_update % cfg.num_envs:
        raise ConfigError(
            f"--ppo.steps-per-update ({p.steps_per_update}) must be a multiple of --num-envs "
            f"({cfg.num_envs}); e.g. use --num-envs 8 or 16 with 2048"
        )
    if p.steps_per_update % p.num_minibatches:
        raise ConfigError(
            f"--ppo.steps-per-update ({p.steps_per_update}) must be a multiple of "
            f"--ppo.num-minibatches ({p.num_minibatches})"
        )
    if not (0 < p.gamma <= 1 and 0 <= p.gae_lambda <= 1):
        raise ConfigError(
            f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1; got {p.gamma}, {p.gae_lambda}"
        )
    if not p.clip_coef > 0 or p.max_grad_norm <= 0:
        raise ConfigError("--ppo.clip-coef and --ppo.max-grad-norm must be positive")


def to_dict(obj: Any) -> Any:
    """JSON form of a (nested) config dataclass: paths as strings, tuples as lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    return obj


def field_defaults(cls: type) -> dict[str, Any]:
    """JSON form of the default of every field of dataclass ``cls`` that has one.

    Unlike ``to_dict(cls())`` this needs no valid instance (``TransferConfig`` has no
    default sources). These defaults stand for keys that an *older* saved config lacks
    (``RunDir.prepare``), so a class with a ``legacy_defaults()`` classmethod
    (``StructuredConfig``, whose defaults changed with its presets) answers with those,
    also where it is nested.
    """
    if hasattr(cls, "legacy_defaults"):
        return to_dict(cls.legacy_defaults())
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = to_dict(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
            nested = dataclasses.is_dataclass(value) and hasattr(value, "legacy_defaults")
            out[f.name] = field_defaults(type(value)) if nested else to_dict(value)
    return out


def _convert(tp: Any, value: Any, saved: bool) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(args[0], value, saved) if len(args) == 1 else value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, saved=saved)
    if tp is Path:
        return Path(value)
    if origin is tuple and isinstance(value, list):
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        return tuple(_convert(inner, v, saved) for v in value)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def from_dict(cls: type, data: dict[str, Any], *, saved: bool = True) -> Any:
    """Rebuilds a config dataclass from ``to_dict``'s output.

    Args:
        saved: ``data`` was saved by a run (``config.json``, ``model.json``): a class with
            ``upgrade_dict`` (``StructuredConfig``) reads a dict from before its presets as
            what it meant then (``paper``). ``False`` for configs a user writes (experiment
            specs): a missing key takes today's default, as on the command line.

    Raises:
        ConfigError: a key is not a field of ``cls``.
    """
    if saved and hasattr(cls, "upgrade_dict"):  # saved by an older version
        data = cls.upgrade_dict(data)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{cls.__name__} has no field(s) {unknown}; known: {sorted(names)}")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _convert(hints[k], v, saved) for k, v in data.items()})
