"""``--init-from`` for NerveNet and Snowflake: copy weights by node and edge type.

NerveNet's weights are per type (``F_in``, type embedding and GRU per node type, a message
MLP per edge type, ``F_out`` per actuated node type), so a policy trained on one robot
initialises another wherever the types agree, whatever the sizes: a Centipede-4 NerveNet
initialises a Centipede-12 one completely but for the value MLP (it reads the flat
observation, whose size differs). The observation normaliser is copied (it is per feature
slot), and each target joint's log-std is the source's mean log-std over the joints of
its type (over all joints for a type the source lacks). A type the source does not have
keeps its fresh initialisation; the report lists both.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from turret.errors import CheckpointError

#: The per-type parts of a NerveNet (``ModuleDict`` / ``ParameterDict`` keyed by type).
TYPED = ("F_in", "type_embedding", "messages", "gru", "F_out")


def log_std_by_type(source: nn.Module, target: nn.Module) -> torch.Tensor:
    """``[A_target]``: each target joint's log-std, the source's mean over its joints of the
    same node type (over all its joints for a type it lacks)."""
    log_std = source.log_std.detach()
    per_type: dict[str, list[int]] = {}
    for a, v in enumerate(source.node_of_action):
        per_type.setdefault(source.types[v], []).append(a)
    return torch.stack(
        [
            log_std[per_type[target.types[v]]].mean()
            if target.types[v] in per_type
            else log_std.mean()
            for v in target.node_of_action
        ]
    )


def initialise_from(target: nn.Module, source: nn.Module) -> dict[str, Any]:
    """Copies ``source``'s weights into ``target`` where their roles match.

    Returns:
        ``{"copied": [names], "fresh": [names]}``: every tensor of ``target``'s
        ``state_dict`` in one of the two.

    ``NerveNetPolicy.initialise_from`` checks that ``source`` is a NerveNet first.

    Raises:
        CheckpointError: no typed network of ``source`` fits ``target``.
    """
    src, dst = source.state_dict(), target.state_dict()
    # One role is one typed module (``gru.limb1``, ``messages.down:root``, ``critic``, ...):
    # it is copied whole or not at all, never a tensor that only happens to fit.
    roles: dict[str, list[str]] = {}
    for name in dst:
        if name != "log_std":
            parts = name.split(".")
            roles.setdefault(".".join(parts[:2]) if parts[0] in TYPED else parts[0], []).append(
                name
            )
    copied = []
    with torch.no_grad():
        for names in roles.values():
            if all(n in src and src[n].shape == dst[n].shape for n in names):
                for n in names:
                    dst[n].copy_(src[n])
                copied += names
        target.log_std.copy_(log_std_by_type(source, target))
        copied.append("log_std")
    networks = [n for n in copied if n.split(".")[0] in ("F_in", "messages", "gru", "F_out")]
    if not networks:
        raise CheckpointError(
            f"--init-from: no node or edge type's network of {source.morphology.name!r} "
            f"(types {sorted(source.gru)}) fits {target.morphology.name!r} (types "
            f"{sorted(target.gru)}): other types, or other sizes (compare the two configs)"
        )
    return {"copied": copied, "fresh": [n for n in dst if n not in copied]}
