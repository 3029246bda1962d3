"""The per-joint action decoder: one head shared by every joint, so any graph gets actions.

The paper's ``F_out`` maps ``s_emb`` to all ``A`` action means at once, so its output
layer belongs to one robot: a Centipede-4 network cannot act on Centipede-12, and the
transfer can mix only hidden layers. NerveNet, SMP, Amorpheus, SWAT and MetaMorph decode
each joint's action with one network shared by all joints instead. With
``StructuredConfig(action_decoder="per_joint")``:

    mu_a = F_out([h_{a+1} || s_emb])        for every actuator a = 0 .. A-1

where ``h_v`` is node ``v``'s final embedding from ``P`` (node ``a + 1`` is the joint of
actuator ``a`` in every turret morphology, docs/spec.md §2) and ``s_emb = F_read(H)`` the state
embedding; ``F_out`` is one MLP ``D + s_emb_dim -> out_hidden -> 1``. The number of
actions follows the graph, the outputs are equivariant under any reordering of the joint
nodes, and a padded node changes nothing of the real joints' actions. Its hidden
pre-activations are ``[B, A, H_j]``, one per joint, which the transfer mixes joint by
joint.

``action_decoder="per_joint_local"`` drops ``s_emb`` from the head's input,

    mu_a = F_out(h_{a+1})                   (``F_out``: ``D -> out_hidden -> 1``)

as NerveNet's output MLP does: a joint's action then depends only on the nodes within
``K`` hops of it, which is what lets a NerveNet policy keep its gait on a longer Centipede
(the global ``s_emb`` of a bigger robot is a state the source never saw).
"""

from __future__ import annotations

import torch
from torch import Tensor


def joint_inputs(H: Tensor, s_emb: Tensor | None) -> Tensor:
    """``[h_v || s_emb]`` (or ``h_v`` alone) of every joint node: the per-joint decoder's input.

    Args:
        H: Node embeddings from ``P``, ``[B, N, D]``; node 0 is the root, node ``a + 1``
            the joint of actuator ``a``.
        s_emb: State embedding ``[B, S]``, or None for the local decoder (``h_v`` only).

    Returns:
        ``[B, N - 1, D + S]`` (``[B, N - 1, D]`` without ``s_emb``); row ``a`` belongs to
        actuator ``a``. With padded graphs the rows of padded nodes are there too (their
        outputs are to be ignored).
    """
    joints = H[:, 1:]
    if s_emb is None:
        return joints
    B, A, _ = joints.shape
    return torch.cat([joints, s_emb.unsqueeze(1).expand(B, A, s_emb.shape[-1])], dim=-1)
