"""The shipped zoo: every entry loads and matches its record, every card's numbers are its
evaluation's, the plain robot names name the recommended entries, and a run keeps meaning
the source it started from when a name moves on."""

from __future__ import annotations

import csv
import json
import logging

import numpy as np
import pytest
import torch

import turret
from turret.algos import loading
from turret.algos.loading import load_policy, recorded_source, resolve_source, zoo_names
from turret.analysis.metrics import final_return, read_curve
from turret.envs.registry import list_robots
from turret.errors import CheckpointError, ConfigError
from turret.experiments.zoo import (
    ZOO_DIR,
    evaluate_entry,
    export_run,
    list_zoo,
    network_preset,
    recommended,
    robots_driven,
    table_lines,
)
from turret.experiments.zoo_card import card_markdown
from turret.nn.nervenet import NerveNetPolicy
from turret.nn.structured import TurretPolicy

ENTRIES = list_zoo()
ROBOTS = [name for name, _ in list_robots()]
PLAIN = ("Centipede-4", "Centipede-6", "Hopper", "HalfCheetah", "Ant")


def _meta(name: str) -> dict:
    return json.loads((ZOO_DIR / name / "model.json").read_text())


def test_the_demo_transfers_from_one_source_the_recommended_centipede_6():
    """The demo's transfer (preset finetune) starts the target as one source and mixes in
    none; its default names just that one, the entry ``Centipede-6`` names."""
    from turret.experiments.demo import DemoConfig, demo_runs, demo_sources

    cfg = DemoConfig()
    assert demo_sources(cfg) == (recommended()["Centipede-6"],) == ("Centipede-6-pjl2m-tkl",)
    (_, transfer), _ = demo_runs(cfg).values()
    assert transfer.sources == demo_sources(cfg) and transfer.init_target
    assert transfer.p_start == 1.0  # p = 1 from the start: no source is mixed in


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
        # before presets existed, i.e. with the paper's network)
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
    robot = entry.get("robots", [entry["env"]])[0]  # a robot set's entry: its first robot
    kwargs = meta["env"].get("env_kwargs") or {}
    obs_mode = "flat" if entry["method"] == "ppo" else "graph"
    env = turret.make(robot, obs_mode=obs_mode, **kwargs)
    if "robots" in entry:
        policy = policy.for_morphology(env.unwrapped.morphology)
    obs, _ = env.reset(seed=0)
    with torch.no_grad():
        action = policy.distribution(torch.from_numpy(obs)[None]).mean
    assert action.shape == (1, env.action_space.shape[0]) and torch.isfinite(action).all()


@pytest.mark.parametrize("entry", ENTRIES, ids=[e["name"] for e in ENTRIES])
def test_card_is_its_zoo_json_and_its_numbers_are_its_evaluation(entry):
    name = entry["name"]
    assert (ZOO_DIR / name / "card.md").read_text() == card_markdown(entry)
    ev = entry["eval"]
    # the evaluation is of these weights, 16 episodes each way, from the recorded command
    assert ev["tensors_sha256"] == _meta(name)["tensors_sha256"]
    assert ev["episodes"] == 16 and ev["command"].endswith(f"--evaluate {name}")
    robots = entry.get("robots")  # a robot set's entry is evaluated on each of its robots
    for modes in ev["robots"].values() if robots else [ev]:
        for mode in ("deterministic", "sampled"):
            returns = modes[mode]["returns"]
            assert len(returns) == 16
            assert modes[mode]["mean"] == round(float(np.mean(returns)), 1)
            assert modes[mode]["std"] == round(float(np.std(returns)), 1)
            row = f"{modes[mode]['mean']:.1f} ± {modes[mode]['std']:.1f} | {min(returns):.1f} |"
            assert row in card_markdown(entry)
    own = robots or [entry["env"]]
    assert entry["drives"][: len(own)] == own
    assert set(entry["drives"]) - set(own) <= set(ROBOTS)
    per_joint = entry["method"] == "turret" and entry.get("action_decoder", "global") != "global"
    if per_joint:  # a per-joint decoder acts on every robot's graph
        assert set(entry["drives"]) == set(ROBOTS) | set(own)
    elif entry["method"] == "turret":  # the global decoder: robots with as many actions
        actions = {r: turret.make(r).action_space.shape for r in entry["drives"]}
        assert set(actions.values()) == {actions[entry["env"]]}
    elif entry["method"] == "ppo":  # an MLP on the flat observation: its own robot
        assert entry["drives"] == [entry["env"]]


