"""The ``turret`` command: one subcommand per task, each a function of one config dataclass.

``turret train --env Hopper --method ppo --total-timesteps 1000000 --seed 1 --num-envs 16
--run-dir runs/hopper_s1`` trains; ``turret eval --run runs/hopper_s1 --episodes 10``
prints the mean and std of the return. ``--help`` on any subcommand lists its options
(the config fields' docstrings).

To add a subcommand, write a frozen dataclass for its options and a function taking it,
and add ``"name": (ConfigClass, function)`` to ``COMMANDS``. Library code logs through
``logging``; this module owns the terminal (progress bar, tables) and turns ``TurretError``
into a one-line message and exit status 2.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import tyro

from turret.algos.stop import TrainingStopped, exit_status
from turret.errors import ConfigError, TurretError
from turret.experiments.demo import DemoConfig
from turret.nn.nervenet import NerveNetConfig, SnowflakeConfig
from turret.nn.structured import StructuredConfig
from turret.nn.swat import SWATConfig
from turret.persist.config import PPOConfig, RunConfig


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
    options = {
        "--model.*": cmd.model, "--nervenet.*": cmd.nervenet, "--snowflake.*": cmd.snowflake,
        "--swat.*": cmd.swat,
    }  # fmt: skip
    chosen = None
    for flag, cfg in options.items():
        if type(cfg) is spec.config_cls:
            chosen = cfg
        elif cfg != type(cfg)():
            raise ConfigError(f"{flag} configure another method's network, not {method!r}'s")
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
    env_kwargs: str = ""
    """Target env constructor arguments as a JSON object (see `turret train --help`)."""
    source: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """A source policy: run directory of `turret train --method turret` or a zoo name (`turret zoo`). Repeat the flag for several sources (any number >= 1)."""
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
    weighting: Literal["distance", "performance"] = "distance"
    """distance: TURRET's per-state omega; performance: the "w/o distance" ablation."""
    p_start: float = 0.0
    """Target independence p at the start of training."""
    p_ramp_fraction: float = 0.5
    """Fraction of training over which p rises linearly to 1 (then sources are dropped)."""
    omega_temperature: float = 1.0
    """omega = softmax(1 / (tau * d^2)); 1 is the paper, smaller sharpens (docs/transfer.md)."""
    omega_distance: Literal["absolute", "relative"] = "absolute"
    """absolute: d^2 as in the paper; relative: d^2 over its mean across sources (scale-free)."""
    mix_output: bool = False
    """Also mix the action output layer with the sources' action means (per joint with --model.action-decoder per_joint); the paper mixes hidden layers only."""
    lateral: Literal["convex", "additive"] = "convex"
    """convex: z = p z + (1-p) sum_i omega_i z_i (the paper); additive: z = z + (1-p) sum_i omega_i z_i, so the target's own layers train at full rate while p is small."""
    adapters: bool = False
    """Learned matrices U_i^j (identity at the start) on each source's hidden pre-activations before mixing (Progressive Networks, CAT)."""
    learn_p: bool = False
    """p = max(schedule, a learned share) with CAT/MIKT's learnable logits (0.47 at the start)."""
    model: StructuredConfig = dataclasses.field(default_factory=StructuredConfig)
    """The target's structured network (``--propagation mean``: "w/o attention")."""
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """PPO hyperparameters."""


def transfer_command(cfg: TransferCommand) -> None:
    """Train a target robot with TURRET's adaptive transfer from frozen source policies."""
    from turret.transfer.config import TransferConfig

    model = TransferConfig(
        sources=cfg.source, weighting=cfg.weighting, p_start=cfg.p_start,
        p_ramp_fraction=cfg.p_ramp_fraction, omega_temperature=cfg.omega_temperature,
        omega_distance=cfg.omega_distance, mix_output=cfg.mix_output, lateral=cfg.lateral,
        adapters=cfg.adapters, learn_p=cfg.learn_p, target=cfg.model,
    )  # fmt: skip
    run = RunConfig(
        env=cfg.env, env_kwargs=cfg.env_kwargs, method="turret-transfer",
        total_timesteps=cfg.total_timesteps,
        seed=cfg.seed, num_envs=cfg.num_envs, run_dir=cfg.run_dir, resume=cfg.resume, ppo=cfg.ppo,
        init_from=cfg.init_from,
    )  # fmt: skip
    _train(run, model)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """``turret eval --run DIR --episodes K``."""

    run: Path
    """Run directory (or a model checkpoint) to evaluate."""
    episodes: int = 10
    """Number of episodes (one per env, run as a batch)."""
    seed: int = 12345
    """Seed of the evaluation envs (differs from training seeds by default)."""
    stochastic: bool = False
    """Sample actions instead of taking the distribution's mean."""
    env: str | None = None
    """Evaluate on this env instead of the one the policy was trained on."""
    env_kwargs: str | None = None
    """Env constructor arguments as a JSON object (default: those of training, unless --env names another env)."""


