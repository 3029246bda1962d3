"""Benchmark: env steps/s of ``VecEnv`` with 1 and 2 stepping threads, per robot.

Random actions, no policy. Runs of each setting alternate, so a change in the machine's
load hits all alike; medians are printed. Run from the repository root::

    .venv/bin/python benchmarks/bench_vec_env.py --envs Hopper Humanoid Centipede-8 --repeats 3

This is a script, not a test (about a minute).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import numpy as np

from turret.algos.vec_env import VecEnv, make_env


def steps_per_second(env_id: str, num_envs: int, threads: int, steps: int) -> float:
    envs = VecEnv([functools.partial(make_env, env_id, "flat")] * num_envs, seed=0, threads=threads)
    envs.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, num_envs, envs.action_dim))
    start = time.perf_counter()
    for t in range(steps):
        envs.step(actions[t])
    elapsed = time.perf_counter() - start
    envs.close()
    return steps * num_envs / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=["Hopper", "Humanoid", "Centipede-8"])
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=200, help="batched steps per run")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{args.num_envs} envs, {args.steps} batched steps, median of {args.repeats}")
    print(f"{'env':<14}{'1 thread':>10}{'2 threads':>11}{'ratio':>7}   (env steps/s)")
    for env_id in args.envs:
        runs: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(args.repeats):
            for threads in (1, 2):
                runs[threads].append(steps_per_second(env_id, args.num_envs, threads, args.steps))
        one, two = statistics.median(runs[1]), statistics.median(runs[2])
        print(f"{env_id:<14}{one:>10.0f}{two:>11.0f}{two / one:>7.2f}")


if __name__ == "__main__":
    main()
