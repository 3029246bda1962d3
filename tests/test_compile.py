"""``--compile``: the compiled representation models compute the eager ones' numbers."""

from __future__ import annotations

import copy

import pytest
import torch

from tests.test_transfer import SIZES, _info
from turret.nn.structured import StructuredConfig, make_turret_policy


@pytest.mark.slow  # compiling takes minutes on this 2-core machine
@pytest.mark.parametrize("preset", ["lean", "paper"])
def test_compiled_policy_matches_eager_outputs_and_gradients(preset):
    torch.manual_seed(0)
    info = _info("Centipede-4")
    eager = make_turret_policy(info, StructuredConfig(preset=preset, **SIZES))
    compiled = copy.deepcopy(eager)
    assert compiled.compile_for_training() == (1 if preset == "lean" else 2)
    for batch in (4, 16):  # two shapes: a rollout step and a minibatch
        obs = torch.randn(batch, *info.obs_shape)
        actions = torch.randn(batch, info.action_dim)
        outs = []
        for policy in (eager, compiled):
            policy.zero_grad()
            logp, _, value = policy.evaluate_actions(obs, actions)
            (logp.mean() + value.mean()).backward()
            grads = [p.grad.clone() for p in policy.parameters() if p.grad is not None]
            outs.append((logp.detach(), value.detach(), grads))
        (lp_e, v_e, g_e), (lp_c, v_c, g_c) = outs
        torch.testing.assert_close(lp_c, lp_e, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(v_c, v_e, rtol=1e-5, atol=1e-5)
        for a, b in zip(g_c, g_e, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