def eval_command(cfg: EvalConfig) -> None:
    """Evaluate a trained policy and print the mean and std of its return."""
    import numpy as np

    from turret.algos.evaluate import evaluate
    from turret.algos.loading import load_policy
    from turret.persist.config import parse_env_kwargs

    policy, meta = load_policy(cfg.run)
    env_id = cfg.env or meta["env"]["env_id"]
    if env_id != meta["env"]["env_id"] and hasattr(policy, "for_morphology"):
        import turret  # zero-shot on another robot: a per-type policy (NerveNet) rebinds

        with_kwargs = parse_env_kwargs(cfg.env_kwargs) if cfg.env_kwargs else {}
        policy = policy.for_morphology(turret.make(env_id, **with_kwargs).unwrapped.morphology)
    if cfg.env_kwargs is not None:
        env_kwargs = parse_env_kwargs(cfg.env_kwargs)
    else:
        same_env = env_id == meta["env"]["env_id"]
        env_kwargs = meta["env"].get("env_kwargs", {}) if same_env else {}
    returns = evaluate(
        policy,
        env_id,
        meta["env"]["obs_mode"],
        cfg.episodes,
        cfg.seed,
        not cfg.stochastic,
        env_kwargs,
    )
    print(f"{env_id}: {meta['method']} after {meta.get('global_step', '?')} steps")
    print(
        f"return over {cfg.episodes} episodes: mean {np.mean(returns):.2f}  std {np.std(returns):.2f}"
        f"  min {np.min(returns):.2f}  max {np.max(returns):.2f}"
    )


@dataclasses.dataclass(frozen=True)
class RobotsConfig:
    """``turret robots [NAME] [--dot]``."""

    name: tyro.conf.Positional[str | None] = None
    """A robot (name, registered id or MJCF path) to show; omit to list them all."""
    dot: bool = False
    """Print the graph as Graphviz DOT (pipe into `dot -Tpng -o robot.png`)."""


def robots_command(cfg: RobotsConfig) -> None:
    """List the robots, or show one robot's morphology graph as the network sees it."""
    import warnings

    import turret
    from turret.envs.morphology import describe

    if cfg.name is None:
        for name, text in turret.list_robots():
            print(f"{name:<14} {text}")
        print("any MJCF     turret.make('path/to/robot.xml'): motor-actuated hinges, one root body")
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = turret.make(cfg.name).unwrapped
    print(env.morphology.to_dot() if cfg.dot else describe(env.morphology, env.model), end="\n")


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
    model: StructuredConfig = dataclasses.field(default_factory=StructuredConfig)
    """The network (match the sources it stands in for, e.g. --model.preset paper for the zoo's)."""


def untrained_command(cfg: UntrainedConfig) -> None:
    """Save an untrained structured policy: the noise-source control of a transfer."""
    from turret.experiments.controls import save_untrained

    path = save_untrained(cfg.env, cfg.run_dir, cfg.model, cfg.seed, cfg.normaliser_from)
    print(f"untrained {cfg.model.preset} policy for {cfg.env}: {path}")


@dataclasses.dataclass(frozen=True)
class ZooConfig:
    """``turret zoo``."""


def zoo_command(cfg: ZooConfig) -> None:
    """List the trained source policies shipped with turret and their final returns."""
    from turret.experiments.zoo import list_zoo

    entries = list_zoo()
    if not entries:
        print("the zoo is empty")
        return
    print(f"{'name':<14} {'env':<14} {'method':<8} {'preset':<7} {'steps':>9} {'final return':>12}")
    for e in entries:
        print(
            f"{e['name']:<14} {e['env']:<14} {e['method']:<8} {e.get('preset') or '-':<7} "
            f"{e['steps']:>9,} {e['final_return']:>12.1f}"
        )
    print("use one as a source: turret transfer --env TARGET --source NAME ...")


