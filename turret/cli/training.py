"""``turret train``, ``transfer``, ``untrained`` and ``demo``: the commands that train.

Their options are the config dataclasses' fields (``turret.cli.options``): ``train`` has
``RunConfig``'s and those of the network of ``--method`` alone (``--mlp.*``, ``--model.*``,
``--nervenet.*`` or ``--swat.*``); ``transfer`` has ``RunConfig``'s, ``TransferConfig``'s
and CAT's ``--cat.*``. Both call ``turret.api``, the Python API. The configs import torch,
so the options classes are made when a command runs, not when this module loads.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import tyro

from turret.cli.options import REQUIRED, Flag, command, config, options, values
from turret.errors import ConfigError
from turret.persist.config import RunConfig

if TYPE_CHECKING:
    from turret.api import Run
    from turret.nn.config import StructuredConfig

#: The group of network options of each method (``--model.*``: TURRET's structured network).
NETWORK_GROUPS = {
    "ppo": "mlp", "turret": "model", "nervenet": "nervenet", "snowflake": "nervenet",
    "swat": "swat",
}  # fmt: skip

#: Flags of the network groups (``--propagation`` is ``--model.propagation``'s short form).
_GROUP_FLAGS = {
    "--mlp.": "mlp", "--model.": "model", "--propagation": "model", "--nervenet.": "nervenet",
    "--swat.": "swat",
}  # fmt: skip

#: ``RunConfig`` fields on ``turret train``'s command line.
TRAIN_FLAGS = {
    "method": Flag(
        default="mlp",
        help="mlp (the MLP baseline; alias ppo), turret, nervenet, snowflake or swat; every "
        "method trains with PPO. `turret train --method METHOD --help` lists its network's "
        "options.",
    ),
    "run_dir": Flag(name="out"),
}


def _method_of(argv: list[str]) -> str:
    """The ``--method`` of a command line: its last one, as for every option (``RunConfig``'s
    default where it has none)."""
    method = RunConfig.method
    for i, arg in enumerate(argv):
        if arg == "--method" and i + 1 < len(argv):
            method = argv[i + 1]
        elif arg.startswith("--method="):
            method = arg.partition("=")[2]
    return method


def train_options(argv: list[str]) -> type:
    """The options of ``turret train`` for the ``--method`` that ``argv`` names.

    Raises:
        ConfigError: an unknown method, a transfer method, or another method's options.
    """
    from turret.algos.policy import get_method

    given = _method_of(argv)
    spec = get_method(given)
    if spec.name in ("turret-transfer", "cat"):
        raise ConfigError(
            f"method {given!r} transfers from trained sources: run `turret transfer --method "
            f"{given} --env TARGET --source SOURCE ...` (`turret transfer --help`)"
        )
    group = NETWORK_GROUPS.get(spec.name, spec.name)
    used = {g for flag, g in _GROUP_FLAGS.items() for a in argv if a.startswith(flag)}
    if used - {group}:
        flags = ", ".join(f"--{g}.*" for g in sorted(used - {group}))
        raise ConfigError(
            f"{flags} configure another method's network; method {given!r} does not use them"
        )
    return _train_command(spec.name, group)


@functools.cache
def _train_command(method: str, group: str) -> type:
    from turret.algos.policy import get_method

    spec = get_method(method)
    network = options(spec.config_cls)
    described = Annotated[network, tyro.conf.arg(help=spec.description)]
    field = (group, described, dataclasses.field(default_factory=network))
    return command("TrainCommand", (RunConfig, TRAIN_FLAGS), extra=(field,))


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


def _train(start: Callable[[_Progress], Run], total_timesteps: int, steps_per_update: int):
    """Runs ``start(progress bar)`` (``turret.api.train`` or ``transfer``) and reports."""
    from turret.algos.stop import exit_status

    progress = _Progress(math.ceil(total_timesteps / steps_per_update) * steps_per_update)
    try:
        result = start(progress)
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
    print(f"run directory: {result.path}")
    if result.stopped_by:
        print(f"stopped by {result.stopped_by} with a checkpoint; continue with --resume")
        # Non-zero so that a script running several trainings in a row stops too.
        sys.exit(exit_status(result.stopped_by))


def train_command(cmd: Any) -> None:
    """Train a policy with PPO; writes config, metrics, TensorBoard events and checkpoints.

    The network options are those of --method; `turret train --method METHOD --help`
    lists them.
    """
    from turret import api
    from turret.algos.policy import get_method

    spec = get_method(cmd.method)
    network = config(spec.config_cls, getattr(cmd, NETWORK_GROUPS.get(spec.name, spec.name)))
    run = values(RunConfig, cmd, TRAIN_FLAGS)
    _train(
        lambda progress: api.train(network=network, callback=progress, **run),
        cmd.total_timesteps,
        cmd.ppo.steps_per_update,
    )


# --------------------------------------------------------------------------- transfer

#: ``RunConfig`` fields on ``turret transfer``'s command line.
TRANSFER_RUN_FLAGS = {
    "env": Flag(default=REQUIRED, help="Target robot (any robot, see `turret robots`)."),
    "method": Flag(
        type=Literal["turret-transfer", "cat"],
        default="turret-transfer",
        help="turret-transfer: TURRET's transfer from `turret` sources (the options below). "
        "cat: the CAT baseline, an MLP student taught by `mlp` sources (the --cat.* options; "
        "docs/baselines.md).",
    ),
    "run_dir": Flag(name="out"),
    "init_std_scale": Flag(
        type=float | None,
        default=None,
        help="Multiply the action std of a start from a trained policy (init_target, "
        "--init-from) by this, on any robot. Default: the preset's (finetune: x0.6 where the "
        "start is another robot's policy, whose std makes the new robot fall; x1 on its own).",
    ),
    "ppo.adaptive_kl": Flag(
        help="KL target of the adaptive learning rate (see `turret train --help`), on any "
        "robot; 0: PPO's annealed rate. Default: the preset's (finetune: 0.01 where the "
        "target starts as a policy of its own robot, which PPO's rate wrecks; else off)."
    ),
}

#: ``TransferConfig`` fields on ``turret transfer``'s command line.
TRANSFER_FLAGS = {
    "sources": Flag(
        name="source",
        append=True,
        help="A source policy: a zoo name (`turret zoo`) or the run directory of a `turret` "
        "policy (with --method cat: of an `mlp` one). Repeat the flag for several.",
    ),
    "target": Flag(name="model"),
    "own_robot_kl": Flag(
        help="Deprecated, use --ppo.adaptive-kl: the KL target only where the start is a "
        "policy of the target's own robot."
    ),
    "new_robot_std_scale": Flag(
        help="Deprecated, use --init-std-scale: the std scale only where the start is a "
        "policy of another robot."
    ),
}


def transfer_options(argv: list[str] | None = None) -> type:
    """The options of ``turret transfer``: ``RunConfig``'s, ``TransferConfig``'s, CAT's."""
    return _transfer_command()


