"""``turret train``, ``transfer``, ``untrained`` and ``demo``: the commands that train."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from turret.algos.stop import TrainingStopped, exit_status
from turret.errors import ConfigError
from turret.experiments.demo import DemoConfig
from turret.nn.config import PRESETS
from turret.nn.nervenet import NerveNetConfig, SnowflakeConfig
from turret.nn.structured import StructuredConfig
from turret.nn.swat import SWATConfig
from turret.persist.config import PPOConfig, RunConfig
from turret.transfer.cat import CATConfig
from turret.transfer.config import DEFAULT_TRANSFER_PRESET, TransferConfig, TransferPreset


@dataclasses.dataclass(frozen=True)
class TrainCommand:
    """``turret train --env ENV --method METHOD ...``."""

    run: Annotated[RunConfig, tyro.conf.arg(name="")]
    model: StructuredConfig = dataclasses.field(default_factory=StructuredConfig)
    """Structured network of method ``turret`` (``--propagation mean``: "w/o attention")."""
    nervenet: NerveNetConfig = dataclasses.field(default_factory=NerveNetConfig)
    """Network of method ``nervenet``."""
    snowflake: SnowflakeConfig = dataclasses.field(default_factory=SnowflakeConfig)
    """Network of method ``snowflake`` (NerveNet with all but the GRUs frozen)."""
    swat: SWATConfig = dataclasses.field(default_factory=SWATConfig)
    """Network of method ``swat`` (structure-aware transformer)."""


def _model_config(method: str, cmd: TrainCommand) -> Any:
    from turret.algos.policy import get_method

    spec = get_method(method)
    if method in ("turret-transfer", "cat"):
        raise ConfigError(
            f"method {method!r} transfers from trained sources: run `turret transfer --method "
            f"{method} --env TARGET --source SOURCE ...` (`turret transfer --help`)"
        )
    options = {
        "--model.*": cmd.model, "--nervenet.*": cmd.nervenet, "--snowflake.*": cmd.snowflake,
        "--swat.*": cmd.swat,
    }  # fmt: skip
    chosen = None
    for flag, cfg in options.items():
        if type(cfg) is spec.config_cls:
            chosen = cfg
        elif cfg != type(cfg)():
            raise ConfigError(
                f"{flag} configure another method's network; method {method!r} does not use them"
            )
    return chosen


class _Progress:
    """A tqdm bar over env steps with steps/s and the mean of the last 10 returns."""

    def __init__(self, total: int, desc: str | None = None):
        self.total, self.desc = total, desc
        self.bar = None
        self.recent: list[float] = []

    def __call__(self, row: dict[str, Any]) -> None:
        from tqdm import tqdm

        if self.bar is None:  # created at the first update, so errors print without a bar
            self.bar = tqdm(
                total=self.total, initial=row["global_step"], unit="step", desc=self.desc,
                dynamic_ncols=True,
            )  # fmt: skip
        ret = row["charts/episodic_return"]
        if not math.isnan(ret):
            self.recent = [*self.recent[-9:], ret]
        self.bar.n = row["global_step"]
        extra = {"p": f"{row['transfer/p']:.2f}"} if "transfer/p" in row else {}
        mean = f"{sum(self.recent) / len(self.recent):.1f}" if self.recent else "-"
        self.bar.set_postfix(sps=f"{row['charts/SPS']:.0f}", ret=mean, **extra, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _train(run: RunConfig, model_cfg: Any) -> None:
    from turret.algos.ppo import train

    progress = _Progress(run.num_updates * run.ppo.steps_per_update)
    try:
        result = train(run, model_cfg, callback=progress)
    finally:
        progress.close()
    last = result.metrics[-1] if result.metrics else None
    if last is not None:
        # An update can end no episode (HalfCheetah's never terminate): report the last
        # update that did.
        returns = [r["charts/episodic_return"] for r in result.metrics]
        finished = [r for r in returns if not math.isnan(r)]
        recent = f"{finished[-1]:.1f}" if finished else "- (no episode finished yet)"
        print(
            f"{'stopped' if result.stopped_by else 'done'}: {last['global_step']} steps, "
            f"last episodic return {recent}"
        )
    print(f"run directory: {result.run_dir.path}")
    if result.stopped_by:
        print(f"stopped by {result.stopped_by} with a checkpoint; continue with --resume")
        # Non-zero so that a script running several trainings in a row stops too.
        sys.exit(exit_status(result.stopped_by))


def train_command(cfg: TrainCommand) -> None:
    """Train a policy with PPO; writes config, metrics, TensorBoard events and checkpoints."""
    _train(cfg.run, _model_config(cfg.run.method, cfg))


@dataclasses.dataclass(frozen=True)
class TransferCommand:
    """``turret transfer --env TARGET --source SRC --source SRC ...``."""

    env: str
    """Target env id (any robot, see `turret robots`)."""
    method: Literal["turret-transfer", "cat"] = "turret-transfer"
    """turret-transfer (default): TURRET's transfer from structured sources (`turret train --method turret`, the options below). cat: the CAT baseline, an MLP student taught by MLP `ppo` sources through learned state/action correspondences (the --cat.* options; docs/baselines.md)."""
    env_kwargs: str = ""
    """Target env constructor arguments as a JSON object (see `turret train --help`)."""
    source: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """A source policy: run directory of `turret train --method turret` (with --method cat: of `turret train --method ppo`) or a zoo name (`turret zoo`). Repeat the flag for several sources (any number >= 1)."""
    total_timesteps: int = 1_000_000
    """Environment steps to train the target for."""
    seed: int = 1
    """Seed of torch, the environments and everything else random."""
    num_envs: int = 16
    """Environments stepped in parallel."""
    run_dir: Path | None = None
    """Run directory (default: runs/ENV__turret-transfer__sSEED)."""
    resume: bool = False
    """Continue the run in --run-dir from its last checkpoint."""
    init_from: str | None = None
    """Start the target network from this trained policy's weights wherever they fit (a run directory or zoo name; e.g. one of the sources)."""
    preset: TransferPreset = DEFAULT_TRANSFER_PRESET
    """Transfer preset. finetune (default): the target network starts as the source nearest in size (all its weights, per joint with per-joint sources, and its std, scaled x0.6 when the source is another robot's: --new-robot-std-scale) and trains with PPO; no lateral mixing. Measured on Centipede-{6,4} -> Centipede-8 and -> Centipede-12 (docs/transfer_study.md, 3 seeds each) it beats learning from scratch by far (on Centipede-12 it reaches scratch's 1M-step return within 14k steps), and its policies walk where a trained std alone only teaches standing; the paper's mixing did not beat scratch, and mixing after a fine-tune start collapsed. It trains at PPO's annealed rate on a new robot, and with the KL-adaptive rate (--own-robot-kl 0.01) when it starts as a policy of the target's own robot (self-transfer), whose start PPO's rate wrecks in the first updates (Hopper, Centipede-4); on Centipede-8 and -12 PPO's rate ends higher. The source's std makes a new robot fall in its first rollouts: at x0.6 the Centipede-6 -> 8 jumpstart is 2096.7 against 1311.3 (3 and 6 seeds), and the Centipede-12 AUC 1766.0 against 1349.4 (3 seeds each). paper: the paper's formula exactly (lateral mixing of hidden layers, p from 0 to 1 over half of training, omega = softmax(1/d^2)). The options below override the preset."""
    weighting: Literal["distance", "performance"] = "distance"
    """distance: TURRET's per-state omega; performance: the "w/o distance" ablation."""
    p_start: float | None = None
    """Target independence p at the start of training (default: from preset)."""
    p_ramp_fraction: float | None = None
    """Fraction of training over which p rises linearly to 1, then sources are dropped (default: from preset)."""
    omega_temperature: float | None = None
    """omega = softmax(1 / (tau * d^2)); 1 is the paper, smaller sharpens (docs/transfer.md; default: from preset)."""
    omega_distance: Literal["absolute", "relative"] | None = None
    """absolute: d^2 as in the paper; relative: d^2 over its mean across sources (scale-free; default: from preset)."""
    mix_output: bool | None = None
    """Also mix the action output layer with the sources' action means (per joint with --model.action-decoder per_joint); the paper mixes hidden layers only (default: from preset)."""
    lateral: Literal["convex", "additive"] | None = None
    """convex: z = p z + (1-p) sum_i omega_i z_i (the paper); additive: z = z + (1-p) sum_i omega_i z_i, so the target's own layers train at full rate while p is small (default: from preset)."""
    adapters: bool | None = None
    """Learned matrices U_i^j (identity at the start) on each source's hidden pre-activations before mixing (Progressive Networks, CAT; default: from preset)."""
    learn_p: bool | None = None
    """p = max(schedule, a learned share) with CAT/MIKT's learnable logits (0.47 at the start; default: from preset)."""
    init_target: bool | None = None
    """Start the target network from the source with the nearest number of actions, wherever the weights fit (as --init-from does; an explicit --init-from wins; default: from preset)."""
    own_robot_kl: float | None = None
    """KL target of PPO's adaptive learning rate when the target starts as a policy of its own robot (self-transfer, or training a policy further), whose first updates at PPO's rate wreck it; on a new robot PPO's rate stays. 0: PPO's rate there too; --ppo.adaptive-kl wins where given (default: from preset; finetune 0.01, paper 0)."""
    new_robot_std_scale: float | None = None
    """Multiply the action std of the target's start by this when the start (init_target, --init-from) is a policy of another robot, whose std makes the new robot fall in its first rollouts; a start on its own robot keeps its std. 1: the source's std; --init-std-scale other than 1 wins (default: from preset; finetune 0.6, paper 1)."""
    init_std_scale: float = 1.0
    """Multiply the action std the target's start copies (init_target, --init-from) by this, on any robot; 1 leaves it to --new-robot-std-scale (see `turret train --help`)."""
    jumpstart_episodes: int = 0
    """Before the first update, run this many whole episodes of the initial (transferred) policy and write their returns to RUN/jumpstart.json (see `turret train --help`). 0 = off."""
    model: StructuredConfig = dataclasses.field(default_factory=StructuredConfig)
    """The target's structured network (``--propagation mean``: "w/o attention")."""
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """PPO hyperparameters."""
    cat: CATConfig = dataclasses.field(default_factory=CATConfig)
    """CAT's student, correspondences and coefficients (--method cat only)."""


