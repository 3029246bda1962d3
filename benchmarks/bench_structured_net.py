"""Speed of the structured policy network on one CPU thread, next to its FLOP count.

Measures, for a Centipede-8-sized graph (23 nodes) and a Hopper-sized graph (4 nodes):

- forward+backward time per sample at PPO minibatch size (default 64) of one
  ``StructuredNet`` (the actor) and of the whole ``TurretPolicy`` (actor + critic, a
  PPO-shaped loss through ``evaluate_actions``), and rollout inference (``distribution``,
  no grad: what a rollout step runs) at ``num_envs``-sized batches;
- the FLOPs of those passes (``torch.utils.flop_counter``: matmuls only) and the achieved
  GFLOP/s next to this CPU's single-thread matmul rate;
- the share of each part (F_in, P, F_read, F_out) in the forward+backward time;
- a flat 64x64 tanh MLP actor-critic (the PPO baseline) on the same robot, for scale.

Run: ``.venv/bin/python benchmarks/bench_structured_net.py`` (about a minute);
``--profile`` adds the top ops of ``torch.profiler``. Timings are the best of several
rounds, because the machine is shared; compare numbers from one run only.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from turret.algos.policy import EnvInfo
from turret.envs.morphology import FEATURE_DIM, Morphology
from turret.nn.mlp import MLP
from turret.nn.structured import StructuredConfig, StructuredNet, make_turret_policy


def best_time(fn: Callable[[], object], rounds: int, iters: int) -> float:
    """Seconds per call: the best over ``rounds`` of the mean over ``iters`` calls."""
    for _ in range(3):
        fn()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        best = min(best, (time.perf_counter() - t0) / iters)
    return best


def matmul_gflops(rounds: int) -> dict[str, float]:
    """Single-thread float32 matmul rate: a large square one and the network's typical one."""
    out = {}
    for name, (m, k, n) in {"512x512x512": (512, 512, 512), "1472x64x192": (1472, 64, 192)}.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        out[name] = 2 * m * k * n / best_time(lambda a=a, b=b: a @ b, rounds, 20) / 1e9
    return out


def count_flops(fn: Callable[[], object]) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


_CATEGORIES = {
    "matmul (mm/addmm/bmm)": ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"),
    "softmax fwd+bwd": ("aten::_softmax", "aten::_softmax_backward_data"),
    "copies / zero-fills": (
        "aten::copy_",
        "aten::fill_",
        "aten::zero_",
        "aten::cat",
        "aten::clone",
    ),
    "layer norm fwd+bwd": ("aten::native_layer_norm", "aten::native_layer_norm_backward"),
}


def op_shares(prof) -> dict[str, float]:
    """Share of self CPU time per op category (the rest: elementwise ops and overhead)."""
    totals = {k: 0.0 for k in _CATEGORIES}
    total = 0.0
    for evt in prof.key_averages():
        t = evt.self_cpu_time_total
        total += t
        for cat, names in _CATEGORIES.items():
            if evt.key in names:
                totals[cat] += t
    shares = {k: v / total for k, v in totals.items()}
    shares["elementwise, reductions, dispatch"] = 1.0 - sum(shares.values())
    return shares


def robot(name: str, nodes: int) -> tuple[Morphology, int | None]:
    """The robot's morphology (and flat obs size) from ``turret.make``."""
    import turret

    graph_env = turret.make(name, obs_mode="graph")
    m = graph_env.unwrapped.morphology
    assert m.num_nodes == nodes, (name, m.num_nodes)
    flat_dim = turret.make(name, obs_mode="flat").observation_space.shape[0]
    return m, flat_dim


def bench_robot(name: str, nodes: int, args: argparse.Namespace, cfg: StructuredConfig) -> dict:
    m, flat_dim = robot(name, nodes)
    B, A = args.batch, m.num_actuators
    info = EnvInfo(name, (m.num_nodes, FEATURE_DIM), A, m)
    policy = make_turret_policy(info, cfg)
    net: StructuredNet = policy.actor
    bias = policy.graph  # the bound robot's mask and neighbour table, prepared once
    x = torch.randn(B, m.num_nodes, FEATURE_DIM)
    actions, grad_out = torch.randn(B, A), torch.randn(B, A)

    def net_fb():
        net(x, bias).backward(grad_out)

    def policy_fb():  # as PPO calls it: one pass of actor and critic (and a shared G)
        log_prob, _, value = policy.evaluate_actions(x, actions)
        loss = -log_prob.mean() + value.pow(2).mean()
        policy.zero_grad(set_to_none=True)
        loss.backward()

    def rollout(xr):  # a rollout step samples actions; values come later, per minibatch
        with torch.no_grad():
            policy.distribution(xr).sample()

    r = {"robot": name, "nodes": m.num_nodes, "actions": A, "batch": B}
    rounds, iters = args.rounds, args.iters
    r["net_fb_s"] = best_time(net_fb, rounds, iters)
    r["policy_fb_s"] = best_time(policy_fb, rounds, iters)
    r["net_fb_flops"] = count_flops(net_fb)
    r["policy_fb_flops"] = count_flops(policy_fb)
    r["net_fwd_flops"] = count_flops(lambda: net(x, bias))
    for E in args.rollout_batch:
        xr = torch.randn(E, m.num_nodes, FEATURE_DIM)
        r[f"rollout_B{E}_s"] = best_time(lambda xr=xr: rollout(xr), rounds, iters)

    # parts of one net, each forward+backward from its own input
    G = net.G
    h0 = torch.randn(B, m.num_nodes, cfg.hidden, requires_grad=True)
    s = torch.randn(B, cfg.s_emb_dim, requires_grad=True)
    parts = {
        "F_in": lambda: G.F_in(x),
        "P": lambda: G.P(h0, bias),
        "F_read": lambda: G.F_read(h0),
        "F_out": lambda: net.F_out(s),
    }
    r["parts_fb_s"] = {}
    for part, fn in parts.items():

        def fb(fn=fn):
            out = fn()
            out.backward(torch.ones_like(out).normal_())

        r["parts_fb_s"][part] = best_time(fb, rounds, iters)

    # the flat MLP actor-critic of the PPO baseline on the same robot
    actor, critic = MLP(flat_dim, (64, 64), A), MLP(flat_dim, (64, 64), 1)
    xf = torch.randn(B, flat_dim)

    def mlp_fb():
        loss = actor(xf).pow(2).mean() + critic(xf).pow(2).mean()
        actor.zero_grad(set_to_none=True)
        critic.zero_grad(set_to_none=True)
        loss.backward()

    r["mlp_flat_dim"] = flat_dim
    r["mlp_policy_fb_s"] = best_time(mlp_fb, rounds, iters)
    r["mlp_policy_fb_flops"] = count_flops(mlp_fb)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(iters):
                policy_fb()
        r["profile"] = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
        r["profile_shares"] = op_shares(prof)
    return r


