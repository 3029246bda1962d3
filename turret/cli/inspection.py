"""``turret eval``, ``robots``, ``zoo``, ``omega`` and ``curves``: commands that read runs."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from turret.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """``turret eval --run DIR --episodes K``."""

    run: Path
    """Run directory, model checkpoint or zoo name (`turret zoo`) to evaluate."""
    episodes: int = 10
    """Number of episodes (one per env, run as a batch)."""
    seed: int = 12345
    """Seed of the evaluation envs (differs from training seeds by default)."""
    stochastic: bool = False
    """Sample actions instead of taking the distribution's mean."""
    std_scale: float = 1.0
    """With --stochastic: sample with the policy's std times this (what a start with
    `--init-std-scale` samples first; docs/transfer.md)."""
    env: str | None = None
    """Evaluate on this env instead of the one the policy was trained on."""
    env_kwargs: str | None = None
    """Env constructor arguments as a JSON object (default: those of training, unless --env
    names another env)."""


def eval_command(cfg: EvalConfig) -> None:
    """Evaluate a trained policy and print the mean and std of its return."""
    import numpy as np
    import torch

    from turret import api
    from turret.algos.evaluate import evaluate_episodes
    from turret.persist.config import parse_env_kwargs

    # One thread, as training: a second one only spins against a busy core (measured 50x
    # slower beside a training on the 2-core VM) and these networks are small.
    torch.set_num_threads(1)
    env_kwargs = None if cfg.env_kwargs is None else parse_env_kwargs(cfg.env_kwargs)
    agent = api.load(cfg.run, cfg.env, env_kwargs=env_kwargs)
    if cfg.std_scale != 1.0:
        from turret.algos.run_setup import scale_start_std

        if not cfg.stochastic or not cfg.std_scale > 0:
            raise ConfigError(
                f"--std-scale {cfg.std_scale:g}: needs --stochastic (the mean action has no "
                "std) and a positive value"
            )
        print(f"std {scale_start_std(agent.policy, cfg.std_scale)}")
    result = evaluate_episodes(
        agent.policy,
        agent.env_id,
        agent.obs_mode,
        cfg.episodes,
        cfg.seed,
        not cfg.stochastic,
        agent.env_kwargs,
    )
    meta = agent.meta
    env_id = agent.env_id
    returns = result["return"]
    print(f"{env_id}: {meta['method']} after {meta.get('global_step', '?')} steps")
    print(
        f"return over {cfg.episodes} episodes: mean {np.mean(returns):.2f}  std {np.std(returns):.2f}"
        f"  min {np.min(returns):.2f}  max {np.max(returns):.2f}"
    )
    terms = {k.removeprefix("reward_"): v for k, v in result.items() if k.startswith("reward_")}
    parts = [f"length {np.mean(result['length']):.0f}"]
    parts += [f"{name} {np.mean(v):.2f}" for name, v in terms.items()]
    print("per episode, mean: " + "  ".join(parts))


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
        from turret.envs.registry import VARIANT_GRAMMAR

        for name, text in turret.list_robots(variants=True):
            print(f"{name:<22} {text}")
        print(f"{'body variants':<22} {VARIANT_GRAMMAR}")
        print(f"{'any MJCF':<22} turret.make('robot.xml'): motor-actuated hinges, one root body")
        from turret.envs.robot_set import ROBOT_SETS

        for name, robots in ROBOT_SETS.items():  # one policy for several: --env NAME
            print(f"{'set ' + name:<22} {', '.join(robots)}")
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = turret.make(cfg.name).unwrapped
    print(env.morphology.to_dot() if cfg.dot else describe(env.morphology, env.model), end="\n")


@dataclasses.dataclass(frozen=True)
class ZooConfig:
    """``turret zoo [NAME] [--all]``."""

    name: tyro.conf.Positional[str | None] = None
    """A zoo name (a robot's, such as Hopper, or an entry's) whose model card to print; omit
    it to list each robot's recommended source."""
    all: bool = False
    """List every entry: the older sources and the baselines' too."""


def zoo_command(cfg: ZooConfig) -> None:
    """List the recommended source policy of each robot shipped with turret (--all: every
    entry), or print one entry's model card."""
    from turret.experiments.zoo import list_zoo, table_lines, zoo_entry
    from turret.experiments.zoo_card import card_markdown

    if cfg.name is not None:
        print(card_markdown(zoo_entry(cfg.name)), end="")
        return
    if not list_zoo():
        print("the zoo is empty")
        return
    print("\n".join(table_lines(cfg.all)))
    print("transfer from one: turret transfer --env TARGET --source NAME (an MLP: --method cat)")
    print("fine-tune one: turret train --env TARGET --init-from NAME")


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
    """Weigh the sources at this omega temperature tau instead of the run's own
    (--omega-temperature, 1 = the paper); the episode's actions stay the run's."""
    distance: Literal["absolute", "relative"] | None = None
    """Weigh the sources with this --omega-distance instead of the run's own."""


def omega_command(cfg: OmegaConfig) -> None:
    """Plot which source the target listens to (omega_i) over one episode and over training."""
    import numpy as np

    from turret.analysis.metrics import training_omega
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
    plot_omega(omega, labels, out, title, training_omega(cfg.run))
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


@dataclasses.dataclass(frozen=True)
class CurvesConfig:
    """``turret curves --run LABEL=DIR,DIR ... --out PNG``."""

    run: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """``LABEL=RUN_DIR[,RUN_DIR...]``: one curve (the mean over its runs, a 95% t-interval band); repeatable."""
    out: Path = Path("curves.png")
    """PNG to write."""
    title: str = ""
    """Figure title."""
    total_timesteps: int | None = None
    """Compute the area under the curve up to this step (default: each run's end); jumpstart
    and final return still use each run's whole curve."""
    until_step: int | None = None
    """Cut every run at this step before plotting and computing all three metrics, to
    compare runs of different lengths (e.g. unfinished ones) at one budget."""


def curves_command(cfg: CurvesConfig) -> None:
    """Plot learning curves of run groups and print jumpstart, AUC and final return."""
    from turret.analysis.metrics import read_curve, summarize
    from turret.analysis.plots import plot_learning_curves

    groups = {}
    for spec in cfg.run:
        label, sep, dirs = spec.partition("=")
        if not sep or not dirs:
            raise ConfigError(f"--run wants LABEL=RUN_DIR[,RUN_DIR...], got {spec!r}")
        groups[label] = [Path(d) for d in dirs.split(",")]
        missing = [str(d) for d in groups[label] if not (d / "metrics.csv").is_file()]
        if missing:
            raise ConfigError(f"no metrics.csv in {', '.join(missing)}")
    if not groups:
        raise ConfigError("pass at least one --run LABEL=RUN_DIR[,RUN_DIR...]")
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