#: TransferCommand fields that configure TURRET's transfer alone (refused with --method cat).
_TURRET_ONLY = (
    "preset", "weighting", "p_start", "p_ramp_fraction", "omega_temperature", "omega_distance",
    "mix_output", "lateral", "adapters", "learn_p", "init_target", "own_robot_kl",
    "new_robot_std_scale", "init_from", "init_std_scale", "model",
)  # fmt: skip


def _check_method_options(cfg: TransferCommand) -> None:
    """Options of the method not chosen are an error, not silently ignored."""
    default = TransferCommand(env=cfg.env)
    if cfg.method == "cat":
        given = [f for f in _TURRET_ONLY if getattr(cfg, f) != getattr(default, f)]
        if given:
            flags = ", ".join(
                "--" + f.replace("_", "-") + (".*" if f == "model" else "") for f in given
            )
            raise ConfigError(
                f"{flags} configure TURRET's transfer; --method cat does not use them (its "
                "options are --cat.*)"
            )
    elif cfg.cat != default.cat:
        raise ConfigError("--cat.* options need --method cat")


def _target_network_from_sources(cfg: TransferCommand) -> TransferCommand:
    """The target network takes the sources' where the command leaves it open.

    Without ``--model.*`` options and with sources of one network, the target is that
    network, so that a start copied from a source (``init_target``, ``--init-from``) acts as
    the source does: the command's default network is ``lean``, the zoo's Hopper is
    ``paper``, and a partial copy into another network starts as another policy. Otherwise,
    with sources that all have one decoder a target left at its preset's decoder gets theirs
    (lateral connections and a complete start need the sources' decoder).
    """
    from turret.experiments.zoo import source_network_config
    from turret.persist.config import from_dict

    saved = [source_network_config(s) for s in cfg.source]
    if not saved or any(n is None for n in saved):
        return cfg  # no source, or not a structured one: TransferConfig says so with the fix
    networks = [from_dict(StructuredConfig, n) for n in saved]
    if cfg.model == StructuredConfig() and all(n == networks[0] for n in networks):
        if networks[0] != cfg.model:
            print(
                f"the target network is the sources' ({networks[0].preset} preset, "
                f"{networks[0].action_decoder} action decoder; --model.* options choose another)"
            )
        return dataclasses.replace(cfg, model=networks[0])
    decoder = networks[0].action_decoder
    shared = all(n.action_decoder == decoder for n in networks)
    preset_decoder = PRESETS[cfg.model.preset]["action_decoder"]
    if shared and decoder != cfg.model.action_decoder == preset_decoder:
        print(f"the sources have {decoder} action decoders; so has the target network")
        return dataclasses.replace(
            cfg, model=dataclasses.replace(cfg.model, action_decoder=decoder)
        )
    return cfg


