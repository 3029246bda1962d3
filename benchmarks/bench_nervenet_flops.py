"""Arithmetic of one NerveNet PPO minibatch: counted FLOPs and the measured time.

Every node and every edge runs its GRU or message MLP at each of the ``T`` propagation
steps, so NerveNet's cost grows with the robot's size and is mostly matrix products; this
prints, per robot, the FLOPs of one PPO minibatch as training runs it
(``turret.algos.ppo.minibatch_gradients``: forward, loss and backward;
``torch.utils.flop_counter``), the best time over ``--repeats`` blocks of 20,
and their ratio (GFLOP/s on one thread), next to what the same thread does on one large
matrix product (the ceiling).

    python benchmarks/bench_nervenet_flops.py [--robots Hopper Centipede-6 ...] [--batch 64]
"""

from __future__ import annotations

import argparse
import functools
import time
import warnings

import torch
from torch.utils.flop_counter import FlopCounterMode

import turret
from turret.algos.policy import EnvInfo
from turret.algos.ppo import minibatch_gradients
from turret.nn.nervenet import NerveNetConfig, NerveNetPolicy
from turret.persist.config import PPOConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", nargs="+", default=["Hopper", "Centipede-6", "Centipede-8"])
    parser.add_argument(
        "--batch", type=int, default=64, help="PPO minibatch (docs/spec.md §5: 2048 / 32)"
    )
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    t = time.perf_counter()
    for _ in range(10):
        a @ b
    ceiling = 10 * 2 * 1024**3 / (time.perf_counter() - t) / 1e9
    print(f"torch {torch.__version__}, 1 thread, minibatch {args.batch}")
    print(f"1024 x 1024 matrix product: {ceiling:.1f} GFLOP/s")
    for env_id in args.robots:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = turret.make(env_id).unwrapped.morphology
        info = EnvInfo(env_id, (m.num_nodes, m.feature_dim), m.num_actuators, m)
        torch.manual_seed(0)
        policy = NerveNetPolicy(info, NerveNetConfig())
        obs = torch.randn(args.batch, *info.obs_shape)
        actions = torch.randn(args.batch, info.action_dim)
        # old log-probs, advantages, returns, old values: any finite numbers cost the same
        batch = (obs, actions, torch.randn(args.batch) - 3, *torch.randn(3, args.batch))
        minibatch_step = functools.partial(minibatch_gradients, policy, PPOConfig(), *batch)
        with FlopCounterMode(display=False) as counter:
            minibatch_step()
        for _ in range(5):  # warm-up
            minibatch_step()
        best = float("inf")
        for _ in range(args.repeats):
            t = time.perf_counter()
            for _ in range(20):
                minibatch_step()
            best = min(best, (time.perf_counter() - t) / 20)
        gflop = counter.get_total_flops() / 1e9
        print(
            f"{env_id:<12} nodes {m.num_nodes:>3}  {gflop:6.3f} GFLOP  {best * 1e3:7.1f} ms"
            f"  {gflop / best:5.1f} GFLOP/s"
        )


if __name__ == "__main__":
    main()