def report(r: dict, rates: dict[str, float]) -> str:
    B = r["batch"]
    rate = rates["1472x64x192"]
    lines = [f"\n{r['robot']} ({r['nodes']} nodes, {r['actions']} actions), minibatch {B}:"]

    def row(label: str, seconds: float, flops: int | None) -> str:
        text = f"  {label:<34} {seconds * 1e3:8.2f} ms  {B / seconds:8.0f} samples/s"
        text += f"  {seconds / B * 1e6:7.1f} us/sample"
        if flops is not None:
            achieved = flops / seconds / 1e9
            text += f"  {flops / B / 1e6:6.2f} MFLOP/sample  {achieved:5.1f} GFLOP/s"
            text += f" ({100 * achieved / rate:3.0f}% of matmul)"
        return text

    lines.append(row("actor StructuredNet fwd+bwd", r["net_fb_s"], r["net_fb_flops"]))
    lines.append(row("TurretPolicy (actor+critic) fwd+bwd", r["policy_fb_s"], r["policy_fb_flops"]))
    lines.append(
        row("MLP 64x64 actor+critic fwd+bwd", r["mlp_policy_fb_s"], r["mlp_policy_fb_flops"])
    )
    lines.append(
        f"  structured / MLP time: {r['policy_fb_s'] / r['mlp_policy_fb_s']:.0f}x "
        f"(flat obs dim {r['mlp_flat_dim']}); forward FLOPs of one net: "
        f"{r['net_fwd_flops'] / B / 1e6:.2f} MFLOP/sample"
    )
    total = sum(r["parts_fb_s"].values())
    shares = ", ".join(
        f"{k} {v * 1e3:.2f} ms ({100 * v / total:.0f}%)" for k, v in r["parts_fb_s"].items()
    )
    lines.append(f"  parts of one net, fwd+bwd: {shares}")
    for key, v in r.items():
        if key.startswith("rollout_B"):
            E = int(key[len("rollout_B") : -2])
            lines.append(
                f"  rollout inference (distribution, no grad), batch {E}: {v * 1e3:.2f} ms"
            )
    if "profile" in r:
        lines.append(r["profile"])
        shares = ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["profile_shares"].items())
        lines.append(f"  self CPU time by op kind (under the profiler): {shares}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=64, help="PPO minibatch size")
    parser.add_argument("--rollout-batch", type=int, nargs="*", default=[8, 16], help="num_envs")
    parser.add_argument("--rounds", type=int, default=5, help="timing rounds (best is kept)")
    parser.add_argument("--iters", type=int, default=10, help="calls per timing round")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true", help="print torch.profiler top ops")
    parser.add_argument("--json", type=str, default=None, help="also write results here")
    parser.add_argument("--robots", nargs="*", default=["Centipede-8:23", "Hopper:4"])
    parser.add_argument("--head-combine", choices=["concat", "mean"], default=None)
    parser.add_argument("--propagation", choices=["attention", "mean"], default=None)
    parser.add_argument("--preset", choices=["lean", "paper"], default="lean")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    overrides = {
        k: v
        for k, v in (("head_combine", args.head_combine), ("propagation", args.propagation))
        if v
    }
    cfg = StructuredConfig(preset=args.preset, **overrides)
    rates = matmul_gflops(args.rounds)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); config: {cfg}")
    print(
        "single-thread matmul rate: " + ", ".join(f"{k}: {v:.0f} GFLOP/s" for k, v in rates.items())
    )
    results = []
    for spec in args.robots:
        name, nodes = spec.split(":")
        r = bench_robot(name, int(nodes), args, cfg)
        print(report(r, rates))
        r.pop("profile", None)
        results.append(r)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"matmul_gflops": rates, "config": str(cfg), "results": results}, f, indent=2)


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
