"""Configuration of TURRET's adaptive policy transfer (docs/spec.md §4)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from turret.errors import ConfigError
from turret.nn.structured import StructuredConfig
from turret.persist.config import RunConfig
from turret.transfer.start import own_robot_start

#: Values of ``TransferConfig.omega_distance`` (and ``turret omega --distance``).
OMEGA_DISTANCES = ("absolute", "relative")

#: What each ``TransferConfig.preset`` sets; a field given explicitly overrides it.
#: ``paper`` is the formula of the paper (docs/spec.md §4) exactly as the project had it before
#: presets; the default is the transfer study's best measured configuration
#: (docs/transfer_study.md).
_PAPER: dict[str, object] = {
    "p_start": 0.0,
    "p_ramp_fraction": 0.5,
    "omega_temperature": 1.0,
    "omega_distance": "absolute",
    "mix_output": False,
    "lateral": "convex",
    "adapters": False,
    "learn_p": False,
    "init_target": False,
    "own_robot_kl": 0.0,
    "new_robot_std_scale": 1.0,
    "start_rule": "nearest",
    "kickstart": 0.0,
    "kickstart_fraction": 0.5,
}
_FINETUNE: dict[str, object] = {
    **_PAPER,
    "p_start": 1.0,
    "init_target": True,
    "own_robot_kl": 0.01,
    "new_robot_std_scale": 0.6,
}
TRANSFER_PRESETS: dict[str, dict[str, object]] = {
    "paper": _PAPER,
    # Measured best (docs/transfer_study.md): start the target as the source nearest in
    # size and train it; no lateral mixing (p = 1 from the start, the sources are not run).
    # PPO's rate, except with a start trained on the target's own robot: the KL-adaptive
    # rate keeps it, where PPO's first updates wreck it. A start from another robot samples
    # at 0.6 of its source's std: the source's own makes a bigger robot fall.
    "finetune": _FINETUNE,
    # Every source shapes the target: it starts as the source that scores best on the target
    # (not the nearest in size), and PPO's loss gains a distillation term toward the sources'
    # actions, weighted by their scores, that fades to 0 over the first half (kickstarting).
    "multi": {**_FINETUNE, "start_rule": "evaluation", "kickstart": 1.0},
}
#: Names of ``TransferConfig.preset``.
TransferPreset = Literal["finetune", "paper", "multi"]
DEFAULT_TRANSFER_PRESET: TransferPreset = "finetune"


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """The ``turret-transfer`` method: a target structured policy plus frozen sources.

    ``preset`` fills every field left at ``None`` (``TRANSFER_PRESETS``); the stored config
    is always concrete.
    """

    sources: tuple[str, ...] = ()
    """Source policies: run directories of ``turret train --method turret`` or zoo names
    (``turret zoo``). Any number >= 1, of any robots."""
    preset: TransferPreset = DEFAULT_TRANSFER_PRESET
    """Transfer preset: finetune (the default, the transfer study's best: the target starts as the
    source nearest in size and trains, no mixing), paper (the paper's formula exactly) or multi
    (starts as the source best on the target, distils toward every source's actions while
    their weight fades); explicit options override it (docs/transfer.md).

    finetune trains with the KL-adaptive rate where that source is of the target's own robot, and at
    0.6 of its std where it is another robot's."""
    weighting: Literal["distance", "performance"] = "distance"
    """``distance``: TURRET's per-state omega from embedding distances. ``performance``:
    the "w/o distance" ablation, omega from each source's mean return on the target."""
    p_start: float | None = None
    """Target independence p at the start of training (default: from preset)."""
    p_ramp_fraction: float | None = None
    """Fraction of training over which p rises linearly to 1; afterwards the sources are
    no longer evaluated and the policy is the plain target network (default: from preset)."""
    eps: float = 1e-8
    """Added to squared embedding distances before inverting them."""
    omega_temperature: float | None = None
    """``distance`` weighting: omega = softmax(1 / (tau * d^2)); 1 is the paper, smaller
    sharpens omega when embeddings are far apart (an extension, docs/transfer.md; default:
    from preset)."""
    omega_distance: Literal["absolute", "relative"] | None = None
    """``distance`` weighting: ``absolute`` inverts d_i^2 as the paper does; ``relative``
    inverts d_i^2 / mean over sources of d^2 at the same state, so omega does not depend
    on the embedding scale (an extension, docs/transfer.md; default: from preset)."""
    mix_output: bool | None = None
    """Also mix the action output layer, ``mu = p * mu + (1 - p) * sum_i omega_i mu_i`` (an extension: per joint with ``action_decoder="per_joint"``; with the global decoder the sources need the target's number of actions; default: from preset)."""
    lateral: Literal["convex", "additive"] | None = None
    """How a layer mixes: ``convex`` z = p z + (1 - p) sum_i omega_i z_i (the paper) or ``additive``
    z = z + (1 - p) sum_i omega_i z_i (an extension; default: from preset).

    Under ``convex`` the target's own layers get gradients scaled by p; under ``additive`` they
    train at full rate from the first update."""
    adapters: bool | None = None
    """Pass each source's hidden pre-activations through a learned matrix U_i^j, initialised to the identity, before mixing (Progressive Networks, CAT; an extension; default: from preset)."""
    learn_p: bool | None = None
    """p = max(schedule, softmax(theta)_0) with two learned logits theta initialised at (-0.1, 0.01) as in CAT/MIKT (0.47 at the start); the schedule still takes p to 1 and removes the sources (an extension; default: from preset)."""
    init_target: bool | None = None
    """Start the target network from the source whose robot's number of actions is nearest the
    target's (the first listed on a tie), copying its weights wherever they fit;
    RUN/init_from.json says what was copied (an extension; default: from preset).

    The copy is ``--init-from``'s: G, hidden layers, per-joint output, normaliser, log-std."""
    own_robot_kl: float | None = None
    """KL target of PPO's adaptive learning rate when the target starts as a policy of its own robot (the start's env id and env kwargs are the target's: self-transfer, or training a policy further); PPO's annealed rate wrecks such a start in its first updates, while on a new robot it fine-tunes faster than the adaptive rate (docs/transfer_study.md). 0: PPO's rate on the own robot too. --ppo.adaptive-kl wins where given (default: from preset)."""
    new_robot_std_scale: float | None = None
    """Multiply the action std of the target's start (init_target, --init-from) by this when the start is a policy of another robot: the std tuned on the source's robot makes the new robot fall in the first rollouts (Centipede-6 -> 8: jumpstart 2096.7 at x0.6 against 1311.3 at the source's std, docs/transfer_study.md). 1: the source's std; a start on its own robot always keeps it; an --init-std-scale other than 1 wins (default: from preset; finetune 0.6, paper 1)."""
    start_rule: Literal["nearest", "evaluation"] | None = None
    """Which source init_target starts the target as: ``nearest`` in number of actions, or
    ``evaluation``: the best mean-action return on the target over ``rank_episodes`` episodes
    (CAT's rule; default: from preset)."""
    rank_episodes: int = 8
    """``evaluation``: whole episodes per source on the target (the same for every source)."""
    kickstart: float | None = None
    """Weight beta of the distillation loss beta * sum_i omega_i KL(pi_i || pi) toward the
    sources' actions on the target's states (kickstarting, Schmitt et al. 2018); omega_i from
    the sources' returns on the target (``perf_temperature``). 0: off (default: from preset)."""
    kickstart_omega: Literal["performance", "value"] = "performance"
    """omega of the distillation: ``performance``, one weight per source from its return on the
    target; ``value``, per state, those weights moved toward the source whose value head
    expects most of the state (``turret.transfer.weights.value_weights``)."""
    kickstart_fraction: float | None = None
    """Fraction of training over which the distillation weight falls linearly to 0; then the
    sources are no longer run (default: from preset)."""
    perf_episodes: int = 1
    """``performance`` weighting: episodes per source per update."""
    perf_max_steps: int = 200
    """``performance`` weighting: step cap of each of those episodes."""
    perf_temperature: float = 1.0
    """``performance`` weighting and the distillation's omega: softmax temperature over the
    sources' standardised mean returns (and, with ``kickstart_omega="value"``, values)."""
    target: StructuredConfig = dataclasses.field(default_factory=StructuredConfig)
    """The target's structured network (``propagation="mean"``: "w/o attention")."""

    def __post_init__(self) -> None:
        if self.preset not in TRANSFER_PRESETS:
            raise ConfigError(
                f"unknown transfer preset {self.preset!r}; choose one of "
                f"{', '.join(TRANSFER_PRESETS)} (--preset)"
            )
        for name, value in TRANSFER_PRESETS[self.preset].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)  # frozen: filled once, here
        if not self.sources:
            raise ConfigError(
                "transfer needs at least one source: pass --source RUN_DIR or --source "
                "ZOO_NAME (see `turret zoo`)."
            )
        if self.weighting not in ("distance", "performance"):
            raise ConfigError(
                f"weighting must be 'distance' or 'performance', got {self.weighting!r}"
            )
        if self.lateral not in ("convex", "additive"):
            raise ConfigError(
                f"lateral must be 'convex' (the paper) or 'additive', got {self.lateral!r}"
            )
        if self.omega_distance not in OMEGA_DISTANCES:
            raise ConfigError(
                f"omega_distance must be 'absolute' (the paper) or 'relative', got "
                f"{self.omega_distance!r}"
            )
        if not self.omega_temperature > 0:
            raise ConfigError(
                f"omega_temperature must be positive, got {self.omega_temperature}; "
                "1 is the paper's omega"
            )
        if not self.own_robot_kl >= 0:
            raise ConfigError(
                f"own_robot_kl must be >= 0 (0: PPO's annealed rate), got {self.own_robot_kl}"
            )
        if not self.new_robot_std_scale > 0:
            raise ConfigError(
                f"new_robot_std_scale must be positive (1: the source's std), got "
                f"{self.new_robot_std_scale}"
            )
        if not 0.0 <= self.p_start <= 1.0:
            raise ConfigError(f"p_start must be in [0, 1], got {self.p_start}")
        if not 0.0 <= self.p_ramp_fraction <= 1.0:
            raise ConfigError(f"p_ramp_fraction must be in [0, 1], got {self.p_ramp_fraction}")
        if self.eps <= 0 or self.perf_episodes < 1 or self.perf_max_steps < 1:
            raise ConfigError("eps, perf_episodes and perf_max_steps must be positive")
        self._check_start_and_kickstart()
        self._check_mixing_options_act()

    def _check_start_and_kickstart(self) -> None:
        if self.start_rule not in ("nearest", "evaluation"):
            raise ConfigError(
                f"start_rule must be 'nearest' or 'evaluation', got {self.start_rule!r}"
            )
        if self.rank_episodes < 1:
            raise ConfigError(f"rank_episodes must be positive, got {self.rank_episodes}")
        if not self.kickstart >= 0:
            raise ConfigError(f"kickstart must be >= 0 (0: off), got {self.kickstart}")
        if self.kickstart_omega not in ("performance", "value"):
            raise ConfigError(
                f"kickstart_omega must be 'performance' or 'value', got {self.kickstart_omega!r}"
            )
        if not 0.0 < self.kickstart_fraction <= 1.0:
            raise ConfigError(
                f"kickstart_fraction must be in (0, 1], got {self.kickstart_fraction}"
            )
        if self.kickstart and self.p_start < 1.0:
            raise ConfigError(
                f"--kickstart {self.kickstart} distils toward the sources beside a target that "
                f"acts alone, but p starts at {self.p_start} (lateral mixing); use one of the "
                "two: --p-start 1 with --kickstart, or --kickstart 0 with the mixing"
            )

    def _check_mixing_options_act(self) -> None:
        """Options of the lateral mixing do nothing at p = 1 from the start (``finetune``):
        a run asking for them must say where p starts."""
        if self.p_start < 1.0:
            return
        asked = [
            flag
            for flag, on in (
                ("--mix-output", self.mix_output),
                ("--lateral additive", self.lateral == "additive"),
                ("--adapters", self.adapters),
                ("--learn-p", self.learn_p),
                ("--weighting performance", self.weighting == "performance"),
                ("--omega-distance relative", self.omega_distance == "relative"),
                ("--omega-temperature", self.omega_temperature != 1.0),
            )
            if on
        ]
        if asked:
            raise ConfigError(
                f"{', '.join(asked)} only act(s) while p < 1, and p starts at 1 "
                f"(preset {self.preset!r}: no lateral mixing); add --preset paper or a "
                "--p-start below 1"
            )

    def effective_run(self, run: RunConfig) -> RunConfig:
        """``run`` as it trains (``turret.algos.run_setup.effective_run``; idempotent). Where
        the target starts as a trained policy: of its own robot, PPO's adaptive rate at
        ``own_robot_kl`` unless ``--ppo.adaptive-kl`` is given; of another robot,
        ``init_std_scale`` at ``new_robot_std_scale`` unless ``run`` sets one other than 1.

        Raises:
            ConfigError: ``--ppo.lr-warmup`` where the adaptive rate would apply.
            CheckpointError: a source (or ``init_from``) has no readable checkpoint.
        """
        ppo, scale = run.ppo, run.init_std_scale
        sets_rate = bool(self.own_robot_kl) and ppo.adaptive_kl is None
        sets_scale = scale == 1.0 and self.new_robot_std_scale != 1.0
        has_start = bool(run.init_from or (self.init_target and self.sources))
        if not (has_start and (sets_rate or sets_scale)):
            return run  # nothing to set: the sources' checkpoints are not read
        start = own_robot_start(
            self.sources, self.init_target, run, self.start_rule, self.rank_episodes
        )
        if start is not None and sets_rate:
            if ppo.lr_warmup:
                raise ConfigError(
                    f"--ppo.lr-warmup warms up PPO's annealed rate, but the target starts as "
                    f"{start!r}, a policy of its own robot, which trains with the KL-adaptive "
                    f"rate (--own-robot-kl {self.own_robot_kl}); add --own-robot-kl 0 to warm "
                    "up PPO's rate instead"
                )
            ppo = dataclasses.replace(ppo, adaptive_kl=self.own_robot_kl)
        if start is None and sets_scale:
            scale = self.new_robot_std_scale
        return dataclasses.replace(run, ppo=ppo, init_std_scale=scale)

    @classmethod
    def legacy_defaults(cls) -> dict:
        """What a config saved before transfer presets stands for: the ``paper`` formula
        (keys it lacks, such as ``preset`` and ``init_target``, take the paper's values);
        its target network reads as ``StructuredConfig``'s saved configs do."""
        fields = {
            f.name: f.default
            for f in dataclasses.fields(cls)
            if f.default is not dataclasses.MISSING
        }
        return {
            **fields,
            **TRANSFER_PRESETS["paper"],
            "preset": "paper",
            "target": StructuredConfig.legacy_defaults(),
        }

    @classmethod
    def upgrade_dict(cls, d: dict) -> dict:
        """A saved config in today's form (``turret.persist.config.from_dict``)."""
        if "preset" in d:  # saved before own_robot_kl (PPO's rate) or new_robot_std_scale
            return {"own_robot_kl": 0.0, "new_robot_std_scale": 1.0, **d}
        legacy = {k: v for k, v in cls.legacy_defaults().items() if k != "target"}
        return {**legacy, **d}
