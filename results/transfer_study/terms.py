"""Reward terms of the study's policies on Centipede-8: walking or standing?

Run from the repository root: ``.venv/bin/python results/transfer_study/terms.py``.
Writes ``results/transfer_study/terms.csv`` and prints a Markdown table: for the sources
(zero-shot, their own weights on the target) and for the final policy of every finished run of ``ARMS``,
the mean over 4 episodes (seed 12345; the sources with the mean action and sampled, the
runs with the mean action) of the return, the episode length and each reward term of the
env (forward, survive, ctrl, contact).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

import turret
from turret.algos.evaluate import evaluate_episodes
from turret.algos.loading import load_policy, resolve_source

TARGET = "Centipede-8"
GRID = Path("results/experiments/transfer-study/local/Centipede-8")
OUT = Path("results/transfer_study/terms.csv")
EPISODES, SEED = 4, 12345
#: The arms whose final policies are evaluated (the others' returns already say enough).
ARMS = ("scratch", "scratch-std", "noise-init", "init")


def policies() -> list[tuple[str, str, Path]]:
    """(group, name, path): the sources, then every finished run of the grid."""
    out = [
        ("zero-shot", name, resolve_source(name))
        for name in ("Centipede-6-pj", "Centipede-4-pj", "results/controls/noise_Centipede-6-pj")
    ]
    for run in sorted(
        p for p in GRID.glob("*__s*") if p.is_dir() and p.name.split("__")[0] in ARMS
    ):
        meta = (
            json.loads((run / "model.json").read_text()) if (run / "model.json").is_file() else {}
        )
        config = json.loads((run / "config.json").read_text())
        if meta.get("global_step", 0) >= config["run"]["total_timesteps"]:
            out.append(("final", run.name, run))
    return out


def main() -> None:
    morphology = turret.make(TARGET).unwrapped.morphology
    rows = []
    for group, name, path in policies():
        policy, meta = load_policy(path)
        if meta["env"]["env_id"] != TARGET:
            policy = policy.for_morphology(morphology)  # zero-shot: the source's own weights
        for deterministic in (True, False) if group == "zero-shot" else (True,):
            out = evaluate_episodes(
                policy, TARGET, meta["env"]["obs_mode"], EPISODES, SEED, deterministic
            )
            row = {
                "group": group,
                "policy": name,
                "actions": "mean" if deterministic else "sampled",
            }
            row.update({k: round(float(np.mean(v)), 1) for k, v in out.items()})
            rows.append(row)
            print(row, flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with OUT.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    print(f"| group | policy | actions | {' | '.join(keys[3:])} |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r.get(k, "")) for k in keys) + " |")


if __name__ == "__main__":
    main()
