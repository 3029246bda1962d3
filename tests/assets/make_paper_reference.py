"""Writes ``paper_reference.safetensors``: outputs of docs/spec.md §3's network before the presets.

Run once at commit 38c6c9f (the last commit before ``--model.preset`` and the faster ops),
from a checkout of that commit: ``python tests/assets/make_paper_reference.py``. The test
``tests/test_presets.py::test_paper_preset_reproduces_the_network_before_presets`` checks
that ``StructuredConfig(preset="paper")`` still gives these numbers (to 1e-5) for networks
built from the same seed and for the shipped Centipede-4 zoo checkpoint. Rerunning it on a
later commit would only compare the code with itself.
"""

from pathlib import Path

import torch
from safetensors.torch import save_file

import turret
from turret.algos.loading import load_policy
from turret.algos.policy import EnvInfo
from turret.experiments.zoo import ZOO_DIR
from turret.nn.structured import StructuredConfig, adjacency_tensor, make_turret_policy

torch.set_num_threads(1)
out: dict[str, torch.Tensor] = {}
for robot in ("Centipede-8", "Hopper"):
    m = turret.make(robot).unwrapped.morphology
    torch.manual_seed(0)
    policy = make_turret_policy(
        EnvInfo(robot, (m.num_nodes, m.feature_dim), m.num_actuators, m), StructuredConfig()
    )
    policy.eval()
    gen = torch.Generator().manual_seed(123)
    obs = torch.randn(6, m.num_nodes, m.feature_dim, generator=gen)
    with torch.no_grad():
        out[f"{robot}.obs"] = obs
        out[f"{robot}.mean"] = policy.distribution(obs).mean
        out[f"{robot}.value"] = policy.value(obs)
        out[f"{robot}.s_emb"] = policy.embed(policy.normalize(obs))

# The zoo's Centipede-4 on its own graph and on Centipede-12's.
zoo, _ = load_policy(ZOO_DIR / "Centipede-4-paper1m")
for robot in ("Centipede-4", "Centipede-12"):
    m = turret.make(robot).unwrapped.morphology
    gen = torch.Generator().manual_seed(7)
    obs = torch.randn(6, m.num_nodes, m.feature_dim, generator=gen)
    adj = adjacency_tensor(m)
    with torch.no_grad():
        x = zoo.normalize(obs)
        out[f"zoo4_on_{robot}.obs"] = obs
        out[f"zoo4_on_{robot}.mean"] = zoo.actor(x, adj)
        out[f"zoo4_on_{robot}.value"] = zoo.critic(x, adj).squeeze(-1)
save_file(out, Path(__file__).with_name("paper_reference.safetensors"))
print({k: tuple(v.shape) for k, v in out.items()})
