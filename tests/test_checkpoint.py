"""Checkpoint files: exact round trips, validation of damaged files, policy rebuilding."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from turret.algos.loading import load_policy
from turret.algos.mlp_policy import MLPConfig, MLPPolicy
from turret.algos.policy import EnvInfo, Policy, get_method, list_methods
from turret.errors import CheckpointError, ConfigError
from turret.persist.checkpoint import (
    checkpoint_paths,
    decode_state,
    encode_state,
    load_checkpoint,
    policy_meta,
    save_checkpoint,
    save_policy,
)


def nested_state() -> dict:
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.ones(3))], lr=1e-3)
    optimizer.param_groups[0]["params"][0].grad = torch.ones(3)
    optimizer.step()
    return {
        "f32": torch.randn(2, 3),
        "f64": torch.randn(4, dtype=torch.float64),
        "u8": torch.get_rng_state(),
        "array": np.arange(6, dtype=np.int32).reshape(2, 3),
        "bitgen": np.random.default_rng(5).bit_generator.state,  # big Python ints
        "legacy_np": list(np.random.get_state()),
        "optimizer": optimizer.state_dict(),  # int keys, tuples
        "nan": float("nan"),
        "inf": float("-inf"),
        "none": None,
        "flags": [True, False],
        "text": "hi",
    }


def test_encode_decode_round_trip():
    state = nested_state()
    tensors, tree = encode_state(state)
    json.dumps(tree, allow_nan=False)  # JSON-safe
    out = decode_state(tensors, json.loads(json.dumps(tree)))
    assert torch.equal(out["f32"], state["f32"]) and torch.equal(out["f64"], state["f64"])
    assert torch.equal(out["u8"], state["u8"])
    np.testing.assert_array_equal(out["array"], state["array"])
    assert out["bitgen"] == state["bitgen"]
    assert math.isnan(out["nan"]) and out["inf"] == float("-inf")
    assert out["none"] is None and out["flags"] == [True, False] and out["text"] == "hi"
    assert list(out["optimizer"]["state"]) == [0]
    torch.testing.assert_close(
        out["optimizer"]["state"][0]["exp_avg"], state["optimizer"]["state"][0]["exp_avg"]
    )
    np.random.set_state(tuple(out["legacy_np"]))  # accepted by numpy


def test_save_load_round_trip_and_no_temp_files(tmp_path):
    state = nested_state()
    save_checkpoint(tmp_path / "ck", state, {"kind": "test", "note": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.json", "ck.safetensors"]
    loaded, meta = load_checkpoint(tmp_path / "ck")
    assert meta["kind"] == "test" and meta["note"] == 1
    assert torch.equal(loaded["f32"], state["f32"])
    # Either file's path names the same checkpoint.
    assert checkpoint_paths(tmp_path / "ck.json") == checkpoint_paths(tmp_path / "ck.safetensors")


def test_unstorable_object_leaves_existing_checkpoint_intact(tmp_path):
    save_checkpoint(tmp_path / "ck", {"x": torch.ones(2)}, {})
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(TypeError, match="cannot store"):
        save_checkpoint(tmp_path / "ck", {"x": object()}, {})
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


@pytest.mark.parametrize(
    "damage", ["truncate", "flip", "missing_tensors", "missing_json", "bad_json", "foreign_json"]
)
def test_damaged_checkpoint_raises_checkpoint_error(tmp_path, damage):
    save_checkpoint(tmp_path / "ck", {"x": torch.randn(100)}, {})
    tensors, meta = checkpoint_paths(tmp_path / "ck")
    if damage == "truncate":
        tensors.write_bytes(tensors.read_bytes()[:-17])
    elif damage == "flip":
        blob = bytearray(tensors.read_bytes())
        blob[-5] ^= 0xFF
        tensors.write_bytes(bytes(blob))
    elif damage == "missing_tensors":
        tensors.unlink()
    elif damage == "missing_json":
        meta.unlink()
    elif damage == "bad_json":
        meta.write_text(meta.read_text()[:40])
    else:
        meta.write_text(json.dumps({"hello": 1}))
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "ck")


def _info(obs_dim: int = 5, action_dim: int = 2) -> EnvInfo:
    return EnvInfo("InvertedPendulum-v5", (obs_dim,), action_dim, None)


def test_save_and_load_policy_rebuilds_the_same_network(tmp_path):
    torch.manual_seed(0)
    cfg = MLPConfig(hidden_sizes=(32, 16))
    policy = MLPPolicy((5,), 2, cfg)
    policy.obs_normalizer.update(torch.randn(50, 5) * 3 + 1)
    save_policy(tmp_path / "model", policy, policy_meta("ppo", cfg, _info(), "flat"))
    loaded, meta = load_policy(tmp_path)  # a run directory holding model.*
    assert isinstance(loaded, Policy) and loaded.cfg == cfg
    assert meta["method"] == "ppo" and meta["code_version"]["turret"]
    obs = torch.randn(7, 5) * 4
    torch.testing.assert_close(loaded.distribution(obs).mean, policy.distribution(obs).mean)
    torch.testing.assert_close(loaded.value(obs), policy.value(obs))


def test_load_policy_with_wrong_weights_is_a_checkpoint_error(tmp_path):
    policy = MLPPolicy((5,), 2)
    meta = policy_meta("ppo", MLPConfig(), _info(obs_dim=6), "flat")  # shapes disagree
    save_policy(tmp_path / "model", policy, meta)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_policy(tmp_path / "model.json")


def test_method_registry():
    assert "ppo" in list_methods()
    spec = get_method("ppo")
    assert spec.obs_mode == "flat" and spec.config_cls is MLPConfig
    policy = spec.factory(_info(), MLPConfig())
    assert isinstance(policy, Policy)
    with pytest.raises(ConfigError, match=r"known methods: .*ppo"):
        get_method("no-such-method")
