"""2026-12-18: why the Centipede-6 -> 8 jumpstart tied NerveNet's. Centipede-6-pjl2m-tkl on
Centipede-8, zero-shot, 64 sampled episodes (eval seed 12345) with NerveNet's mean log-std
(Centipede-6-nervenet's) on every joint instead of its own; the same policies with their own
std: results/transfer_study/jumpstart_c8_sampled64.txt. Prints both log-stds and the return.

Usage: .venv/bin/python results/transfer_study/std_probe.py
"""

import torch

import turret
from turret.algos.evaluate import evaluate_episodes
from turret.algos.loading import load_policy, resolve_source

policy, meta = load_policy(resolve_source("Centipede-6-pjl2m-tkl"))
nervenet, _ = load_policy(resolve_source("Centipede-6-nervenet"))
print(
    "log_std means: turret",
    policy.log_std.mean().item(),
    "nervenet",
    nervenet.log_std.mean().item(),
)
policy = policy.for_morphology(turret.make("Centipede-8").unwrapped.morphology)
with torch.no_grad():
    policy.log_std.fill_(nervenet.log_std.mean().item())
r = evaluate_episodes(policy, "Centipede-8", meta["env"]["obs_mode"], 64, 12345, False, {})
x = r["return"]
print(
    f"turret with nervenet's mean log-std, 64 sampled: mean {x.mean():.2f} std {x.std():.2f} "
    f"min {x.min():.2f} max {x.max():.2f} length {r['length'].mean():.0f}"
)
