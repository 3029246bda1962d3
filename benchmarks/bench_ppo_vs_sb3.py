"""Benchmark: turret's PPO against Stable-Baselines3's PPO, same task, same hyperparameters.

Both train Hopper-v5 (gymnasium's HopperEnv in both cases) with docs/spec.md §5's settings:
2048 steps per update split over ``--num-envs`` envs, minibatches of 64, 10 epochs,
lr 3e-4 annealed linearly, gamma 0.99, GAE 0.95, clip 0.2, ent 0, vf 0.5, grad norm 0.5,
64x64 tanh actor and critic, observation normalisation and reward scaling (SB3:
``DummyVecEnv`` + ``VecNormalize``). Each run's wall-clock time covers env construction
and training; steps/s = total steps / time. Run from the repository root::

    .venv/bin/python benchmarks/bench_ppo_vs_sb3.py --total-timesteps 51200 --num-envs 16 --repeats 2

This is a script, not a test: it takes a few minutes on two cores. Runs alternate, so a
change in the machine's load hits both libraries alike; medians are printed.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch


def run_sb3(total: int, num_envs: int, seed: int, threads: int, env: str = "Hopper") -> float:
    """Trains SB3 PPO on ``env``'s flat observation; returns env steps per second.

    ``env``: ``"Hopper"`` is gymnasium's ``Hopper-v5``; any other name is
    ``turret.make(env, obs_mode="flat")`` (the MLP baseline's observation).
    """
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import turret

    def make():
        return gym.make("Hopper-v5") if env == "Hopper" else turret.make(env, obs_mode="flat")

    torch.set_num_threads(threads)
    start = time.perf_counter()
    venv = VecNormalize(DummyVecEnv([make] * num_envs), gamma=0.99)
    venv.seed(seed)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=2048 // num_envs,
        batch_size=64,
        n_epochs=10,
        learning_rate=lambda remaining: 3e-4 * remaining,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs={
            "net_arch": {"pi": [64, 64], "vf": [64, 64]},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": 0.0,
            "ortho_init": True,
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=total)
    steps = model.num_timesteps
    return steps / (time.perf_counter() - start)


def run_turret(total: int, num_envs: int, seed: int, threads: int, env_threads: int) -> float:
    """Trains turret's PPO (method ``ppo``); returns env steps per second."""
    from turret.algos.ppo import train
    from turret.persist.config import RunConfig

    with tempfile.TemporaryDirectory() as tmp:
        cfg = RunConfig(
            env="Hopper",
            method="ppo",
            total_timesteps=total,
            seed=seed,
            num_envs=num_envs,
            run_dir=f"{tmp}/run",
            torch_threads=threads,
            env_threads=env_threads,
        )
        start = time.perf_counter()
        result = train(cfg)
        elapsed = time.perf_counter() - start
    return result.metrics[-1]["global_step"] / elapsed


def optimiser_phase(repeats: int) -> dict[str, float]:
    """Seconds for one update's 10 x 32 minibatch steps (Hopper shapes), three ways.

    ``torch.optim.Adam`` + ``clip_grad_norm_`` + autograd is CleanRL's and SB3's way;
    ``FlatAdam`` + autograd is what the TURRET network gets; ``FlatAdam`` + the MLP's
    hand-derived gradients is what method ``ppo`` runs.
    """
    from turret.algos.flat_adam import FlatAdam
    from turret.algos.mlp_policy import MLPPolicy
    from turret.algos.ppo import minibatch_gradients
    from turret.persist.config import PPOConfig

    torch.set_num_threads(1)
    n, p = 2048, PPOConfig()
    data = [torch.randn(n, 11), torch.randn(n, 3), torch.randn(n) - 3, *torch.randn(3, n)]

    class Autograd(torch.nn.Module):  # hides ppo_gradients: minibatch_gradients uses autograd
        def __init__(self, policy):
            super().__init__()
            self.policy = policy

        def evaluate_actions(self, obs, actions):
            return self.policy.evaluate_actions(obs, actions)

    def one_update(policy, zero_grad, step):
        for _ in range(p.update_epochs):
            perm = torch.randperm(n)
            shuffled = [x[perm] for x in data]
            for start in range(0, n, p.minibatch_size):
                zero_grad()
                minibatch_gradients(
                    policy, p, *[x[start : start + p.minibatch_size] for x in shuffled]
                )
                step()

    def torch_adam():
        policy = MLPPolicy((11,), 3)
        adam = torch.optim.Adam(policy.parameters(), lr=3e-4, eps=1e-5)

        def step():
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            adam.step()

        return Autograd(policy), lambda: adam.zero_grad(set_to_none=True), step

    def flat(hand: bool):
        policy = MLPPolicy((11,), 3)
        adam = FlatAdam(policy, lr=3e-4, eps=1e-5, max_grad_norm=0.5)
        return (policy if hand else Autograd(policy)), adam.zero_grad, adam.step

    variants = {
        "torch Adam + autograd": torch_adam,
        "FlatAdam + autograd": lambda: flat(False),
        "FlatAdam + hand-derived": lambda: flat(True),
    }
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(repeats):
        for name, make in variants.items():
            args = make()
            one_update(*args)  # warm-up
            start = time.perf_counter()
            one_update(*args)
            times[name].append(time.perf_counter() - start)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--total-timesteps", type=int, default=51_200)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=1, help="interleaved runs of each")
    parser.add_argument(
        "--sb3-threads", type=int, nargs="+", default=[1, 2],
        help="torch threads for SB3 runs (1 is SB3's fastest here; 2 is torch's default here)",
    )  # fmt: skip
    parser.add_argument("--env-threads", type=int, default=0, help="turret's --env-threads")
    parser.add_argument(
        "--phases", action="store_true", help="only time one update's optimiser phase, 3 ways"
    )
    args = parser.parse_args()
    if args.phases:
        print("one update's optimiser phase (10 epochs x 32 minibatches of 64), median of 5:")
        for name, seconds in optimiser_phase(5).items():
            print(f"  {name:<26}{seconds:.3f} s")
        return

    results: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        name = "turret (torch threads 1)"
        sps = run_turret(args.total_timesteps, args.num_envs, args.seed, 1, args.env_threads)
        results.setdefault(name, []).append(sps)
        for threads in args.sb3_threads:
            name = f"sb3 (torch threads {threads})"
            sps = run_sb3(args.total_timesteps, args.num_envs, args.seed, threads)
            results.setdefault(name, []).append(sps)
    ours = statistics.median(results["turret (torch threads 1)"])
    print(
        f"Hopper-v5, {args.total_timesteps} steps, {args.num_envs} envs, {args.repeats} run(s) each"
    )
    print(f"{'library':<28}{'median steps/s':>15}{'turret / this':>15}   all runs")
    for name, runs in results.items():
        median = statistics.median(runs)
        all_runs = ", ".join(f"{r:.0f}" for r in runs)
        print(f"{name:<28}{median:>15.0f}{ours / median:>15.2f}   {all_runs}")


if __name__ == "__main__":
    main()
