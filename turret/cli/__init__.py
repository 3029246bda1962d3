"""The ``turret`` command: one subcommand per task, each a function of one config dataclass.

``turret train --env Hopper --method ppo --total-timesteps 1000000 --seed 1 --num-envs 16
--run-dir runs/hopper_s1`` trains; ``turret eval --run runs/hopper_s1 --episodes 10``
prints the mean and std of the return. ``--help`` on any subcommand lists its options
(the config fields' docstrings).

To add a subcommand, write a frozen dataclass for its options and a function taking it,
and add ``"name": (ConfigClass, function)`` to ``COMMANDS``. Library code logs through
``logging``; this package owns the terminal (progress bar, tables) and turns ``TurretError``
into a one-line message and exit status 2.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Union

import tyro

from turret.cli.grids import ExperimentConfig, ReportConfig, experiment_command, report_command
from turret.cli.inspection import (
    CurvesConfig,
    EvalConfig,
    OmegaConfig,
    RobotsConfig,
    ZooConfig,
    curves_command,
    eval_command,
    omega_command,
    robots_command,
    zoo_command,
)
from turret.cli.training import (
    DemoConfig,
    TrainCommand,
    TransferCommand,
    UntrainedConfig,
    demo_command,
    train_command,
    transfer_command,
    untrained_command,
)
from turret.errors import TurretError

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