def _skip_on_another_platform(ev: dict) -> None:
    """The numbers repeat bit for bit with the libraries and CPU kernels that measured them;
    elsewhere single episodes can end at other steps (docs/zoo.md)."""
    from turret.persist.provenance import cpu_info, library_versions

    code = ev["code_version"]
    here = (library_versions(), cpu_info()["torch_capability"])
    if here != (code["libraries"], code["cpu"]["torch_capability"]):
        pytest.skip(f"evaluated with {code['libraries']}, {code['cpu']}; here {here}")


@pytest.mark.parametrize("name", ["Hopper-mlp", "Hopper-nervenet"])
def test_an_entry_evaluates_again_to_its_cards_numbers(name):
    """The stored evaluation is what ``evaluate_entry`` measures on the entry's files (the
    cheapest entries here; every entry: the slow test below)."""
    entry = json.loads((ZOO_DIR / name / "zoo.json").read_text())
    assert robots_driven(name) == entry["drives"]
    _skip_on_another_platform(entry["eval"])
    again = evaluate_entry(name)
    for mode in ("deterministic", "sampled"):
        assert again[mode] == entry["eval"][mode], mode


@pytest.mark.slow
@pytest.mark.parametrize("entry", ENTRIES, ids=[e["name"] for e in ENTRIES])
def test_every_entry_evaluates_again_to_its_cards_numbers(entry):
    _skip_on_another_platform(entry["eval"])
    again = evaluate_entry(entry["name"])
    for key in ("robots",) if "robots" in entry["eval"] else ("deterministic", "sampled"):
        assert again[key] == entry["eval"][key], key


def test_plain_names_name_each_robots_recommended_per_joint_local_entry():
    names = zoo_names()
    assert tuple(names) == PLAIN
    for plain, entry in recommended().items():
        record = json.loads((ZOO_DIR / entry / "zoo.json").read_text())
        assert record["env"] == plain and record["method"] == "turret"
        assert record["action_decoder"] == "per_joint_local"
        # what the name meant before is still in the zoo, byte for byte
        for before in names[plain]["before"]:
            assert _meta(before["entry"])["tensors_sha256"] == before["tensors_sha256"]
            assert before["entry"] == f"{plain}-paper1m" and network_preset(_meta(before["entry"]))
            assert not (ZOO_DIR / plain).exists()  # the plain name is no folder any more


def test_an_old_name_resolves_to_the_recommended_entry_with_a_one_line_notice(monkeypatch, caplog):
    monkeypatch.setattr(loading, "_noticed", set())
    with caplog.at_level(logging.WARNING, logger="turret.algos.loading"):
        assert resolve_source("Hopper") == ZOO_DIR / "Hopper-pjl2m-tkl"
        assert resolve_source("Hopper") == ZOO_DIR / "Hopper-pjl2m-tkl"
    (notice,) = caplog.records  # once per name and process
    text = notice.getMessage()
    assert "\n" not in text and "Hopper-pjl2m-tkl" in text and "Hopper-paper1m" in text


@pytest.mark.parametrize("entry", ENTRIES, ids=[e["name"] for e in ENTRIES])
def test_every_entry_name_resolves_to_its_own_folder_without_a_notice(entry, caplog):
    with caplog.at_level(logging.WARNING, logger="turret.algos.loading"):
        assert resolve_source(entry["name"]) == ZOO_DIR / entry["name"]
    assert caplog.records == []


