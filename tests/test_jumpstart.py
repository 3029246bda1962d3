"""``--jumpstart-episodes``: the initial policy's return on whole episodes, without side effects."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.test_init_from import _info
from tests.test_ppo_train import metric_rows, tiny
from tests.test_presets import _tiny_turret
from turret.algos.evaluate import JUMPSTART_SEED_OFFSET, evaluate
from turret.algos.loading import load_policy
from turret.algos.ppo import train
from turret.analysis.metrics import jumpstart, run_jumpstart
from turret.errors import ConfigError
from turret.nn.structured import StructuredConfig, make_turret_policy
from turret.persist.checkpoint import policy_meta, save_policy
from turret.persist.config import PPOConfig, RunConfig


def test_measuring_the_jumpstart_leaves_training_unchanged(tmp_path):
    train(tiny(tmp_path / "plain"))
    train(tiny(tmp_path / "measured", jumpstart_episodes=3))
    assert metric_rows(tmp_path / "plain") == metric_rows(tmp_path / "measured")
    assert not (tmp_path / "plain" / "jumpstart.json").exists()
    jump = json.loads((tmp_path / "measured" / "jumpstart.json").read_text())
    assert jump["episodes"] == 3 and len(jump["returns"]) == 3
    assert jump["mean"] == pytest.approx(np.mean(jump["returns"]))
    assert jump["seed"] == 3 + JUMPSTART_SEED_OFFSET and jump["deterministic"] is False


def test_jumpstart_is_the_initial_policys_return(tmp_path):
    """Fine-tuned from a policy of the same robot and network, the jumpstart is that policy's
    sampled return on the same episodes; a fresh network's differs."""
    small = StructuredConfig(hidden=16, heads=2, readout_heads=2, s_emb_dim=8, out_hidden=(8,))
    info = _info("Hopper")
    torch.manual_seed(5)
    source = make_turret_policy(info, small)
    with torch.no_grad():  # a source unlike any fresh network: it pushes every joint hard
        source.actor.F_out.layers[-1].bias.fill_(0.8)
    (tmp_path / "src").mkdir()
    save_policy(tmp_path / "src" / "model", source, policy_meta("turret", small, info, "graph"))
    kw = dict(env="Hopper", jumpstart_episodes=4)
    train(_tiny_turret(tmp_path / "ft", init_from=str(tmp_path / "src"), **kw), small)
    train(_tiny_turret(tmp_path / "scratch", **kw), small)
    ft = json.loads((tmp_path / "ft" / "jumpstart.json").read_text())
    scratch = json.loads((tmp_path / "scratch" / "jumpstart.json").read_text())

    policy, _ = load_policy(tmp_path / "src")
    with torch.random.fork_rng():
        torch.manual_seed(ft["seed"])
        expected = evaluate(policy, "Hopper", "graph", 4, ft["seed"], deterministic=False)
    np.testing.assert_allclose(ft["returns"], expected, rtol=1e-6)
    assert not np.allclose(ft["returns"], scratch["returns"])


def test_run_jumpstart_prefers_the_measured_value(tmp_path):
    steps, values = np.array([1.0, 2.0, 3.0]), np.array([-5.0, 1.0, 2.0])
    assert run_jumpstart(tmp_path, steps, values) == jumpstart(steps, values) == -5.0
    (tmp_path / "jumpstart.json").write_text(json.dumps({"mean": 42.5}))
    assert run_jumpstart(tmp_path, steps, values) == 42.5


def test_negative_jumpstart_episodes_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="jumpstart-episodes"):
        train(RunConfig(run_dir=tmp_path, jumpstart_episodes=-1, ppo=PPOConfig()))


def test_episode_reward_terms_add_up_to_the_return():
    from turret.algos.evaluate import evaluate_episodes

    small = StructuredConfig(hidden=16, heads=2, readout_heads=2, s_emb_dim=8, out_hidden=(8,))
    torch.manual_seed(0)
    policy = make_turret_policy(_info("Centipede-4"), small)
    kw = {"max_episode_steps": 40}
    torch.manual_seed(1)
    out = evaluate_episodes(policy, "Centipede-4", "graph", 3, 7, False, kw)
    terms = [k for k in out if k.startswith("reward_")]
    assert set(terms) == {"reward_forward", "reward_survive", "reward_ctrl", "reward_contact"}
    np.testing.assert_allclose(sum(out[k] for k in terms), out["return"], rtol=1e-9)
    assert ((out["length"] >= 1) & (out["length"] <= 40)).all()
    assert (out["reward_survive"] <= out["length"]).all() and (out["reward_ctrl"] < 0).all()
    torch.manual_seed(1)
    same = evaluate(policy, "Centipede-4", "graph", 3, 7, False, kw)
    np.testing.assert_array_equal(same, out["return"])


def test_periodic_evaluation_leaves_training_unchanged_and_logs_every_kth_update(tmp_path):
    """--eval-every 3 over 4 updates: evaluated after updates 3 and 4 (the last), NaN in
    between; every training column and the final weights as without it."""
    from safetensors.numpy import load_file

    from turret.algos.ppo import EVAL_SEED_STRIDE

    train(tiny(tmp_path / "plain"))
    train(tiny(tmp_path / "evaluated", eval_every=3, eval_episodes=2))
    plain, evaluated = metric_rows(tmp_path / "plain"), metric_rows(tmp_path / "evaluated")
    eval_keys = ("eval/return", "eval/return_std", "eval/length")
    assert [{k: v for k, v in r.items() if k not in eval_keys} for r in evaluated] == plain
    returns = [float(r["eval/return"]) for r in evaluated]
    assert np.isnan(returns[:2]).all() and np.isfinite(returns[2:]).all()
    a, b = (load_file(tmp_path / n / "model.safetensors") for n in ("plain", "evaluated"))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    # the last evaluation is the final policy's sampled return on its own seeded episodes
    policy, meta = load_policy(tmp_path / "evaluated")
    seed = 3 + JUMPSTART_SEED_OFFSET + EVAL_SEED_STRIDE * 4
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        expected = evaluate(policy, "Hopper", meta["env"]["obs_mode"], 2, seed, False)
    assert returns[3] == pytest.approx(float(np.mean(expected)), rel=1e-6)
    with pytest.raises(ConfigError, match="--eval-every must be >= 0"):
        train(tiny(tmp_path / "bad", eval_every=-1))
