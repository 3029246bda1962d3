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
from typing import Annotated, Any, Union

import tyro

from turret.errors import TurretError
from turret.experiments.config import RunConfig


def train_command(cfg: RunConfig) -> None:
    """Train a policy with PPO; writes config, metrics, TensorBoard events and checkpoints."""
    from tqdm import tqdm

    from turret.algos.ppo import train

    bars: list[tqdm] = []  # created at the first update, so errors print without a bar
    recent: list[float] = []

    def progress(row: dict[str, Any]) -> None:
        if not bars:
            total = cfg.num_updates * cfg.ppo.steps_per_update
            bars.append(
                tqdm(total=total, initial=row["global_step"], unit="step", dynamic_ncols=True)
            )
        bar = bars[0]
        ret = row["charts/episodic_return"]
        if not math.isnan(ret):
            recent.append(ret)
            del recent[:-10]
        bar.n = row["global_step"]
        bar.set_postfix(
            sps=f"{row['charts/SPS']:.0f}",
            ret=f"{sum(recent) / len(recent):.1f}" if recent else "-",
            refresh=False,
        )
        bar.refresh()

    try:
        result = train(cfg, callback=progress)
    finally:
        for bar in bars:
            bar.close()
    last = result.metrics[-1] if result.metrics else None
    if last is not None:
        print(
            f"done: {last['global_step']} steps, last episodic return {last['charts/episodic_return']:.1f}"
        )
    print(f"run directory: {result.run_dir.path}")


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


def eval_command(cfg: EvalConfig) -> None:
    """Evaluate a trained policy and print the mean and std of its return."""
    import numpy as np

    from turret.algos.ppo import evaluate
    from turret.experiments.checkpoint import load_policy

    policy, meta = load_policy(cfg.run)
    env_id = cfg.env or meta["env"]["env_id"]
    returns = evaluate(
        policy, env_id, meta["env"]["obs_mode"], cfg.episodes, cfg.seed, not cfg.stochastic
    )
    print(f"{env_id}: {meta['method']} after {meta.get('global_step', '?')} steps")
    print(
        f"return over {cfg.episodes} episodes: mean {np.mean(returns):.2f}  std {np.std(returns):.2f}"
    )


#: name -> (options dataclass, function). The lead adds robots, zoo, transfer, demo, omega.
COMMANDS: dict[str, tuple[type, Callable[[Any], None]]] = {
    "train": (RunConfig, train_command),
    "eval": (EvalConfig, eval_command),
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
