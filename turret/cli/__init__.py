"""The ``turret`` command: one subcommand per task, each a function of one options dataclass.

``turret train --env Hopper --method mlp --total-timesteps 1000000 --seed 1 --out
runs/hopper_s1`` trains; ``turret eval --run runs/hopper_s1 --episodes 10`` prints the
mean and std of the return. ``--help`` on any subcommand lists its options (the config
fields' docstrings, ``turret.cli.options``); ``turret train --method X --help`` lists
method X's. Every command writes to ``--out`` and reads a run from ``--run``.

To add a subcommand, write a frozen dataclass for its options and a function taking it,
and add ``"name": (ConfigClass, function)`` to ``COMMANDS`` (or, for options that depend
on the command line, ``(function of argv -> options class, function)``). A command module
imports its heavy dependencies inside its functions, so that ``turret --help`` is fast.
Library code logs through ``logging``; this package owns the terminal (progress bar,
tables) and turns ``TurretError`` into a one-line message and exit status 2.
"""

from __future__ import annotations

import difflib
import inspect
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from turret.cli.grids import ReportConfig, experiment_command, experiment_options, report_command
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
    demo_command,
    demo_options,
    train_command,
    train_options,
    transfer_command,
    transfer_options,
    untrained_command,
    untrained_options,
)
from turret.cli.visual import TsneConfig, VideoConfig, tsne_command, video_command
from turret.errors import TurretError

#: name -> (options dataclass, or a function of the arguments that returns one; function).
COMMANDS: dict[str, tuple[Any, Callable[[Any], None]]] = {
    "demo": (demo_options, demo_command),
    "train": (train_options, train_command),
    "transfer": (transfer_options, transfer_command),
    "eval": (EvalConfig, eval_command),
    "omega": (OmegaConfig, omega_command),
    "curves": (CurvesConfig, curves_command),
    "robots": (RobotsConfig, robots_command),
    "zoo": (ZooConfig, zoo_command),
    "untrained": (untrained_options, untrained_command),
    "experiment": (experiment_options, experiment_command),
    "report": (ReportConfig, report_command),
    "tsne": (TsneConfig, tsne_command),
    "video": (VideoConfig, video_command),
}

#: name -> {deprecated spelling: the option it stands for}; they go in the next release.
#: A spelling ending in "." renames a group (``--snowflake.propagation-steps``).
DEPRECATED: dict[str, dict[str, str]] = {
    "train": {"--run-dir": "--out", "--snowflake.": "--nervenet."},
    "transfer": {"--run-dir": "--out"},
    "untrained": {"--run-dir": "--out"},
    "demo": {"--out-dir": "--out"},
    "curves": {"--group": "--run"},
    "report": {"": "--run"},
}

#: name -> {deprecated option that keeps its meaning: the option to use instead}.
KEPT: dict[str, dict[str, str]] = {
    "transfer": {"--own-robot-kl": "--ppo.adaptive-kl", "--new-robot-std-scale": "--init-std-scale"}
}

DESCRIPTION = "TURRET: multi-source policy transfer with graph neural networks."


def _summary(fn: Callable) -> str:
    return (fn.__doc__ or "").strip().split("\n")[0]


def overview() -> str:
    """``turret --help``: the commands and one line on each."""
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {_summary(fn)}" for name, (_, fn) in COMMANDS.items()]
    return "\n".join(
        [
            "usage: turret [-h] [--version] COMMAND ...",
            "",
            DESCRIPTION,
            "",
            "commands:",
            *lines,
            "",
            "`turret COMMAND --help` lists a command's options.",
        ]
    )


def _version() -> str:
    import turret

    return f"turret {turret.__version__}"


def _parse(name: str, argv: list[str]) -> tuple[Any, Callable[[Any], None]]:
    """The parsed options of command ``name`` and the function to call with them."""
    import tyro

    from turret.cli.options import config, join_repeated, options, rewrite
    from turret.envs.robot_set import SEPARATOR

    made, fn = COMMANDS[name]
    argv, warnings = rewrite(argv, DEPRECATED.get(name, {}), KEPT.get(name))
    if name == "train":  # --env A --env B: one policy for several robots (the set A+B)
        argv = join_repeated(argv, "--env", SEPARATOR)
    for warning in warnings:
        print(f"turret {name}: {warning}", file=sys.stderr)
    fixed = isinstance(made, type)
    cls = options(made) if fixed else made(argv)
    description = inspect.cleandoc(fn.__doc__ or "")
    parsed = tyro.cli(cls, args=argv, prog=f"turret {name}", description=description)
    return (config(made, parsed) if fixed else parsed), fn


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``turret`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(overview())
        sys.exit(0 if argv else 2)
    if argv[0] == "--version":
        print(_version())
        return
    name = argv[0]
    if name not in COMMANDS:
        near = difflib.get_close_matches(name, COMMANDS, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        print(f"turret: error: unknown command {name!r}{hint} (`turret --help`)", file=sys.stderr)
        sys.exit(2)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        parsed, fn = _parse(name, argv[1:])
        fn(parsed)
    except TurretError as e:
        print(f"turret: error: {e}", file=sys.stderr)
        sys.exit(2)
