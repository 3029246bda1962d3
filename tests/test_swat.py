"""SWAT: traversals and relations by hand, renumbering, any size via --init-from, resume."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests.test_nervenet import CRAWLER, _info, _obs
from tests.test_presets import _rows, train_killed_and_resumed
from turret.algos.loading import load_policy
from turret.envs.morphology import Morphology
from turret.errors import CheckpointError, ConfigError
from turret.nn.swat import (
    SWATConfig,
    SWATPolicy,
    children_of,
    relation_features,
    traversal_positions,
)
from turret.persist.config import PPOConfig, RunConfig

SMALL = SWATConfig(d_model=12, heads=2, layers=2, feedforward=16)


def _tree(edges) -> Morphology:
    n = len(edges) + 1
    return Morphology(
        name="tree", node_names=tuple(f"n{i}" for i in range(n)),
        node_types=("root",) + ("joint",) * (n - 1), edges=np.array(edges),
        actuator_of_node=np.arange(-1, n - 1), root_body=0,
        joint_ids=np.arange(n - 1), joint_bodies=np.arange(n - 1),
    )  # fmt: skip


def test_traversals_of_a_small_tree_by_hand():
    #      0            LCRS binary tree: 0.left = 1; 1.left = 3, 1.right = 2
    #     / \\
    #    1   2          pre-order:        0 1 3 2
    #    |              in-order (LCRS):  3 1 2 0
    #    3              post-order (LCRS): 3 2 1 0
    m = _tree([(0, 1), (0, 2), (1, 3)])
    assert children_of(m) == [[1, 2], [3], [], []]
    pre, inorder, post = traversal_positions(children_of(m))
    assert pre.tolist() == [0, 1, 3, 2]  # position of node v in each traversal
    assert inorder.tolist() == [3, 1, 2, 0]
    assert post.tolist() == [3, 2, 1, 0]


def test_relation_features_by_hand_and_symmetric_where_the_tree_is():
    star = _tree([(0, 1), (0, 2)])  # a root with two leaves: swapping the leaves is a symmetry
    rel = relation_features(star, damping=0.9)
    ppr, lap, dist = rel[..., 0], rel[..., 1], rel[..., 2]
    np.testing.assert_allclose(dist * 3, [[0, 1, 1], [1, 0, 2], [1, 2, 0]])
    s = 1 / np.sqrt(2)  # D^-1/2 (D - A) D^-1/2 with degrees 2, 1, 1
    np.testing.assert_allclose(lap, [[1, -s, -s], [-s, 1, 0], [-s, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(ppr.sum(1), 1.0)  # each row is a distribution
    assert ppr[1, 1] > ppr[1, 0] > ppr[1, 2]  # restart at 1: itself, then its neighbour
    swap = [0, 2, 1]
    np.testing.assert_allclose(rel[np.ix_(swap, swap)], rel)  # the leaves' symmetry
    np.testing.assert_allclose(lap, lap.T)
    np.testing.assert_allclose(dist, dist.T)
    torch.manual_seed(0)
    policy = SWATPolicy(_info("Hopper"), SMALL)
    bias = policy.actor.relation(torch.from_numpy(rel).float())
    torch.testing.assert_close(bias[1, 2], bias[2, 1])  # symmetric pairs get one bias
    torch.testing.assert_close(bias[0, 1], bias[0, 2])


def test_a_swat_policy_moves_to_any_robot_with_init_from():
    torch.manual_seed(0)
    small = SWATPolicy(_info("Centipede-4"), SMALL)
    big_info = _info("Centipede-12")
    torch.manual_seed(1)
    big = SWATPolicy(big_info, SMALL)
    report = big.initialise_from(small)
    assert report["fresh"] == []
    for name, value in small.state_dict().items():
        if name != "log_std":
            assert torch.equal(big.state_dict()[name], value)
    mean = big.distribution(_obs(big_info, batch=3)).mean
    assert mean.shape == (3, big_info.action_dim) and torch.isfinite(mean).all()
    other = SWATPolicy(_info("Centipede-4"), dataclasses.replace(SMALL, d_model=6))
    with pytest.raises(CheckpointError, match="other sizes"):
        big.initialise_from(other)


def test_too_many_nodes_is_a_clear_error():
    with pytest.raises(ConfigError, match=r"raise --swat\.max-nodes"):
        SWATPolicy(_info("Centipede-8"), dataclasses.replace(SMALL, max_nodes=5))


def _tiny(run_dir, **kw) -> RunConfig:
    return RunConfig(
        env="Hopper", method="swat", total_timesteps=4 * 64, num_envs=2, seed=3, run_dir=run_dir,
        checkpoint_every=1, ppo=PPOConfig(steps_per_update=64, num_minibatches=2, update_epochs=2),
        **kw,
    )  # fmt: skip


def test_swat_round_trips_and_resumes_exactly(tmp_path):
    full = train_killed_and_resumed(tmp_path, _tiny, SMALL)
    assert _rows(tmp_path / "killed") == _rows(tmp_path / "full")
    loaded, meta = load_policy(tmp_path / "killed")
    assert meta["method"] == "swat"
    obs = _obs(_info("Hopper"))
    with torch.no_grad():
        assert torch.equal(loaded.distribution(obs).mean, full.policy.distribution(obs).mean)
        assert torch.equal(loaded.value(obs), full.policy.value(obs))


def test_a_held_out_mjcf_robot_trains_with_swat(tmp_path):
    from turret.algos.ppo import train

    cfg = dataclasses.replace(_tiny(tmp_path / "run"), env=CRAWLER, total_timesteps=64)
    result = train(cfg, SMALL)
    assert np.isfinite(result.metrics[0]["losses/value_loss"])


def test_eval_mode_gives_the_training_modes_actions():
    # nn.TransformerEncoderLayer's inference fast path returned NaN with a per-head bias
    policy = SWATPolicy(_info("Centipede-4"), SMALL)
    obs = _obs(_info("Centipede-4"))
    train_mean = policy.distribution(obs).mean.detach()
    policy.eval()
    with torch.no_grad():
        torch.testing.assert_close(policy.distribution(obs).mean, train_mean)