def test_an_unknown_source_names_the_robots_and_the_full_list():
    with pytest.raises(CheckpointError, match=r"Centipede-4, Centipede-6, .*turret zoo --all"):
        resolve_source("Nope")


def test_a_saved_run_means_the_entry_it_recorded_or_before_records_the_old_one():
    paper, now = _meta("Hopper-paper1m"), _meta("Hopper-pjl2m-tkl")
    # no record: a run saved before runs recorded their sources
    assert recorded_source("Hopper", None)["entry"] == "Hopper-paper1m"
    assert recorded_source("Centipede-6-pj", None)["entry"] == "Centipede-6-pj"
    # a record: the entry holding the recorded weights, whatever it is called now
    record = {"entry": "Hopper", "zoo": True, "tensors_sha256": paper["tensors_sha256"]}
    assert recorded_source("Hopper", record)["entry"] == "Hopper-paper1m"
    record["tensors_sha256"] = now["tensors_sha256"]
    assert recorded_source("Hopper", record)["entry"] == "Hopper-pjl2m-tkl"
    with pytest.raises(CheckpointError, match="no zoo entry holds those weights"):
        recorded_source("Hopper", {**record, "tensors_sha256": "0" * 64})
    run_dir = {"entry": "runs/src", "zoo": False, "tensors_sha256": "1" * 64}
    assert recorded_source("runs/src", run_dir) == run_dir  # its checkpoint holds the weights


def _turret():
    from turret.algos.policy import get_method

    return get_method("turret")


def _saved_run(tmp_path, init_from, record=True, **model):
    """A run directory whose config.json is the one a run with ``init_from`` writes (without
    ``resolved_sources`` when not ``record``: as saved before runs recorded them)."""
    from turret.algos.run_setup import run_config_dict
    from turret.nn.structured import StructuredConfig
    from turret.persist.config import RunConfig

    cfg = RunConfig(env="Hopper", method="turret", init_from=init_from, run_dir=tmp_path / "run")
    model_cfg = StructuredConfig(**model)
    full, compare = run_config_dict(cfg, _turret(), model_cfg)
    if not record:
        del full["resolved_sources"]
    cfg.resolved_run_dir.mkdir()
    (cfg.resolved_run_dir / "config.json").write_text(json.dumps({**full, "compare": compare}))
    return cfg, model_cfg


def test_an_old_run_named_by_a_plain_name_continues_only_under_its_old_entry(tmp_path):
    import dataclasses

    from turret.algos.run_setup import check_same_run, run_config_dict

    cfg, model_cfg = _saved_run(tmp_path, "Hopper", record=False, preset="paper")
    saved = json.loads((cfg.resolved_run_dir / "config.json").read_text())
    assert saved["compare"]["run"]["init_from"] == "Hopper"
    old = dataclasses.replace(cfg, init_from="Hopper-paper1m")
    check_same_run(old, model_cfg, "differs", "fix")  # the same policy under its new name
    with pytest.raises(ConfigError, match=r"(?s)differs.*started from zoo entry 'Hopper-paper1m'"):
        check_same_run(cfg, model_cfg, "differs", "fix")  # "Hopper" now means another one
    with pytest.raises(ConfigError, match="differs"):  # another policy under another name
        check_same_run(
            dataclasses.replace(cfg, init_from="Hopper-mlp"), model_cfg, "differs", "fix"
        )
    # --resume compares the same way
    resume = dataclasses.replace(old, resume=True)
    _, compare = run_config_dict(resume, _turret(), model_cfg)
    assert compare["run"]["init_from"] == "Hopper"
    with pytest.raises(ConfigError, match=r"--resume .*Hopper-paper1m"):
        run_config_dict(dataclasses.replace(cfg, resume=True), _turret(), model_cfg)


