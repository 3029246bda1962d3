"""``turret demo``: TURRET transfer against learning from scratch, at one small budget.

Trains the target robot twice with the same seed, budget and network (the default one
with the source's per-joint action decoder): with transfer (method ``turret-transfer``,
its default preset ``finetune``: the target starts as the zoo's ``Centipede-6-pjl2m-tkl``,
the best zero-shot and fine-tuning source the transfer study measured,
docs/transfer_study.md) and from scratch (method ``turret``) at the transfer's initial std
(``--init-parts std``), so that the runs differ in the source's weights only. Both are
evaluated every ``eval_every`` updates over whole episodes; the plot and the summary are
those evaluations, from the jumpstart (the initial policy on whole episodes,
``jumpstart.json``) at step 0: area under the curve and final return. Rerunning resumes
(or skips) the runs already in ``out_dir``; if a source has been retrained since the
transfer run started, the run keeps the source weights it saved and
``DemoResult.changed_sources`` names the source (the CLI says how to rerun).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import tyro

from turret.analysis.metrics import EVAL_KEY, RETURN_KEY, summarize
from turret.analysis.plots import plot_learning_curves
from turret.errors import ConfigError
from turret.nn.structured import StructuredConfig
from turret.persist.config import RunConfig
from turret.transfer.config import DEFAULT_TRANSFER_PRESET, TransferConfig, TransferPreset
from turret.transfer.start import start_source

#: The demo's source when ``--source`` is not given: the local-head per-joint zoo entry at
#: 2M steps, the reference ranges' budget (docs/spec.md §1). The default preset starts
#: the target as the nearest source alone, so a second one would only be loaded.
DEFAULT_SOURCES = ("Centipede-6-pjl2m-tkl",)


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """``turret demo``: transfer vs scratch on a small budget (defaults finish in minutes)."""

    target: str = "Centipede-8"
    """Target robot."""
    # Empty by default, not DEFAULT_SOURCES: an append action adds to its default, and a
    # user's --source must replace the shipped pair.
    source: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Source policies (zoo names or run directories with one per-joint decoder, which both
    runs use); repeat the flag for several. None given: Centipede-6-pjl2m-tkl."""
    preset: TransferPreset = DEFAULT_TRANSFER_PRESET
    """Transfer preset of the transfer run (see `turret transfer --help`)."""
    jumpstart_episodes: int = 8
    """Episodes of each run's initial policy measured before training (its jumpstart), and of
    each evaluation."""
    eval_every: int = 2
    """Evaluate each run every this many updates over whole episodes: the curves and the
    summary are those evaluations (the training return sees few finished episodes)."""
    total_timesteps: int = 20_480
    """Environment steps of each of the two runs."""
    seed: int = 1
    """Seed of both runs (same target initialisation and env seeds)."""
    num_envs: int = 16
    """Parallel environments per run."""
    out_dir: Path = Path("runs/demo")
    """Where the two run directories, the plot and the summary go."""


def demo_sources(cfg: DemoConfig) -> tuple[str, ...]:
    """The demo's sources: ``cfg.source``, or ``DEFAULT_SOURCES`` when none is given."""
    return cfg.source or DEFAULT_SOURCES


def sources_decoder(sources: tuple[str, ...]) -> str:
    """The per-joint action decoder that all ``sources`` share, which both demo runs use
    (the scratch run must have the transfer target's network to be its control).

    Raises:
        ConfigError: a source is not a structured policy, has the global decoder (its
            output layer cannot act on another robot), or the sources' decoders differ.
    """
    from turret.algos.loading import source_meta
    from turret.experiments.zoo import network_decoder

    decoders = {source: network_decoder(source_meta(source)) for source in sources}
    kinds = set(decoders.values())
    if len(kinds) != 1 or kinds & {None, "global"}:
        raise ConfigError(
            f"the demo's sources need one per-joint action decoder, got {decoders} (None: "
            "not a `--method turret` policy); pass zoo sources such as Centipede-6-pj and "
            "Centipede-4-pj (per_joint) or Centipede-6-pjl and Centipede-4-pjl "
            "(per_joint_local), or policies trained with --model.action-decoder per_joint"
        )
    return kinds.pop()