@dataclasses.dataclass(frozen=True)
class OmegaConfig:
    """``turret omega --run DIR``."""

    run: Path
    """Run directory of `turret transfer`."""
    out: Path | None = None
    """PNG to write (default: RUN/omega.png)."""
    seed: int = 0
    """Seed of the episode's env."""
    max_steps: int = 1000
    """Step cap of the episode."""
    temperature: float | None = None
    """Weigh the sources at this omega temperature tau instead of the run's own (--omega-temperature, 1 = the paper); the episode's actions stay the run's."""
    distance: Literal["absolute", "relative"] | None = None
    """Weigh the sources with this --omega-distance instead of the run's own."""


def omega_command(cfg: OmegaConfig) -> None:
    """Plot which source the target listens to (omega_i) over one episode."""
    import numpy as np

    from turret.analysis.omega import rollout_omega
    from turret.analysis.plots import plot_omega

    omega, sq_dist, names, ret = rollout_omega(
        cfg.run, cfg.seed, cfg.max_steps, temperature=cfg.temperature, distance=cfg.distance
    )
    out = cfg.out or Path(cfg.run) / "omega.png"
    labels = [f"source {i}: {n}" for i, n in enumerate(names)]
    # how the weights were recomputed, if not as the run trained: " at tau T (D d^2)"
    reweighed = "" if cfg.temperature is None else f" at tau {cfg.temperature:g}"
    reweighed += "" if cfg.distance is None else f" ({cfg.distance} d^2)"
    title = f"{Path(cfg.run).name}: omega{reweighed} over one episode, return {ret:.1f}"
    plot_omega(omega, labels, out, title)
    means = ", ".join(f"{n} {m:.2f}" for n, m in zip(names, np.mean(omega, 0), strict=True))
    print(f"{len(omega)} steps, return {ret:.1f}; mean omega{reweighed}: {means}")
    for i, name in enumerate(names):
        lo, mid, hi = np.percentile(sq_dist[:, i], [5, 50, 95])
        w_lo, w_hi = np.percentile(omega[:, i], [5, 95])
        print(
            f"  {name}: ||s_emb - s_emb_i||^2 5/50/95% {lo:.4g} / {mid:.4g} / {hi:.4g}; "
            f"omega 5-95% {w_lo:.3f}-{w_hi:.3f}"
        )
    print(f"wrote {out}")


def demo_command(cfg: DemoConfig) -> None:
    """The main job: TURRET transfer vs from scratch on Centipede-8, with plot and summary."""
    from turret.experiments.demo import run_demo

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
    print(f"\n{cfg.target}, {cfg.total_timesteps:,} steps, seed {cfg.seed}")
    print(f"{'method':<22} {'jumpstart':>10} {'AUC (mean return)':>18} {'final return':>13}")
    for label, t in summary.items():
        print(
            f"{label:<22} {t['jumpstart_mean']:>10.1f} {t['auc_mean']:>18.1f} "
            f"{t['final_mean']:>13.1f}"
        )
    print(f"learning curves: {png}")
    if changed:
        print(
            f"note: the transfer run in {cfg.out_dir} was trained with earlier weights of "
            f"{', '.join(changed)} (saved in the run), not the current ones. To rerun with the "
            f"current sources, remove {cfg.out_dir} or pass --out-dir NEW_DIR."
        )


@dataclasses.dataclass(frozen=True)
class CurvesConfig:
    """``turret curves --group LABEL=DIR,DIR ... --out PNG``."""

    group: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """``LABEL=RUN_DIR[,RUN_DIR...]``: one curve (mean +- std over its runs); repeatable."""
    out: Path = Path("curves.png")
    """PNG to write."""
    title: str = ""
    """Figure title."""
    total_timesteps: int | None = None
    """Compute the area under the curve up to this step (default: each run's end); jumpstart and final return still use each run's whole curve."""
    until_step: int | None = None
    """Cut every run at this step before plotting and computing all three metrics, to compare runs of different lengths (e.g. unfinished ones) at one budget."""