def test_a_recorded_run_keeps_its_entry_and_refuses_one_whose_weights_changed(tmp_path):
    from turret.algos.run_setup import check_same_run

    cfg, model_cfg = _saved_run(tmp_path, "Hopper")
    path = cfg.resolved_run_dir / "config.json"
    saved = json.loads(path.read_text())
    record = saved["resolved_sources"]["Hopper"]
    assert record == {
        "entry": "Hopper-pjl2m-tkl",
        "zoo": True,
        "tensors_sha256": _meta("Hopper-pjl2m-tkl")["tensors_sha256"],
    }
    check_same_run(cfg, model_cfg, "differs", "fix")
    # the entry re-exported with other weights: the run cannot go on from its source
    saved["resolved_sources"]["Hopper"]["tensors_sha256"] = "0" * 64
    path.write_text(json.dumps(saved))
    with pytest.raises(CheckpointError, match="no zoo entry holds those weights"):
        check_same_run(cfg, model_cfg, "differs", "fix")


def test_a_run_records_its_init_from_source_and_checksum(tmp_path):
    from turret.cli import main

    run = tmp_path / "run"
    main(["train", "--env", "Hopper", "--method", "turret", "--total-timesteps", "64",
          "--num-envs", "2", "--ppo.steps-per-update", "32", "--ppo.num-minibatches", "1",
          "--ppo.update-epochs", "1", "--model.preset", "paper", "--init-from", "Hopper-paper1m",
          "--run-dir", str(run)])  # fmt: skip
    sha = _meta("Hopper-paper1m")["tensors_sha256"]
    report = json.loads((run / "init_from.json").read_text())
    assert report["source_entry"] == "Hopper-paper1m" and report["source_tensors_sha256"] == sha
    config = json.loads((run / "config.json").read_text())
    assert config["resolved_sources"] == {
        "Hopper-paper1m": {"entry": "Hopper-paper1m", "zoo": True, "tensors_sha256": sha}
    }


def test_a_transfer_start_records_its_source_entry_and_checksum():
    from turret.algos.policy import EnvInfo
    from turret.transfer.config import TransferConfig
    from turret.transfer.sources import make_transfer_policy

    m = turret.make("Hopper").unwrapped.morphology
    info = EnvInfo("Hopper", (m.num_nodes, m.feature_dim), m.num_actuators, m)
    policy = make_transfer_policy(info, TransferConfig(sources=("Hopper-pjl2m-tkl",)))
    report = policy.init_report
    assert report["source"] == report["source_entry"] == "Hopper-pjl2m-tkl"
    assert report["source_tensors_sha256"] == _meta("Hopper-pjl2m-tkl")["tensors_sha256"]


def test_zoo_lists_the_recommended_entries_on_one_screen_and_every_entry_with_all():
    lines = table_lines()
    assert len(lines) <= 24 and max(map(len, lines)) <= 100
    rows = lines[1 : 1 + len(PLAIN)]
    for plain, row in zip(recommended(), rows, strict=True):
        entry = json.loads((ZOO_DIR / recommended()[plain] / "zoo.json").read_text())
        ev = entry["eval"]["deterministic"]
        assert row.split()[:2] == [plain, entry["name"]] and f"{ev['mean']:.1f} ±" in row
    assert f"{len(ENTRIES) - len(PLAIN)} more (" in "\n".join(lines)
    every = table_lines(every=True)
    assert [r.split()[0] for r in every[1 : 1 + len(ENTRIES)]] == [e["name"] for e in ENTRIES]


def _run_of_first_entry(tmp_path, run_config):
    """A run directory holding the first zoo entry's files and ``{"run": run_config}``."""
    src = ZOO_DIR / "Ant-paper1m"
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
    paper = json.loads((ZOO_DIR / "Ant-paper1m" / "zoo.json").read_text())
    assert record["steps"] == paper["steps"] and record["final_return"] == paper["final_return"]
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
