# Zero-shot on Centipede-8, sampled: Centipede-6-pjl2m-tkl with its own std vs with NerveNet's.
import numpy as np, torch, turret
from turret.algos.loading import load_policy, resolve_source
from turret.algos.evaluate import evaluate_episodes
p, meta = load_policy(resolve_source("Centipede-6-pjl2m-tkl"))
q, _ = load_policy(resolve_source("Centipede-6-nervenet"))
print("log_std means: turret", p.log_std.mean().item(), "nervenet", q.log_std.mean().item())
p = p.for_morphology(turret.make("Centipede-8").unwrapped.morphology)
with torch.no_grad():
    p.log_std.fill_(q.log_std.mean().item())
r = evaluate_episodes(p, "Centipede-8", meta["env"]["obs_mode"], 64, 12345, False, {})
x = r["return"]
print(f"turret with nervenet's mean log-std, 64 sampled: mean {x.mean():.2f} std {x.std():.2f} min {x.min():.2f} max {x.max():.2f} length {r['length'].mean():.0f}")
