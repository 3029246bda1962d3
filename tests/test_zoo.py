"""The shipped zoo: every entry loads as a structured policy and matches its own record."""

from __future__ import annotations

import csv
import json

import pytest
import torch

import turret
from turret.algos.loading import load_policy
from turret.analysis.metrics import final_return, read_curve
from turret.experiments.zoo import ZOO_DIR, export_run, list_zoo, network_preset
from turret.nn.nervenet import NerveNetPolicy
from turret.nn.structured import TurretPolicy

ENTRIES = list_zoo()


def test_zoo_has_the_demo_sources():
    assert {"Centipede-4", "Centipede-6"} <= {e["name"] for e in ENTRIES}


@pytest.mark.parametrize("entry", ENTRIES, ids=[e["name"] for e in ENTRIES])
def test_zoo_entry_loads_and_matches_its_record(entry):
    from turret.algos.mlp_policy import MLPPolicy

    path = ZOO_DIR / entry["name"]
    policy, meta = load_policy(path)
    assert meta["method"] == entry["method"]
    if entry["method"] == "ppo":  # CAT's teachers: MLPs on the flat observation
        assert isinstance(policy, MLPPolicy)
        assert entry["preset"] is None and entry["action_decoder"] is None
        assert "--model." not in entry["command"] and "--method ppo" in entry["command"]
    elif entry["method"] in ("nervenet", "snowflake"):  # the fine-tune baselines' sources
        assert isinstance(policy, NerveNetPolicy)
        assert policy.cfg.frozen == (entry["method"] == "snowflake")
        assert entry["preset"] is None and entry["action_decoder"] is None
        assert f"--method {entry['method']} " in entry["command"]
        if entry["method"] == "snowflake":  # its paper's PPO, as the specs train it
            assert "--ppo.num-minibatches 8 --ppo.clip-coef 0.1" in entry["command"]
    else:
        assert isinstance(policy, TurretPolicy) and meta["method"] == "turret"
        # the network the command names is the one saved (the first entries were trained
        # before presets existed, i.e. with SPEC §3's network)
        assert entry["preset"] == network_preset(meta) == policy.cfg.preset
        decoder = policy.cfg.action_decoder
        assert entry.get("action_decoder", "global") == decoder
        flags = f"--model.preset {entry['preset']}" + (
            f" --model.action-decoder {decoder}" if decoder != "global" else ""
        )
        assert entry["command"].endswith(flags)
    assert meta["env"]["env_id"] == entry["env"] and meta["global_step"] == entry["steps"]
    with (path / "metrics.csv").open() as f:
        logged = [int(row["global_step"]) for row in csv.DictReader(f)]
    assert logged[-1] == entry["steps"]  # the curve ends where the model was saved
    steps, returns = read_curve(path)
    assert round(final_return(steps, returns), 1) == entry["final_return"]
    env = turret.make(entry["env"], obs_mode="flat" if entry["method"] == "ppo" else "graph")
    obs, _ = env.reset(seed=0)
    with torch.no_grad():
        action = policy.distribution(torch.from_numpy(obs)[None]).mean
    assert action.shape == (1, env.action_space.shape[0]) and torch.isfinite(action).all()


def _run_of_first_entry(tmp_path, run_config):
    """A run directory holding the first zoo entry's files and ``{"run": run_config}``."""
    src = ZOO_DIR / ENTRIES[0]["name"]
    run = tmp_path / "run"
    run.mkdir()
    for f in ("model.safetensors", "model.json", "metrics.csv"):
        (run / f).write_bytes((src / f).read_bytes())
    (run / "config.json").write_text(json.dumps({"run": run_config}))
    return run


def test_export_run_round_trip(tmp_path, monkeypatch):
    import turret.experiments.zoo as zoo

    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path / "zoo")
    run = _run_of_first_entry(tmp_path, {"env": "X", "method": "turret"})
    dest = export_run(run, "copy")
    record = json.loads((dest / "zoo.json").read_text())
    assert (
        record["steps"] == ENTRIES[0]["steps"]
        and record["final_return"] == ENTRIES[0]["final_return"]
    )
    assert zoo.list_zoo()[0]["name"] == "copy"
    assert record["preset"] == "paper"  # its model.json predates presets
    meta = json.loads((run / "model.json").read_text())
    meta["model_config"]["preset"] = "lean"
    (run / "model.json").write_text(json.dumps(meta))
    record = json.loads((export_run(run, "lean") / "zoo.json").read_text())
    assert record["preset"] == "lean" and record["command"].endswith("--model.preset lean")


def test_export_records_the_ppo_flags_that_differ_from_the_defaults(tmp_path, monkeypatch):
    """A source trained with other PPO settings (Snowflake's clip, an adaptive rate) gets
    them in its recorded command, so the command reproduces it."""
    import turret.experiments.zoo as zoo

    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path / "zoo")
    ppo = {"learning_rate": 3e-4, "clip_coef": 0.1, "adaptive_kl": 0.01, "norm_obs": False}
    run = _run_of_first_entry(tmp_path, {"env": "X", "method": "turret", "seed": 1, "ppo": ppo})
    record = json.loads((export_run(run, "tuned") / "zoo.json").read_text())
    assert record["command"].endswith(
        "--seed 1 --num-envs None --ppo.clip-coef 0.1 --ppo.adaptive-kl 0.01 "
        "--ppo.no-norm-obs --model.preset paper"
    )