def curves_command(cfg: CurvesConfig) -> None:
    """Plot learning curves of run groups and print jumpstart, AUC and final return."""
    from turret.analysis.metrics import read_curve, summarize
    from turret.analysis.plots import plot_learning_curves

    groups = {}
    for spec in cfg.group:
        label, sep, dirs = spec.partition("=")
        if not sep or not dirs:
            raise ConfigError(f"--group wants LABEL=RUN_DIR[,RUN_DIR...], got {spec!r}")
        groups[label] = [Path(d) for d in dirs.split(",")]
        missing = [str(d) for d in groups[label] if not (d / "metrics.csv").is_file()]
        if missing:
            raise ConfigError(f"no metrics.csv in {', '.join(missing)}")
    if not groups:
        raise ConfigError("pass at least one --group LABEL=RUN_DIR[,RUN_DIR...]")
    if cfg.until_step is not None:
        if cfg.until_step <= 0:
            raise ConfigError(f"--until-step must be positive, got {cfg.until_step}")
        ends = {d: read_curve(d)[0].max(initial=0.0) for dirs in groups.values() for d in dirs}
        short = [f"{d} ({end:,.0f})" for d, end in ends.items() if end < cfg.until_step]
        if short:
            print(
                f"note: these runs end before step {cfg.until_step:,}, so their metrics cover "
                f"fewer steps: {', '.join(short)}",
                file=sys.stderr,
            )
    png = plot_learning_curves(groups, cfg.out, cfg.title, until_step=cfg.until_step)
    print(
        "| method | runs | steps | jumpstart | AUC (mean return; 95% CI) | final return (95% CI) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for label, dirs in groups.items():
        t = summarize(dirs, cfg.total_timesteps, cfg.until_step)
        print(
            f"| {label} | {t['runs']:.0f} | {t['steps']:,.0f} | "
            f"{t['jumpstart_mean']:.1f} ± {t['jumpstart_std']:.1f} | "
            f"{t['auc_mean']:.1f} ± {t['auc_std']:.1f} [{t['auc_ci_low']:.1f}, "
            f"{t['auc_ci_high']:.1f}] | {t['final_mean']:.1f} ± "
            f"{t['final_std']:.1f} [{t['final_ci_low']:.1f}, {t['final_ci_high']:.1f}] |"
        )
    print(f"wrote {png}")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """``turret experiment NAME --scale smoke|local|paper [--backend local|ray]``."""

    name: tyro.conf.Positional[str]
    """Experiment: size-transfer, morphology-transfer, ablations, many-sources, large-agents (turret/experiments/specs/NAME.toml), or the path of a spec .toml."""
    scale: Literal["smoke", "local", "paper"] = "smoke"
    """smoke: minutes (CI-sized); local: fits this machine (hours to days); paper: the paper's protocol (5 seeds x 10M steps; a cluster)."""
    backend: Literal["local", "ray"] = "local"
    """local: a pool of worker processes on this machine; ray: Ray tasks (a local Ray instance, or the cluster at --ray-address)."""
    ray_address: str | None = None
    """Address of a running Ray cluster (`ray start --head` prints it; "auto" finds a local one). Default: start a Ray instance on this machine."""
    out: Path | None = None
    """Grid directory (default: runs/experiments/NAME/SCALE). Runs already there are resumed or skipped."""
    workers: int | None = None
    """Runs trained at a time (default: one per CPU core; with --ray-address: as many as the cluster schedules)."""
    device: Literal["cpu", "cuda", "auto"] | None = None
    """Where every run's networks train (see `turret train --help`); default: the spec's (cpu)."""
    dry_run: bool = False
    """List the planned runs and their state (new, partial, finished) without training."""


def experiment_command(cfg: ExperimentConfig) -> None:
    """Run one of the paper's experiment families as a grid of resumable runs."""
    from tqdm import tqdm

    from turret.experiments.runner import run_grid, run_state, write_manifest
    from turret.experiments.spec import load_spec, plan

    spec = load_spec(cfg.name)
    out = cfg.out or Path("runs/experiments") / spec.name / cfg.scale
    runs = plan(spec, cfg.scale, out, cfg.device)
    if cfg.device is not None:
        from turret.algos.ppo import resolve_device

        resolve_device(cfg.device)  # no GPU for --device cuda: say so before any run
    states = {r.key: run_state(r) for r in runs}
    counts = {s: sum(v == s for v in states.values()) for s in ("new", "partial", "finished")}
    steps = sum(r.total_steps for r in runs)
    print(
        f"{spec.name} ({cfg.scale}): {len(runs)} runs, {steps:,} env steps in all; "
        f"{counts['finished']} finished, {counts['partial']} to resume, {counts['new']} new; {out}"
    )
    if cfg.dry_run:
        for r in runs:
            print(f"  {states[r.key]:<8} {r.key}  ({r.run.method}, {r.total_steps:,} steps)")
        return
    write_manifest(spec, cfg.scale, out, runs)
    bar = None

    def progress(g) -> None:
        nonlocal bar
        if bar is None:  # starts at the steps already trained, so its rate is this call's
            bar = tqdm(
                total=steps, initial=g.steps, unit="step", desc=spec.name, dynamic_ncols=True
            )
        bar.n = g.steps
        bar.set_postfix(
            done=f"{g.finished}/{g.runs}", running=g.running, failed=g.failed, refresh=False
        )
        bar.refresh()

    try:
        results = run_grid(runs, cfg.backend, cfg.workers, cfg.ray_address, progress)
    except KeyboardInterrupt:
        print("\nstopped; every run keeps its last checkpoint: rerun the same command to continue")
        sys.exit(130)
    finally:
        if bar is not None:
            bar.close()
    failed = [r for r in results if r["status"] == "failed"]
    stopped = [r for r in results if r["status"] == "stopped"]
    for r in failed:
        print(f"failed: {r['key']}: {r['error']}", file=sys.stderr)
    print(
        f"{len(results) - len(failed) - len(stopped)}/{len(runs)} runs finished; report: turret report {out}"
    )
    if failed or stopped:
        print("rerun the same command to retry or continue the others", file=sys.stderr)
        sys.exit(1)


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """``turret report DIR``."""

    dir: tyro.conf.Positional[Path]
    """A grid directory of `turret experiment` (or any directory holding run directories)."""
    out: Path | None = None
    """Where report.md and its figures go (default: DIR/report)."""
    threshold: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """TASK=RETURN: the return whose time to reach is reported for TASK (default: the from-scratch method's mean final return); repeatable."""


def report_command(cfg: ReportConfig) -> None:
    """Markdown report with IQM, bootstrap CIs and figures of a grid's runs."""
    from turret.analysis.report import write_report

    thresholds = {}
    for item in cfg.threshold:
        task, sep, value = item.partition("=")
        try:
            thresholds[task] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ConfigError(f"--threshold wants TASK=RETURN, e.g. Centipede-12=500, got {item!r}")
    path = write_report(cfg.dir, cfg.out, thresholds)
    print(path.read_text())
    print(f"wrote {path}")


#: name -> (options dataclass, function).
COMMANDS: dict[str, tuple[type, Callable[[Any], None]]] = {
    "demo": (DemoConfig, demo_command),
    "train": (TrainCommand, train_command),
    "transfer": (TransferCommand, transfer_command),
    "eval": (EvalConfig, eval_command),
    "omega": (OmegaConfig, omega_command),
    "curves": (CurvesConfig, curves_command),
    "robots": (RobotsConfig, robots_command),
    "zoo": (ZooConfig, zoo_command),
    "untrained": (UntrainedConfig, untrained_command),
    "experiment": (ExperimentConfig, experiment_command),
    "report": (ReportConfig, report_command),
}


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``turret`` console script."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    choices = tuple(
        Annotated[cls, tyro.conf.subcommand(name, description=fn.__doc__)]
        for name, (cls, fn) in COMMANDS.items()
    )
    config = tyro.cli(
        Union[choices],  # noqa: UP007 (a runtime union of annotated types)
        args=argv,
        prog="turret",
        description="TURRET: multi-source policy transfer with graph neural networks.",
    )
    fn = next(fn for cls, fn in COMMANDS.values() if type(config) is cls)
    try:
        fn(config)
    except TurretError as e:
        print(f"turret: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