@functools.cache
def _transfer_command() -> type:
    from turret.transfer.cat import CATConfig
    from turret.transfer.config import TransferConfig

    cat = options(CATConfig)
    return command(
        "TransferCommand",
        (RunConfig, TRANSFER_RUN_FLAGS),
        (TransferConfig, TRANSFER_FLAGS),
        extra=(("cat", cat, dataclasses.field(default_factory=cat)),),
    )


def turret_only() -> tuple[str, ...]:
    """Options of ``turret transfer`` that configure TURRET's transfer (refused with cat)."""
    from turret.transfer.config import TransferConfig

    names = [
        TRANSFER_FLAGS.get(f.name, Flag()).name or f.name
        for f in dataclasses.fields(TransferConfig)
    ]
    return (*[n for n in names if n != "source"], "init_from", "init_std_scale")


def __getattr__(name: str) -> Any:  # made on first use: the configs import torch
    if name == "TransferCommand":
        return _transfer_command()
    if name == "_TURRET_ONLY":
        return turret_only()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _check_method_options(cmd: Any) -> None:
    """Options of the method not chosen are an error, not silently ignored."""
    default = _transfer_command()(env=cmd.env)
    if cmd.method == "cat":
        given = [f for f in turret_only() if getattr(cmd, f) != getattr(default, f)]
        if given:
            flags = ", ".join(
                "--" + f.replace("_", "-") + (".*" if f == "model" else "") for f in given
            )
            raise ConfigError(
                f"{flags} configure TURRET's transfer; --method cat does not use them (its "
                "options are --cat.*)"
            )
    elif cmd.cat != default.cat:
        raise ConfigError("--cat.* options need --method cat")