def demo_runs(cfg: DemoConfig) -> dict[str, tuple[RunConfig, Any]]:
    """``{label: (run config, model config)}`` of the demo's two runs."""
    sources = demo_sources(cfg)
    net = StructuredConfig(action_decoder=sources_decoder(sources))
    common = {
        "env": cfg.target,
        "total_timesteps": cfg.total_timesteps,
        "seed": cfg.seed,
        "num_envs": cfg.num_envs,
        "jumpstart_episodes": cfg.jumpstart_episodes,
        "eval_every": cfg.eval_every,
        "eval_episodes": max(cfg.jumpstart_episodes, 1),
    }
    transfer = TransferConfig(sources=sources, preset=cfg.preset, target=net)
    transfer_run = RunConfig(method="turret-transfer", **common)
    runs = {
        f"TURRET transfer ({cfg.preset})": (transfer_run, transfer),
        "TURRET from scratch": (
            RunConfig(method="turret", **scratch_start(transfer, transfer_run), **common),
            net,
        ),
    }
    for label, (run_cfg, model) in runs.items():
        run_dir = cfg.out_dir / run_cfg.method
        resume = (run_dir / "config.json").is_file()
        runs[label] = (dataclasses.replace(run_cfg, run_dir=run_dir, resume=resume), model)
    return runs


def scratch_start(transfer: TransferConfig, run: RunConfig) -> dict[str, Any]:
    """The from-scratch run's start: a fresh network at the initial std of the transfer's
    target (``--init-parts std`` from the source it starts as, at the scale the preset
    gives that start), so that the two runs differ in the source's weights only."""
    start = start_source(
        transfer.sources, transfer.init_target, run, transfer.start_rule, transfer.rank_episodes
    )
    if start is None:
        return {}  # a fresh target: both start at the network's own std
    scale = transfer.effective_run(run).init_std_scale
    return {"init_from": start, "init_parts": "std", "init_std_scale": scale}


def check_resumable(runs: dict[str, tuple[RunConfig, Any]], out_dir: Path) -> None:
    """Before any training: each of ``runs`` that ``out_dir`` already holds must be the run
    the demo would train now (a demo run by an earlier version, whose defaults differ, is not).

    Raises:
        ConfigError: names the run, the keys that differ, and the fix.
    """
    from turret.algos.run_setup import check_same_run

    for run_cfg, model_cfg in runs.values():
        if run_cfg.resume:
            check_same_run(
                run_cfg, model_cfg,
                f"{run_cfg.run_dir} holds a demo run with another config (another version's "
                "defaults, or other options)",
                f"Delete {out_dir} to run the demo afresh, or pass a new --out.",
            )  # fmt: skip


class DemoResult(NamedTuple):
    """What ``run_demo`` returns."""

    summary: dict[str, dict[str, float]]
    """``{label: summarize(...)}``: jumpstart, AUC and final return of each run."""
    png: Path
    """The learning-curve plot."""
    changed_sources: list[str]
    """Sources that differ from the copies saved in an existing transfer run (see module
    docstring); empty for a fresh ``out_dir``."""


def run_demo(
    cfg: DemoConfig, callback: Callable[[str, dict[str, Any]], None] | None = None
) -> DemoResult:
    """Trains both runs, plots them, and summarises them.

    Raises:
        TrainingStopped: Ctrl-C / SIGTERM stopped a run (checkpointed; rerun to continue).
    """
    from turret.algos.ppo import train
    from turret.algos.stop import TrainingStopped

    runs = demo_runs(cfg)
    check_resumable(runs, cfg.out_dir)
    changed: list[str] = []
    for label, (run_cfg, model_cfg) in runs.items():
        result = train(
            run_cfg,
            model_cfg,
            None if callback is None else lambda row, lb=label: callback(lb, row),
        )
        if result.stopped_by:
            raise TrainingStopped(result.stopped_by)
        changed += getattr(result.policy, "changed_sources", [])
    groups = {label: [run_cfg.run_dir] for label, (run_cfg, _) in runs.items()}
    start = runs["TURRET from scratch"][0].init_from  # scratch_start: the transfer's start
    origin = f"starting as {start}" if start else f"mixing {' + '.join(demo_sources(cfg))}"
    key = EVAL_KEY if cfg.eval_every else RETURN_KEY
    png = plot_learning_curves(
        groups,
        cfg.out_dir / "demo_curve.png",
        title=f"{cfg.target}: TURRET transfer {origin} vs from scratch at its std (seed {cfg.seed})",
        key=key,
    )
    summary = {
        label: summarize(dirs, cfg.total_timesteps, key=key) for label, dirs in groups.items()
    }
    return DemoResult(summary, png, changed)
