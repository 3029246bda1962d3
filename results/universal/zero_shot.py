"""Zero-shot on bodies the universal source never saw: its forward reward against its noise
control's (an untrained network with its normaliser and std), 16 mean-action episodes; the
same for the zoo's single-body source that today's cross-body starts use (Hopper's on
Walker2d, Ant's on Humanoid and Centipede-8; 2M steps on one body, base node features).

    python results/universal/zero_shot.py > results/universal/zero_shot.txt
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

import turret
from turret.algos.evaluate import evaluate_episodes
from turret.algos.loading import load_policy, resolve_source
from turret.experiments.controls import save_untrained
from turret.nn.config import StructuredConfig
from turret.persist.config import from_dict

#: ``(source, node features)`` of each held-out robot's rows.
SOURCES = {
    "Walker2d": [("universal-pjl2m-tkl", "descriptors"), ("Hopper-pjl2m-tkl", None)],
    "Humanoid": [("universal-pjl2m-tkl", "descriptors"), ("Ant-pjl2m-tkl", None)],
    "Centipede-8": [("universal-pjl2m-tkl", "descriptors"), ("Ant-pjl2m-tkl", None)],
}
EPISODES, SEED = 16, 0


def measure(policy, robot: str, kwargs: dict) -> tuple[float, float, float]:
    """(return, forward reward, length), means over the episodes."""
    out = evaluate_episodes(policy, robot, "graph", EPISODES, SEED, True, kwargs)
    return out["return"].mean(), out["reward_forward"].mean(), out["length"].mean()


def main() -> None:
    torch.set_num_threads(1)
    print(f"Zero-shot, {EPISODES} mean-action episodes, env seeds {SEED}+")
    print("| robot | source | policy | return | forward reward | length |")
    print("|---|---|---|---:|---:|---:|")
    for robot, sources in SOURCES.items():
        for source, features in sources:
            kwargs = {} if features is None else {"features": features}
            _, meta = load_policy(resolve_source(source))
            network = from_dict(StructuredConfig, meta["model_config"])
            with tempfile.TemporaryDirectory() as tmp:
                save_untrained(robot, Path(tmp) / "noise", network, 0, source, None, kwargs)
                noise, _ = load_policy(Path(tmp) / "noise")
                own = turret.load(source, env=robot, env_kwargs=kwargs).policy  # its graph
                with torch.no_grad():  # the std the source acts with on this robot
                    noise.log_std.copy_(own.log_std)
                for name, policy in (("trained", own), ("noise control", noise)):
                    ret, fwd, length = measure(policy, robot, kwargs)
                    print(f"| {robot} | {source} | {name} | {ret:.1f} | {fwd:.1f} | {length:.0f} |")


if __name__ == "__main__":
    main()