def _transfer_arguments(cmd: Any) -> dict[str, Any]:
    """``turret.api.transfer``'s arguments of the command."""
    run = values(RunConfig, cmd, TRANSFER_RUN_FLAGS)
    common = {**run, "sources": tuple(cmd.source)}
    if cmd.method == "cat":
        from turret.transfer.cat import CATConfig

        cat = values(CATConfig, cmd.cat)
        del cat["sources"]
        return {**common, **cat}
    from turret.transfer.config import TransferConfig

    mine = values(TransferConfig, cmd, TRANSFER_FLAGS)
    del mine["sources"]
    network = mine.pop("target")
    return {**common, **mine, "network": network}


def _target_network_from_sources(cmd: Any) -> Any:
    """The command with the target network ``turret.api.target_network`` picks (and says)."""
    from turret import api
    from turret.nn.config import StructuredConfig

    network, note = api.target_network(tuple(cmd.source), config(StructuredConfig, cmd.model))
    if note:
        print(note)
    return dataclasses.replace(cmd, model=network)


def transfer_config(cmd: Any) -> Any:
    """The ``TransferConfig`` of the command (no checkpoint read)."""
    from turret import api

    return api.transfer_configs(**_transfer_arguments(cmd))[1]


def _transfer_run(cmd: Any) -> RunConfig:
    """The ``RunConfig`` of the command."""
    from turret import api

    arguments = _transfer_arguments(cmd)
    arguments.pop("sources"), arguments.pop("network", None)
    return api.transfer_run_config(**arguments)


def transfer_command(cmd: Any) -> None:
    """Train a target robot from frozen source policies (TURRET's transfer, or CAT's)."""
    from turret import api

    _check_method_options(cmd)
    if cmd.method != "cat":
        cmd = _target_network_from_sources(cmd)
    arguments = _transfer_arguments(cmd)
    _train(
        lambda progress: api.transfer(callback=progress, **arguments),
        cmd.total_timesteps,
        cmd.ppo.steps_per_update,
    )


# --------------------------------------------------------------------------- untrained, demo


@dataclasses.dataclass(frozen=True)
class UntrainedConfig:
    """``turret untrained --env ENV --out DIR``: a noise-source control."""

    env: str
    """Robot the untrained network is built for."""
    out: Path
    """Where model.safetensors / model.json go (usable as --source and --init-from)."""
    seed: int = 0
    """Seed of the random weights."""
    normaliser_from: str | None = None
    """Copy this trained policy's observation normaliser (run directory or zoo name), so
    only the weights differ from it."""
    log_std_from: str | None = None
    """Copy this trained policy's log-std too (same robot): the noise control of a
    fine-tune (--init-from, init_target), which starts with the source's std."""
    env_kwargs: str = ""
    """Env constructor arguments as a JSON object, as the policy it stands in for was trained with (e.g. '{"features": "descriptors"}')."""
    model: StructuredConfig = dataclasses.field(default_factory=lambda: _structured()())
    """The network (match the sources it stands in for, e.g. --model.preset paper for the
    zoo's)."""


def _structured() -> type:
    from turret.nn.config import StructuredConfig

    return StructuredConfig


def untrained_options(argv: list[str] | None = None) -> type:
    """The options of ``turret untrained``."""
    return options(UntrainedConfig, types={"StructuredConfig": _structured()})


def untrained_command(cfg: Any) -> None:
    """Save an untrained structured policy: the noise-source control of a transfer."""
    from turret.experiments.controls import save_untrained
    from turret.persist.config import parse_env_kwargs

    model = config(_structured(), cfg.model)
    path = save_untrained(
        cfg.env, cfg.out, model, cfg.seed, cfg.normaliser_from, cfg.log_std_from,
        parse_env_kwargs(cfg.env_kwargs),
    )  # fmt: skip
    print(f"untrained {model.preset} policy for {cfg.env}: {path}")


#: ``DemoConfig`` fields on ``turret demo``'s command line.
DEMO_FLAGS = {"out_dir": Flag(name="out")}


def demo_options(argv: list[str] | None = None) -> type:
    """The options of ``turret demo`` (``turret.experiments.demo.DemoConfig``)."""
    from turret.experiments.demo import DemoConfig

    return options(DemoConfig, DEMO_FLAGS)


def demo_command(parsed: Any) -> None:
    """The main job: TURRET transfer vs from scratch on Centipede-8, with plot and summary."""
    from turret.algos.stop import TrainingStopped
    from turret.experiments.demo import DemoConfig, run_demo
    from turret.persist.provenance import code_version

    cfg = config(DemoConfig, parsed, DEMO_FLAGS)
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
            f"current sources, remove {cfg.out_dir} or pass --out NEW_DIR."
        )
