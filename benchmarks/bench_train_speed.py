"""Training steps/s of every structured-network preset and option, MLP ``ppo`` and SB3's PPO.

The one-run training-speed benchmark. For each robot (default Hopper, Centipede-8 and
Centipede-12) it measures, in one process and one after the other:

1. Training speed. Each variant trains from scratch for ``--updates`` PPO updates of 2048
   steps with the goal's settings: 4 envs, 10 epochs, minibatches of 64, one torch thread
   (docs/spec.md §5 otherwise). Variants: SB3's MLP PPO on the flat observation (the reference),
   the project's MLP ``ppo``, the structured network's presets ``paper`` and ``lean``
   (the default), each option of ``lean`` alone on top of ``paper``, ``lean`` with fewer
   GAT layers, ``lean`` with the PPO-side trade-offs (5 epochs; minibatch 256), and the
   baselines NerveNet, Snowflake, SWAT and CAT (taught by two untrained MLP teachers);
   ``--transfer`` adds ``turret-transfer`` from the zoo's Centipede-4 and -6. The
   table gives env steps/s over the whole run (env construction included, as for SB3),
   rollout and PPO-epoch seconds per update, and the ratio to SB3.
2. The networks themselves (skip with ``--no-network``): for ``paper`` and ``lean`` the
   actor+critic forward+backward time of one PPO minibatch, its FLOPs per sample
   (``torch.utils.flop_counter``, matmuls only), the achieved GFLOP/s next to this CPU's
   single-thread matmul rate, and the share of ``F_in`` / ``P`` / ``F_read`` / ``F_out``
   in one net's forward+backward: where the time goes.

    python benchmarks/bench_train_speed.py [--updates 2] [--envs Hopper Centipede-8]

The machine is shared: compare numbers from one run only, and say what else was running.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from bench_ppo_vs_sb3 import run_sb3  # same folder
from bench_structured_net import bench_robot, matmul_gflops, report

import turret
from turret.algos.ppo import train
from turret.nn.structured import StructuredConfig
from turret.persist.config import PPOConfig, RunConfig
from turret.persist.provenance import library_versions
from turret.transfer.config import TransferConfig

NUM_ENVS = 4
"""The speed benchmark's setting: 2048 steps per update over 4 envs."""

#: ``name: (method, model config, PPO config)``; None model = the method's default.
VARIANTS: dict[str, tuple[str, Any, PPOConfig]] = {
    "ppo (MLP)": ("ppo", None, PPOConfig()),
    "turret paper": ("turret", StructuredConfig(preset="paper"), PPOConfig()),
    "turret paper + shared_representation": (
        "turret",
        StructuredConfig(preset="paper", shared_representation=True),
        PPOConfig(),
    ),
    "turret paper + readout_encoder_layers=1": (
        "turret",
        StructuredConfig(preset="paper", readout_encoder_layers=1),
        PPOConfig(),
    ),
    "turret paper + readout_encoder_layers=0": (
        "turret",
        StructuredConfig(preset="paper", readout_encoder_layers=0),
        PPOConfig(),
    ),
    "turret lean (default)": ("turret", StructuredConfig(), PPOConfig()),
    # lean's decoder is per_joint_local since 2026-12-17; the speed benchmark measured this one
    "turret lean, global head": ("turret", StructuredConfig(action_decoder="global"), PPOConfig()),
    "turret lean + num_layers=2": ("turret", StructuredConfig(num_layers=2), PPOConfig()),
    "turret lean, PPO 5 epochs": ("turret", StructuredConfig(), PPOConfig(update_epochs=5)),
    "turret lean, PPO minibatch 256": (
        "turret",
        StructuredConfig(),
        PPOConfig(num_minibatches=8),
    ),
    # the graph baselines at their defaults (Snowflake with its paper's minibatch 256 too)
    "nervenet": ("nervenet", None, PPOConfig()),
    "snowflake": ("snowflake", None, PPOConfig()),
    "snowflake, PPO clip 0.1, minibatch 256": (
        "snowflake",
        None,
        PPOConfig(clip_coef=0.1, num_minibatches=8),
    ),
    "swat": ("swat", None, PPOConfig()),
    # CAT's cost does not depend on its teachers' weights: untrained MLP teachers
    "cat (2 MLP teachers)": ("cat", lambda tmp: _cat_model(tmp), PPOConfig()),
}


def _cat_model(tmp: Path):
    """CAT taught by untrained MLP ``ppo`` policies of Centipede-4 and -6 saved in ``tmp``."""
    from turret.algos.mlp_policy import MLPConfig, make_mlp_policy
    from turret.algos.policy import EnvInfo
    from turret.persist.checkpoint import policy_meta, save_policy
    from turret.transfer.cat import CATConfig

    sources = []
    for env_id in TRANSFER_SOURCES:
        env = turret.make(env_id, obs_mode="flat")
        info = EnvInfo(env_id, env.observation_space.shape, env.action_space.shape[0], None)
        env.close()
        (tmp / env_id).mkdir(parents=True)
        policy = make_mlp_policy(info, MLPConfig())
        save_policy(tmp / env_id / "model", policy, policy_meta("ppo", MLPConfig(), info, "flat"))
        sources.append(str(tmp / env_id))
    return CATConfig(sources=tuple(sources))