def transfer_command(cfg: TransferCommand) -> None:
    """Train a target robot from frozen source policies (TURRET's transfer, or CAT's)."""
    _check_method_options(cfg)
    if cfg.method == "cat":
        model: Any = dataclasses.replace(cfg.cat, sources=cfg.source)
        _train(_transfer_run(cfg), model)
        return
    _train(_transfer_run(cfg), transfer_config(_target_network_from_sources(cfg)))


def transfer_config(cfg: TransferCommand) -> TransferConfig:
    """The ``TransferConfig`` of the command: every option the two share by name, plus
    ``--source`` as ``sources`` and ``--model.*`` as ``target``."""
    shared = {f.name for f in dataclasses.fields(TransferConfig)}
    shared &= {f.name for f in dataclasses.fields(TransferCommand)}
    return TransferConfig(
        sources=cfg.source, target=cfg.model, **{name: getattr(cfg, name) for name in shared}
    )


def _transfer_run(cfg: TransferCommand) -> RunConfig:
    return RunConfig(
        env=cfg.env, env_kwargs=cfg.env_kwargs, method=cfg.method,
        total_timesteps=cfg.total_timesteps,
        seed=cfg.seed, num_envs=cfg.num_envs, run_dir=cfg.run_dir, resume=cfg.resume, ppo=cfg.ppo,
        init_from=cfg.init_from, init_std_scale=cfg.init_std_scale,
        jumpstart_episodes=cfg.jumpstart_episodes,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class UntrainedConfig:
    """``turret untrained --env ENV --run-dir DIR``: a noise-source control."""

    env: str
    """Robot the untrained network is built for."""
    run_dir: Path
    """Where model.safetensors / model.json go (usable as --source and --init-from)."""
    seed: int = 0
    """Seed of the random weights."""
    normaliser_from: str | None = None
    """Copy this trained policy's observation normaliser (run directory or zoo name), so only the weights differ from it."""
    log_std_from: str | None = None
    """Copy this trained policy's log-std too (same robot): the noise control of a fine-tune (--init-from, init_target), which starts with the source's std."""
    model: StructuredConfig = dataclasses.field(default_factory=StructuredConfig)
    """The network (match the sources it stands in for, e.g. --model.preset paper for the zoo's)."""


def untrained_command(cfg: UntrainedConfig) -> None:
    """Save an untrained structured policy: the noise-source control of a transfer."""
    from turret.experiments.controls import save_untrained

    path = save_untrained(
        cfg.env, cfg.run_dir, cfg.model, cfg.seed, cfg.normaliser_from, cfg.log_std_from
    )
    print(f"untrained {cfg.model.preset} policy for {cfg.env}: {path}")


def demo_command(cfg: DemoConfig) -> None:
    """The main job: TURRET transfer vs from scratch on Centipede-8, with plot and summary."""
    from turret.experiments.demo import run_demo
    from turret.persist.provenance import code_version

    bars: dict[str, _Progress] = {}

    def progress(label: str, row: dict[str, Any]) -> None:
        if label not in bars:
            for bar in bars.values():
                bar.close()
            bars[label] = _Progress(cfg.total_timesteps, desc=label)
        bars[label](row)

    try:
        summary, png, changed = run_demo(cfg, progress)
    except TrainingStopped as e:
        print(f"demo {e} with a checkpoint; run `turret demo` again to continue")
        sys.exit(e.exit_code)
    finally:
        for bar in bars.values():
            bar.close()
    cpu = code_version()["cpu"]  # as the runs recorded it
    # Another CPU's matrix kernels round differently, and one seed's numbers move with them.
    print(
        f"\n{cfg.target}, {cfg.total_timesteps:,} steps, seed {cfg.seed}; CPU {cpu['model']} "
        f"(PyTorch kernels {cpu['torch_capability']})"
    )
    print(f"{'method':<28} {'jumpstart':>10} {'AUC (mean return)':>18} {'final return':>13}")
    for label, t in summary.items():
        print(
            f"{label:<28} {t['jumpstart_mean']:>10.1f} {t['auc_mean']:>18.1f} "
            f"{t['final_mean']:>13.1f}"
        )
    print(f"learning curves: {png}")
    if changed:
        print(
            f"note: the transfer run in {cfg.out_dir} was trained with earlier weights of "
            f"{', '.join(changed)} (saved in the run), not the current ones. To rerun with the "
            f"current sources, remove {cfg.out_dir} or pass --out-dir NEW_DIR."
        )
