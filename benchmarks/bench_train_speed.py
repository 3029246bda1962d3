"""Training steps/s of ``turret`` next to MLP ``ppo``, same envs and PPO settings, one run.

Each (method, env) trains for ``--updates`` PPO updates of 2048 steps from scratch (16
envs, one torch thread) in a temporary run directory; the table reports env steps/s over
the whole run and the share of time spent in the rollout vs the PPO epochs.

    python benchmarks/bench_train_speed.py [--updates 3] [--envs Hopper Centipede-8]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

from turret.algos.ppo import train
from turret.experiments.config import RunConfig


def measure(env: str, method: str, updates: int) -> tuple[float, float, float]:
    """``(steps/s, rollout seconds per update, optimise seconds per update)``."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = RunConfig(
            env=env, method=method, total_timesteps=2048 * updates, seed=0, num_envs=16,
            run_dir=Path(tmp) / "run", checkpoint_every=10_000,
        )  # fmt: skip
        t0 = time.perf_counter()
        rows = train(cfg).metrics
        wall = time.perf_counter() - t0
    rollout = sum(r["time/rollout_s"] for r in rows) / len(rows)
    optimise = sum(r["time/optimize_s"] for r in rows) / len(rows)
    return 2048 * updates / wall, rollout, optimise


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=3)
    p.add_argument("--envs", nargs="+", default=["Hopper", "Centipede-8"])
    args = p.parse_args()
    logging.disable(logging.INFO)
    print("| env | method | steps/s | rollout s/update | PPO epochs s/update | turret / ppo |")
    print("|---|---|---:|---:|---:|---:|")
    for env in args.envs:
        base = None
        for method in ("ppo", "turret"):
            sps, roll, opt = measure(env, method, args.updates)
            base = sps if method == "ppo" else base
            ratio = "" if method == "ppo" else f"{sps / base:.3f}"
            print(
                f"| {env} | {method} | {sps:,.0f} | {roll:.2f} | {opt:.2f} | {ratio} |", flush=True
            )


if __name__ == "__main__":
    main()
