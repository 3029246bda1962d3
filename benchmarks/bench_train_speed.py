"""Training steps/s of ``turret`` next to MLP ``ppo``, and where the network's time goes.

One run measures, for each robot (default Hopper and Centipede-8):

1. Training speed. Each (method, env) trains for ``--updates`` PPO updates of 2048 steps
   from scratch (16 envs, one torch thread, SPEC §5 settings) in a temporary run
   directory. The table gives env steps/s over the whole run, the rollout and PPO-epoch
   seconds per update, and the ``turret / ppo`` ratio. ``--transfer`` adds
   ``turret-transfer`` from the zoo's Centipede-4 and Centipede-6 (while ``p < 1`` the
   frozen sources run too).
2. The structured network itself, from ``bench_structured_net.py``: forward+backward time
   per sample at the PPO minibatch (64), its FLOP count and the achieved GFLOP/s, next
   to this CPU's measured single-thread matmul rate (skip with ``--no-network``).

    python benchmarks/bench_train_speed.py [--updates 3] [--envs Hopper Centipede-8]

The machine is shared: pause other jobs, and compare numbers from one run only.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import torch
from bench_structured_net import bench_robot, matmul_gflops, report  # same folder

import turret
from turret.algos.ppo import train
from turret.experiments.config import RunConfig
from turret.nn.structured import StructuredConfig
from turret.transfer.config import TransferConfig

#: The shipped sources ``--transfer`` uses, as in ``turret demo``.
TRANSFER_SOURCES = ("Centipede-4", "Centipede-6")


def measure(env: str, method: str, updates: int) -> tuple[float, float, float]:
    """``(steps/s, rollout seconds per update, optimise seconds per update)``."""
    model_cfg = TransferConfig(sources=TRANSFER_SOURCES) if method == "turret-transfer" else None
    with tempfile.TemporaryDirectory() as tmp:
        cfg = RunConfig(
            env=env, method=method, total_timesteps=2048 * updates, seed=0, num_envs=16,
            run_dir=Path(tmp) / "run", checkpoint_every=10_000,
        )  # fmt: skip
        t0 = time.perf_counter()
        rows = train(cfg, model_cfg).metrics
        wall = time.perf_counter() - t0
    rollout = sum(r["time/rollout_s"] for r in rows) / len(rows)
    optimise = sum(r["time/optimize_s"] for r in rows) / len(rows)
    return 2048 * updates / wall, rollout, optimise


def training_table(envs: list[str], methods: list[str], updates: int) -> None:
    print("| env | method | steps/s | rollout s/update | PPO epochs s/update | / ppo |")
    print("|---|---|---:|---:|---:|---:|")
    for env in envs:
        base = None
        for method in methods:
            sps, roll, opt = measure(env, method, updates)
            base = sps if method == "ppo" else base
            ratio = "" if method == "ppo" else f"{sps / base:.3f}"
            print(
                f"| {env} | {method} | {sps:,.0f} | {roll:.2f} | {opt:.2f} | {ratio} |", flush=True
            )


def network_report(envs: list[str], batch: int) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rates = matmul_gflops(rounds=5)
    print(
        "\nsingle-thread matmul rate: "
        + ", ".join(f"{k}: {v:.0f} GFLOP/s" for k, v in rates.items())
    )
    args = argparse.Namespace(batch=batch, rollout_batch=[16], rounds=5, iters=10, profile=False)
    for env in envs:
        nodes = turret.make(env, obs_mode="graph").unwrapped.morphology.num_nodes
        print(report(bench_robot(env, nodes, args, StructuredConfig()), rates), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=3, help="PPO updates per training run")
    p.add_argument("--envs", nargs="+", default=["Hopper", "Centipede-8"])
    p.add_argument("--transfer", action="store_true", help="also time turret-transfer")
    p.add_argument("--no-network", action="store_true", help="skip the network measurements")
    args = p.parse_args()
    logging.disable(logging.INFO)
    methods = ["ppo", "turret"] + (["turret-transfer"] if args.transfer else [])
    training_table(args.envs, methods, args.updates)
    if not args.no_network:
        network_report(args.envs, batch=64)


if __name__ == "__main__":
    main()