#: The shipped sources ``--transfer`` uses, as in ``turret demo``.
TRANSFER_SOURCES = ("Centipede-4", "Centipede-6")
#: ``--transfer`` adds these: the transfer from the zoo's sources, with each target preset
#: (while ``p < 1`` the frozen ``paper`` sources run too) and the sources' global head.
TRANSFER_VARIANTS = {
    f"turret-transfer ({preset} target)": (
        "turret-transfer",
        TransferConfig(
            sources=TRANSFER_SOURCES,
            preset="paper",
            target=StructuredConfig(preset=preset, action_decoder="global"),
        ),
        PPOConfig(),
    )
    for preset in ("lean", "paper")
}


def measure(env: str, method: str, model, ppo: PPOConfig, updates: int):
    """``(steps/s, rollout seconds per update, optimise seconds per update)``."""
    with tempfile.TemporaryDirectory() as tmp:
        if callable(model):  # built on the spot (CAT's teachers)
            model = model(Path(tmp) / "sources")
        cfg = RunConfig(
            env=env, method=method, total_timesteps=ppo.steps_per_update * updates, seed=0,
            num_envs=NUM_ENVS, run_dir=Path(tmp) / "run", checkpoint_every=10_000,
            torch_threads=1, ppo=ppo,
        )  # fmt: skip
        t0 = time.perf_counter()
        rows = train(cfg, model).metrics
        wall = time.perf_counter() - t0
    rollout = sum(r["time/rollout_s"] for r in rows) / len(rows)
    optimise = sum(r["time/optimize_s"] for r in rows) / len(rows)
    return ppo.steps_per_update * updates / wall, rollout, optimise


def training_table(envs: list[str], variants: list[str], updates: int) -> list[dict]:
    print(f"\n## Training speed ({updates} updates x 2048 steps, {NUM_ENVS} envs, 1 thread)\n")
    print("| env | variant | steps/s | rollout s/update | PPO epochs s/update | / SB3 |")
    print("|---|---|---:|---:|---:|---:|")
    results = []
    for env in envs:
        sb3 = run_sb3(2048 * updates, NUM_ENVS, seed=0, threads=1, env=env)
        print(f"| {env} | SB3 PPO (MLP) | {sb3:,.0f} | | | 1.000 |", flush=True)
        results.append({"env": env, "variant": "SB3 PPO (MLP)", "steps_per_s": sb3})
        for name in variants:
            method, model, ppo = {**VARIANTS, **TRANSFER_VARIANTS}[name]
            sps, roll, opt = measure(env, method, model, ppo, updates)
            print(
                f"| {env} | {name} | {sps:,.0f} | {roll:.2f} | {opt:.2f} | {sps / sb3:.3f} |",
                flush=True,
            )
            results.append(
                {"env": env, "variant": name, "steps_per_s": sps, "rollout_s": roll,
                 "optimize_s": opt, "ratio_to_sb3": sps / sb3}
            )  # fmt: skip
    return results


def network_report(envs: list[str], batch: int) -> dict:
    torch.set_num_threads(1)
    rates = matmul_gflops(rounds=5)
    print(
        "\n## The networks\n\nsingle-thread matmul rate: "
        + ", ".join(f"{k}: {v:.0f} GFLOP/s" for k, v in rates.items())
    )
    args = argparse.Namespace(batch=batch, rollout_batch=[NUM_ENVS], rounds=5, iters=10)
    args.profile = False
    out = {"matmul_gflops": rates, "robots": []}
    for env in envs:
        nodes = turret.make(env, obs_mode="graph").unwrapped.morphology.num_nodes
        for preset in ("paper", "lean"):
            torch.manual_seed(0)
            r = bench_robot(env, nodes, args, StructuredConfig(preset=preset))
            print(f"\n### preset {preset}" + report(r, rates), flush=True)
            out["robots"].append({"preset": preset, **r})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=2, help="PPO updates per training run")
    p.add_argument("--envs", nargs="+", default=["Hopper", "Centipede-8", "Centipede-12"])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--transfer", action="store_true", help="also time turret-transfer")
    p.add_argument("--no-network", action="store_true", help="skip the network measurements")
    p.add_argument("--json", type=Path, default=None, help="also write every number here")
    args = p.parse_args()
    logging.disable(logging.INFO)
    versions = library_versions()
    print(f"{platform.processor() or platform.machine()}; " + ", ".join(
        f"{k} {v}" for k, v in versions.items()
    ))  # fmt: skip
    results = {
        "libraries": versions,
        "training": training_table(
            args.envs, [*args.variants, *(TRANSFER_VARIANTS if args.transfer else ())], args.updates
        ),
    }
    if not args.no_network:
        results["networks"] = network_report(args.envs, batch=64)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
