"""Graph-env steps/s next to raw ``mj_step`` steps/s of the same model, in one run.

For each robot the graph env (``turret.make(id)``, with Gymnasium's wrappers) runs
``--steps`` random-action steps, recording where episodes reset. The raw loop then
replays the same actions on a fresh ``MjData`` of the same model with
``mj_step(nstep=frame_skip)``, restoring the recorded initial state at the same steps,
so both loops simulate comparable states. Ratio = graph / raw.

    python benchmarks/bench_envs.py [--steps 20000] [--robots Ant Centipede-8 ...]
"""

from __future__ import annotations

import argparse
import time
import warnings

import mujoco
import numpy as np

import turret

DEFAULT_ROBOTS = [
    "Hopper",
    "Walker2d",
    "HalfCheetah",
    "Ant",
    "Humanoid",
    "Centipede-4",
    "Centipede-8",
    "Centipede-12",
]


def bench(env_id: str, steps: int, obs_mode: str = "graph", seed: int = 0) -> tuple[float, float]:
    env = turret.make(env_id, obs_mode=obs_mode)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps, u.model.nu)).astype(np.float32)
    env.reset(seed=seed)
    starts = {0: (u.data.qpos.copy(), u.data.qvel.copy())}
    t0 = time.perf_counter()
    for t in range(steps):
        _, _, term, trunc, _ = env.step(actions[t])
        if term or trunc:
            env.reset()
            starts[t + 1] = (u.data.qpos.copy(), u.data.qvel.copy())
    graph_sps = steps / (time.perf_counter() - t0)

    model, data = u.model, mujoco.MjData(u.model)
    skip = u.frame_skip
    t0 = time.perf_counter()
    for t in range(steps):
        if t in starts:
            data.qpos[:], data.qvel[:] = starts[t]
            mujoco.mj_forward(model, data)
        data.ctrl[:] = actions[t]
        mujoco.mj_step(model, data, nstep=skip)
    raw_sps = steps / (time.perf_counter() - t0)
    env.close()
    return graph_sps, raw_sps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--robots", nargs="+", default=DEFAULT_ROBOTS)
    p.add_argument("--obs-mode", default="graph", choices=["graph", "flat"])
    args = p.parse_args()
    warnings.filterwarnings("ignore")
    print(f"| robot | nodes | {args.obs_mode} env steps/s | raw mj_step steps/s | ratio |")
    print("|---|---:|---:|---:|---:|")
    for robot in args.robots:
        nodes = turret.make(robot).unwrapped.morphology.num_nodes
        g, r = bench(robot, args.steps, args.obs_mode)
        print(f"| {robot} | {nodes} | {g:,.0f} | {r:,.0f} | {g / r:.0%} |", flush=True)


if __name__ == "__main__":
    main()
