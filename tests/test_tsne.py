"""`turret tsne`: the paper's distance D by hand, the seeded t-SNE and its input checks, each
method's embedding, and clear errors for runs that cannot share one map."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

from turret.algos.policy import EnvInfo, get_method
from turret.analysis.tsne import (
    EMBEDDINGS,
    embed_states,
    embedding_of,
    paired_distance,
    relative_paired_distance,
    trajectory_tsne,
    tsne_3d,
)
from turret.errors import ConfigError
from turret.persist.checkpoint import policy_meta, save_policy


def _info(env_id: str, obs_mode: str) -> EnvInfo:
    import turret

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = turret.make(env_id, obs_mode=obs_mode)
    u = env.unwrapped
    info = EnvInfo(env_id, env.observation_space.shape, env.action_space.shape[0], u.morphology)
    env.close()
    return info


def _saved(tmp_path, method: str, env_id: str, cfg=None, seed: int = 0) -> str:
    """A run directory holding a fresh (untrained) policy of ``method`` on ``env_id``."""
    spec = get_method(method)
    info = _info(env_id, spec.obs_mode)
    cfg = cfg or spec.config_cls()
    torch.manual_seed(seed)
    policy = spec.factory(info, cfg)
    policy.obs_normalizer.update(torch.randn(40, *info.obs_shape))
    path = tmp_path / f"{method}_{env_id}_{seed}"
    path.mkdir()
    save_policy(path / "model", policy, policy_meta(method, cfg, info, spec.obs_mode))
    return str(path)


# ----------------------------------------------------------------------------- D by hand
def test_paired_distance_pairs_states_by_time_up_to_the_shorter_trajectory():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [9.0, 9.0]])  # the third state has no partner
    b = np.array([[3.0, 4.0], [1.0, 0.0]])
    assert paired_distance(a, b) == pytest.approx((5.0 + 0.0) / 2)
    assert paired_distance(b, a) == pytest.approx(2.5)


def test_a_trajectory_against_itself_is_at_distance_zero():
    a = np.random.default_rng(0).normal(size=(7, 3))
    assert paired_distance(a, a) == 0.0
    assert relative_paired_distance(a, a) == 0.0


def test_relative_distance_by_hand_and_free_of_scale_and_offset():
    a = np.array([[0.0, 0.0], [2.0, 0.0]])
    b = np.array([[0.0, 2.0], [2.0, 2.0]])
    # D = 2; the four points lie sqrt(2) from their centroid (1, 1)
    assert relative_paired_distance(a, b) == pytest.approx(2 / math.sqrt(2))
    assert relative_paired_distance(10 * a + 3, 10 * b + 3) == pytest.approx(math.sqrt(2))


def test_distance_rejects_trajectories_of_different_widths():
    with pytest.raises(ConfigError, match="one width"):
        paired_distance(np.zeros((3, 2)), np.zeros((3, 4)))


# ----------------------------------------------------------------------------- t-SNE
def test_tsne_is_seeded_and_maps_to_three_dimensions():
    points = np.random.default_rng(1).normal(size=(40, 6))
    first = tsne_3d(points, seed=3, perplexity=5)
    assert first.shape == (40, 3)
    np.testing.assert_array_equal(first, tsne_3d(points, seed=3, perplexity=5))


@pytest.mark.parametrize(
    ("points", "perplexity", "match"),
    [
        (np.zeros(40), 5, r"points \[N, d\]"),
        (np.zeros((4, 10, 2)), 5, r"points \[N, d\]"),
        (np.ones((10, 3)), 30, "below the number of points"),
        (np.full((40, 3), np.nan), 5, "non-finite"),
    ],
    ids=["1-d", "3-d", "too-few-points", "nan"],
)
def test_tsne_checks_its_input(points, perplexity, match):
    with pytest.raises(ConfigError, match=match):
        tsne_3d(points, perplexity=perplexity)


def test_tsne_distance_does_not_depend_on_the_embeddings_scale():
    """Why D compares across methods: perplexity calibration absorbs a uniform scale (up to
    the optimisation's sensitivity to rounding, a few percent on smooth trajectories)."""
    rng = np.random.default_rng(2)
    phase = np.linspace(0, 6 * np.pi, 150)[:, None]
    basis = rng.normal(size=(2, 16))
    a = np.sin(phase) * basis[0] + np.cos(phase) * basis[1]
    b = 0.8 * np.sin(phase + 0.3) * basis[0] + np.cos(phase + 0.3) * basis[1] + 0.5
    points = np.concatenate([a, b]) + 0.1 * rng.normal(size=(300, 16))
    distances = []
    for scale in (1.0, 100.0):
        y = tsne_3d(points * scale, seed=0, perplexity=30)
        distances.append(paired_distance(y[:150], y[150:]))
    assert distances[1] == pytest.approx(distances[0], rel=0.05)


# ----------------------------------------------------------------------------- embeddings
@pytest.mark.parametrize(
    ("method", "env_id", "width"),
    [
        ("ppo", "Hopper", 64),
        ("turret", "Centipede-4", None),
        ("nervenet", "Centipede-4", 64),
        ("swat", "Centipede-4", 128),
    ],
)
def test_each_method_embeds_each_state_in_one_width(tmp_path, method, env_id, width):
    from turret.algos.loading import load_policy

    policy, meta = load_policy(_saved(tmp_path, method, env_id))
    obs = np.random.default_rng(0).normal(size=(5, *meta["env"]["obs_shape"])).astype(np.float32)
    emb = embed_states(policy, method, obs, chunk=2)
    width = width or policy.cfg.s_emb_dim
    assert emb.shape == (5, width)
    # each state's vector is its own: embedding one state alone gives the same vector
    np.testing.assert_allclose(embed_states(policy, method, obs[3:4]), emb[3:4], atol=1e-6)


def test_the_mlp_embedding_is_what_its_output_layer_reads(tmp_path):
    from turret.algos.loading import load_policy

    policy, _ = load_policy(_saved(tmp_path, "ppo", "Hopper"))
    obs = torch.randn(4, 11)
    emb = torch.from_numpy(embed_states(policy, "ppo", obs.numpy()))
    mean = policy.distribution(obs).mean
    torch.testing.assert_close(policy.actor_mean[-1](emb), mean)


def test_a_method_without_an_embedding_fails_naming_those_with_one(tmp_path):
    with pytest.raises(ConfigError, match=r"no t-SNE embedding for method 'cat'.*ppo"):
        embedding_of("cat")
    run = _saved(tmp_path, "ppo", "Hopper")
    meta_path = tmp_path / "ppo_Hopper_0" / "model.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "method": "cat"}))
    with pytest.raises(ConfigError, match="'cat'"):
        trajectory_tsne(run, [run], max_steps=5)


def test_a_source_of_another_width_or_space_fails_clearly(tmp_path):
    from turret.algos.mlp_policy import MLPConfig

    target = _saved(tmp_path, "ppo", "Hopper")
    narrow = _saved(tmp_path, "ppo", "Hopper", MLPConfig(hidden_sizes=(32, 32)), seed=1)
    with pytest.raises(ConfigError, match=r"width 32.*width 64"):
        trajectory_tsne(target, [narrow], max_steps=5)
    graph = _saved(tmp_path, "turret", "Centipede-4")
    with pytest.raises(ConfigError, match="s_emb"):
        trajectory_tsne(target, [graph], max_steps=5)


def test_every_embedding_names_a_registered_method():
    for method in EMBEDDINGS:
        assert get_method(method).name == method


# ----------------------------------------------------------------------------- end to end
def test_a_run_against_itself_maps_to_the_same_points():
    # a trained (zoo) policy: its states differ from step to step, so no two points of one
    # trajectory coincide and the map cannot swap a state's twin for another state's
    run = "Centipede-4-pjl2m-tkl"
    result = trajectory_tsne(run, [run], seed=1, max_steps=40, perplexity=10)
    target, source = result.trajectories
    np.testing.assert_array_equal(target.embeddings, source.embeddings)
    (row,) = result.distances()
    assert row["pairs"] == len(target.embeddings)
    assert row["D_embedding_rel"] == 0.0
    assert row["D"] == pytest.approx(0.0, abs=1e-6)
    assert row["D_rel"] == pytest.approx(0.0, abs=1e-6)


def test_cli_writes_the_figure_and_the_numbers(tmp_path, capsys):
    from turret.cli import main

    target = _saved(tmp_path, "ppo", "Hopper")
    source = _saved(tmp_path, "ppo", "Walker2d", seed=2)
    out = tmp_path / "fig" / "tsne.png"
    main(
        [
            "tsne",
            "--run",
            target,
            "--source",
            source,
            "--out",
            str(out),
            "--max-steps",
            "15",
            "--perplexity",
            "5",
        ]
    )
    report = json.loads(out.with_suffix(".json").read_text())
    assert out.stat().st_size > 0
    steps = [t["steps"] for t in report["trajectories"]]
    (row,) = report["distances"]
    assert row["pairs"] == min(steps)
    assert report["points"] == sum(steps)
    assert f"{row['D']:.2f}" in capsys.readouterr().out
