"""Fine-tuning: start a structured policy from a trained one's weights (``--init-from``).

The paper's "+fine-tune" baselines and the transfer study's initialisation factor. Every
weight of the target whose role exists in the source is copied:

- ``G`` (``F_in``, ``P``, ``F_read``) in full: it reads any robot's graph, so its shapes
  never depend on the robot. A target with its own critic ``G`` started from a source
  with a shared one gets the source's shared ``G`` in both.
- the hidden layers of ``F_out`` and of the value head, and the value output;
- the action output layer where its shape matches: always with the per-joint decoder (one
  head for every joint), with the global decoder only when both robots have the same
  number of actions;
- the observation normaliser (per feature slot, the same slots on every robot), so that
  the copied network sees its inputs on the scale it was trained on;
- ``log_std`` by joint: copied when the action counts match, otherwise every joint gets the
  source's mean log-std (a source that settled near std 0.27 should not restart at 1).

With ``parts="actor"`` every weight but the value network's own is copied (its head, and its
``G`` where it has one): a critic trained on another robot's returns is left out. With
``parts="G"`` (``--init-parts G``) only ``G``, the normaliser and ``log_std`` are
copied and both heads (``F_out``, the value head) start fresh: the study's question whether
a source's representation helps a robot of another body plan when its head's actions do
not (docs/transfer_study.md). With ``parts="std"`` only ``log_std`` is: a network trained
from scratch at exactly the std a transfer starts with, the control that separates what
the source's weights give from what its narrower std gives.

Everything else (a shape that differs) stays freshly initialised. The report lists both;
``train`` writes it, with the source's provenance, to ``RUN/init_from.json``. Nothing
matching, or a source that is not a structured policy, is an error.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from turret.envs.features import feature_set_mismatch
from turret.errors import CheckpointError


def _is_structured(policy: Any) -> bool:
    """A ``TurretPolicy`` (checked by its parts: this module is imported by it)."""
    parts = ("actor", "critic", "log_std", "obs_normalizer", "shared_representation")
    return all(hasattr(policy, name) for name in parts)


def _source_tensor(source_state: dict, key: str, shared: bool) -> torch.Tensor | None:
    if key in source_state:
        return source_state[key]
    if shared and key.startswith("critic.G."):  # the source's one G stands for both
        return source_state.get("actor.G." + key[len("critic.G.") :])
    return None


#: ``parts`` of ``initialise_from``: which weights may be copied (``log_std`` always is).
INIT_PARTS = {
    "all": None,  # every weight whose role exists in the source
    "actor": ("obs_normalizer.", "actor."),  # all but the value network's own: a fresh critic
    "G": ("obs_normalizer.", "actor.G.", "critic.G."),  # the representation; fresh heads
    "std": (),  # nothing but log_std: a fresh network at the start's std (scratch's control)
}


def initialise_from(target: nn.Module, source: Any, parts: str = "all") -> dict[str, Any]:
    """Copies ``source``'s weights into ``target`` where they fit; returns the report.

    Args:
        target: The ``TurretPolicy`` to initialise (in place).
        source: A ``TurretPolicy``, or a transfer run's policy (its ``target`` is used).
        parts: A key of ``INIT_PARTS``: ``"all"``, ``"G"`` for the representation
            models and the normaliser only (both heads stay fresh), or ``"std"`` for
            ``log_std`` alone.

    Returns:
        ``{"copied": [keys], "fresh": [keys], "log_std": how it was set}``.

    Raises:
        CheckpointError: the source is not a structured policy, reads another node feature
            set, or no weight fits (with ``parts`` other than ``"std"``).
    """
    if parts not in INIT_PARTS:
        raise ValueError(f"parts must be one of {sorted(INIT_PARTS)}, got {parts!r}")
    allowed = INIT_PARTS[parts]
    if not _is_structured(source):
        source = getattr(source, "target", source)  # a transfer run's target network
    if not _is_structured(source):
        raise CheckpointError(
            f"--init-from needs a structured policy (`turret train --method turret` or a zoo "
            f"entry); got a {type(source).__name__}."
        )
    # Another feature set's weights would fit everywhere but the input layer, and silently
    # start that layer fresh: refuse instead.
    problem = feature_set_mismatch(source.morphology, target.morphology)
    if problem is not None:
        raise CheckpointError(f"cannot initialise from this policy: {problem}.")
    src_state = source.state_dict()
    shared = source.shared_representation
    state = target.state_dict()
    copied, fresh = [], []
    for key, value in state.items():
        if key == "log_std":
            continue
        src = _source_tensor(src_state, key, shared)
        if allowed is not None and not key.startswith(allowed):
            src = None  # left out by ``parts``
        if src is not None and src.shape == value.shape:
            state[key] = src.detach().clone().to(value.dtype)
            copied.append(key)
        else:
            fresh.append(key)
    if parts != "std" and not any(k.startswith(("actor.", "critic.")) for k in copied):
        raise CheckpointError(
            "no weight of the source fits the target network (different --model sizes or "
            "node features); fine-tune from a policy with the same --model.hidden, "
            "--model.s-emb-dim and --model.out-hidden."
        )
    src_std = source.log_std.detach()
    if hasattr(source, "log_std_for"):  # a policy of several robots: its std for this one
        state["log_std"] = source.log_std_for(target.morphology).to(target.log_std.dtype)
        how = "the source's std for this robot (a robot set's row, or its mean)"
    elif src_std.shape == target.log_std.shape:
        state["log_std"] = src_std.clone()
        how = "copied"
    else:
        state["log_std"] = torch.full_like(target.log_std, float(src_std.mean()))
        how = f"source mean {float(src_std.mean()):.3f} for every joint ({src_std.numel()} -> {target.log_std.numel()} actions)"
    copied.append("log_std")
    target.load_state_dict(state)
    return {"copied": copied, "fresh": fresh, "log_std": how, "parts": parts}
