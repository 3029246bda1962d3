"""Zero-shot screening of per-state source mixtures on a target (sampled actions).

python results/multisource/screen.py TARGET EPISODES SOURCE...
Each rule acts with mean sum_i omega_i(s) mu_i(s) and the first source's std x 0.6.
"""

import json
import sys

import torch
from torch import nn
from torch.distributions import Normal

import turret
from turret.algos.evaluate import evaluate_episodes
from turret.transfer.sources import load_source


class Mixture(nn.Module):
    def __init__(self, target_policies, rule, log_std):
        super().__init__()
        self.pols = nn.ModuleList(target_policies)
        self.rule = rule
        self.log_std = log_std

    def distribution(self, obs):
        means = torch.stack([p.action_mean(obs) for p in self.pols])  # [S, B, A]
        values = torch.stack([p.value(obs) for p in self.pols])  # [S, B]
        omega = self.rule(means, values)  # [B, S]
        mean = torch.einsum("bs,sba->ba", omega, means)
        return Normal(mean, self.log_std.exp().expand_as(mean))


def one(i):
    return lambda m, v: nn.functional.one_hot(torch.full((m.shape[1],), i), m.shape[0]).float()


def uniform(m, v):
    return torch.full((m.shape[1], m.shape[0]), 1.0 / m.shape[0])


def fixed(w):
    return lambda m, v: torch.tensor([[w, 1.0 - w]]).expand(m.shape[1], 2)


def gpi(tau):
    def rule(m, v):
        if tau == 0:
            return nn.functional.one_hot(v.argmax(0), v.shape[0]).float()
        z = v.transpose(0, 1)
        return torch.softmax(
            (z - z.mean(1, keepdim=True)) / (tau * z.std(1, keepdim=True).clamp_min(1e-6)), 1
        )

    return rule


def main():
    torch.set_num_threads(1)  # two threads beside another job spin and run 50x slower
    target, episodes, names = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    env = turret.make(target, obs_mode="graph")
    morph = env.unwrapped.morphology
    env.close()
    pols = []
    for n in names:
        src, _ = load_source(n)
        pols.append(src.for_morphology(morph))
    log_std = pols[0].log_std.detach() + torch.log(torch.tensor(0.6))
    rules = {f"only {n}": one(i) for i, n in enumerate(names)}
    rules["uniform"] = uniform
    if len(names) == 2:
        for w in (0.88, 0.7, 0.3):
            rules[f"fixed {w:.2f}/{1 - w:.2f}"] = fixed(w)
    rules["gpi argmax V"] = gpi(0)
    rules["gpi softmax V/std"] = gpi(1.0)
    out = {}
    for label, rule in rules.items():
        pol = Mixture(pols, rule, log_std)
        torch.manual_seed(0)
        r = evaluate_episodes(pol, target, "graph", episodes, seed=123, deterministic=False)
        out[label] = (
            float(r["return"].mean()),
            float(r["return"].std()),
            float(r.get("reward_forward", r["return"]).mean()),
        )
        print(
            f"{target:12s} {label:40s} {out[label][0]:8.1f} ± {out[label][1]:6.1f}  fwd {out[label][2]:7.1f}",
            flush=True,
        )
    print(json.dumps({"target": target, "sources": names, "episodes": episodes, "returns": out}))


main()
