"""Transfer presets (``--preset``) and ``init_target``: the target starts from a source."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from tests.test_presets import _tiny_turret
from tests.test_transfer import SIZES, _info, _save_source
from turret.algos.ppo import train
from turret.errors import ConfigError
from turret.nn.structured import StructuredConfig
from turret.persist.checkpoint import policy_meta, save_policy
from turret.persist.config import PPOConfig, field_defaults, from_dict, to_dict
from turret.transfer.config import TRANSFER_PRESETS, TransferConfig
from turret.transfer.sources import load_source, make_transfer_policy
from turret.transfer.start import nearest_source

PJ = StructuredConfig(action_decoder="per_joint", **SIZES)


def test_presets_fill_only_the_fields_left_unset():
    for name, values in TRANSFER_PRESETS.items():
        cfg = TransferConfig(sources=("x",), preset=name)
        assert {k: getattr(cfg, k) for k in values} == values
        flipped = TransferConfig(sources=("x",), preset=name, init_target=not values["init_target"])
        assert flipped.init_target is not values["init_target"]
        assert flipped.p_ramp_fraction == values["p_ramp_fraction"]
    paper = TRANSFER_PRESETS["paper"]
    assert paper["p_start"] == 0.0 and paper["lateral"] == "convex"
    assert not (paper["mix_output"] or paper["init_target"] or paper["adapters"])


def test_unknown_preset_names_the_choices():
    with pytest.raises(ConfigError, match=r"unknown transfer preset 'papr'.*paper"):
        TransferConfig(sources=("x",), preset="papr")


def test_a_config_saved_before_presets_reads_as_the_paper_formula():
    old = to_dict(TransferConfig(sources=("x",), preset="paper"))
    for key in ("preset", "init_target"):
        del old[key]
    assert from_dict(TransferConfig, old) == TransferConfig(sources=("x",), preset="paper")
    defaults = field_defaults(TransferConfig)  # what RunDir.prepare fills in on --resume
    assert defaults["preset"] == "paper" and defaults["init_target"] is False
    # a user's config (a spec) without the key is today's default, not the legacy one
    assert from_dict(TransferConfig, {"sources": ["x"]}, saved=False) == TransferConfig(
        sources=("x",)
    )


def test_nearest_source_by_number_of_actions_first_on_a_tie(tmp_path):
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    actions = [load_source(p)[0].log_std.numel() for p in (c4, c6)]
    assert actions == [10, 16]
    assert nearest_source(actions, 16) == 1 and nearest_source(actions, 22) == 1
    assert nearest_source(actions, 10) == 0 and nearest_source(actions, 13) == 0  # tie


def test_init_target_copies_the_nearest_source_and_reports_it(tmp_path):
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    cfg = TransferConfig(sources=(c4, c6), preset="paper", init_target=True, target=PJ)
    policy = make_transfer_policy(_info("Centipede-8"), cfg)
    source = load_source(c6)[0]
    src_state = source.state_dict()
    for key, value in policy.target.state_dict().items():
        if key != "log_std":  # per joint: one log-std per action, its mean on a new robot
            torch.testing.assert_close(value, src_state[key], rtol=0, atol=0)
    assert torch.allclose(policy.target.log_std, source.log_std.mean().expand(22))
    assert policy.init_report["source"] == c6 and not policy.init_report["fresh"]
    plain = make_transfer_policy(_info("Centipede-8"), dataclasses.replace(cfg, init_target=False))
    assert plain.init_report is None
    assert not torch.equal(plain.target.actor.F_out.layers[0].weight, src_state[_first(src_state)])


def _first(state: dict) -> str:
    return next(k for k in state if k.startswith("actor.F_out.layers.0.weight"))


def test_a_run_with_init_target_writes_init_from_json_and_an_explicit_init_from_wins(tmp_path):
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    cfg = TransferConfig(sources=(c4, c6), preset="paper", init_target=True, target=PJ)
    train(_tiny_turret(tmp_path / "auto", env="Centipede-8", method="turret-transfer"), cfg)
    report = json.loads((tmp_path / "auto" / "init_from.json").read_text())
    assert report["source"] == c6 and "actor.G.F_in.layers.0.weight" in report["copied"]
    run = _tiny_turret(tmp_path / "explicit", env="Centipede-8", method="turret-transfer")
    train(dataclasses.replace(run, init_from=c4), cfg)
    report = json.loads((tmp_path / "explicit" / "init_from.json").read_text())
    assert report["source"] == c4
    # --init-std-scale reaches the transfer's target network (its log-std is the start's)
    train(dataclasses.replace(run, run_dir=tmp_path / "narrow", init_std_scale=0.5), cfg)
    report = json.loads((tmp_path / "narrow" / "init_from.json").read_text())
    c6_std = float(load_source(c6)[0].log_std.detach().mean().exp())  # one value for all 22 joints
    assert report["source"] == c6 and report["std_scale"] == f"x0.5: mean std {c6_std / 2:.3f}"


def test_the_default_preset_is_fine_tuning_from_the_nearest_source(tmp_path):
    """``finetune``: the target starts as the nearest source and p = 1 from the start, so
    the policy is the target alone (the sources are never run) and it equals a network
    fine-tuned from that source with ``--init-from``."""
    from turret.nn.structured import make_turret_policy

    assert TransferConfig(sources=("x",)).preset == "finetune"
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    cfg = TransferConfig(sources=(c4, c6), target=PJ)
    assert cfg.p_start == 1.0 and cfg.init_target and not cfg.mix_output
    policy = make_transfer_policy(_info("Centipede-8"), cfg)
    policy.set_training_progress(0.0)
    assert policy.independent
    fine_tuned = make_turret_policy(_info("Centipede-8"), PJ)
    fine_tuned.initialise_from(load_source(c6)[0])
    reference = fine_tuned.state_dict()
    assert all(torch.equal(v, reference[k]) for k, v in policy.target.state_dict().items())
    obs = torch.randn(5, *_info("Centipede-8").obs_shape)
    for source in policy.sources:  # a source that ran would raise here
        source.actor = source.critic = None
    with torch.no_grad():
        mine, theirs = policy.distribution(obs), fine_tuned.distribution(obs)
    torch.testing.assert_close(mine.mean, theirs.mean, rtol=0, atol=0)
    torch.testing.assert_close(mine.stddev, theirs.stddev, rtol=0, atol=0)


def test_finetune_uses_the_adaptive_rate_only_for_a_start_on_its_own_robot(tmp_path):
    from turret.algos.run_setup import effective_run

    kl = TRANSFER_PRESETS["finetune"]["own_robot_kl"]
    assert kl > 0 and TRANSFER_PRESETS["paper"]["own_robot_kl"] == 0
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    cfg = TransferConfig(sources=(c4, c6), target=PJ)

    def rate(env, model=cfg, **kw):
        run = _tiny_turret(tmp_path / "run", env=env, method="turret-transfer", **kw)
        return effective_run(run, model).ppo.adaptive_kl

    assert rate("Centipede-8") is None  # a new robot: PPO's rate (the nearest is Centipede-6)
    assert rate("Centipede-6") == kl  # the nearest source is the target's own robot
    assert rate("Centipede-6-v0") == kl  # the same robot under another spelling
    assert rate("Centipede-4") == kl
    assert rate("Centipede-6", env_kwargs='{"ctrl_cost_weight": 0.1}') is None  # another task
    assert rate("Centipede-6", init_from=c4) is None  # the start is Centipede-4's policy
    assert rate("Centipede-8", init_from=c4) is None
    assert rate("Centipede-6", model=dataclasses.replace(cfg, own_robot_kl=0.0)) is None
    assert rate("Centipede-6", model=TransferConfig(sources=(c6,), preset="paper")) is None
    no_start = TransferConfig(sources=(c6,), preset="paper", own_robot_kl=kl, target=PJ)
    assert rate("Centipede-6", model=no_start) is None  # a fresh target starts as nothing
    ppo = PPOConfig(steps_per_update=128, num_minibatches=2, update_epochs=2)
    given = dataclasses.replace(ppo, adaptive_kl=kl / 2)
    assert rate("Centipede-6", ppo=given) == kl / 2  # --ppo.adaptive-kl wins
    with pytest.raises(ConfigError, match="--own-robot-kl 0 to warm up"):
        rate("Centipede-6", ppo=dataclasses.replace(ppo, lr_warmup=3))
    assert rate("Centipede-8", ppo=dataclasses.replace(ppo, lr_warmup=3)) is None
    # the own robot's source listed after another task's with its number of actions: the
    # nearest source is the first of them, which is not the target's robot
    other = tmp_path / "other_task"
    other.mkdir()
    info = dataclasses.replace(_info("Centipede-6"), env_kwargs={"ctrl_cost_weight": 0.1})
    policy = load_source(c6)[0]
    save_policy(other / "model", policy, policy_meta("turret", PJ, info, "graph"))
    assert rate("Centipede-6", model=TransferConfig(sources=(str(other), c6))) is None
    assert rate("Centipede-6", model=TransferConfig(sources=(c6, str(other)))) == kl


def test_a_self_transfer_records_its_adaptive_rate_and_resumes(tmp_path):
    from tests.test_presets import _rows, train_killed_and_resumed

    kl = TRANSFER_PRESETS["finetune"]["own_robot_kl"]
    c6 = _save_source(tmp_path, "Centipede-6", PJ, seed=6)
    cfg = TransferConfig(sources=(c6,), target=PJ)

    def make_run(run_dir, **kw):
        return _tiny_turret(run_dir, env="Centipede-6", method="turret-transfer", **kw)

    train_killed_and_resumed(tmp_path, make_run, cfg, kill_at=2)  # the same command resumes
    assert _rows(tmp_path / "killed") == _rows(tmp_path / "full")
    saved = json.loads((tmp_path / "killed" / "config.json").read_text())
    assert saved["run"]["ppo"]["adaptive_kl"] == kl and saved["model"]["own_robot_kl"] == kl
    # PPO's rate anneals (3e-4 * (1 - k / 4) at update k); the adaptive one is not annealed
    train(make_run(tmp_path / "off"), dataclasses.replace(cfg, own_robot_kl=0.0))
    annealed = [3e-4 * (1 - k / 4) for k in range(4)]
    for run_dir, anneals in (("off", True), ("full", False)):
        rates = [float(r["charts/learning_rate"]) for r in _rows(tmp_path / run_dir)]
        assert (rates == pytest.approx(annealed)) is anneals


def test_finetune_scales_the_std_of_a_start_on_a_new_robot_only(tmp_path):
    from turret.algos.run_setup import effective_run

    scale = TRANSFER_PRESETS["finetune"]["new_robot_std_scale"]
    assert 0 < scale < 1 and TRANSFER_PRESETS["paper"]["new_robot_std_scale"] == 1.0
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    cfg = TransferConfig(sources=(c4, c6), target=PJ)

    def std_scale(env, model=cfg, **kw):
        run = _tiny_turret(tmp_path / "run", env=env, method="turret-transfer", **kw)
        effective = effective_run(run, model)
        assert effective_run(effective, model) == effective  # idempotent, as a resume needs
        return effective.init_std_scale

    assert std_scale("Centipede-8") == scale  # the start is Centipede-6's policy
    assert std_scale("Centipede-6") == 1.0  # its own robot: the source's std
    assert std_scale("Centipede-4") == 1.0
    assert std_scale("Centipede-6", init_from=c4) == scale  # Centipede-4's policy
    assert std_scale("Centipede-8", init_std_scale=0.4) == 0.4  # an explicit scale wins
    assert std_scale("Centipede-6", init_std_scale=0.4) == 0.4
    assert std_scale("Centipede-8", model=dataclasses.replace(cfg, new_robot_std_scale=1.0)) == 1
    paper = TransferConfig(sources=(c4, c6), preset="paper", target=PJ)
    assert std_scale("Centipede-8", model=paper) == 1.0  # the paper's target starts fresh
    fresh = TransferConfig(sources=(c6,), preset="paper", new_robot_std_scale=0.5, target=PJ)
    assert std_scale("Centipede-8", model=fresh) == 1.0  # nothing to scale without a start
    with pytest.raises(ConfigError, match="new_robot_std_scale must be positive"):
        TransferConfig(sources=("x",), new_robot_std_scale=0.0)


def test_a_finetune_on_a_new_robot_starts_at_the_scaled_std_and_resumes(tmp_path):
    from tests.test_presets import _rows, train_killed_and_resumed

    scale = TRANSFER_PRESETS["finetune"]["new_robot_std_scale"]
    c4, c6 = (_save_source(tmp_path, f"Centipede-{n}", PJ, seed=n) for n in (4, 6))
    cfg = TransferConfig(sources=(c4, c6), target=PJ)

    def make_run(run_dir, **kw):
        return _tiny_turret(run_dir, env="Centipede-8", method="turret-transfer", **kw)

    train_killed_and_resumed(tmp_path, make_run, cfg, kill_at=2)  # the same command resumes
    assert _rows(tmp_path / "killed") == _rows(tmp_path / "full")
    saved = json.loads((tmp_path / "full" / "config.json").read_text())
    assert saved["run"]["init_std_scale"] == scale
    assert saved["model"]["new_robot_std_scale"] == scale
    report = json.loads((tmp_path / "full" / "init_from.json").read_text())
    c6_std = float(load_source(c6)[0].log_std.detach().mean().exp())  # all 22 joints start at it
    assert report["source"] == c6
    assert report["std_scale"] == f"x{scale:g}: mean std {c6_std * scale:.3f}"


@pytest.mark.parametrize(
    ("field", "before"),
    [("own_robot_kl", 0.0), ("new_robot_std_scale", 1.0)],  # PPO's rate; the source's std
)
def test_a_finetune_config_saved_before_a_field_reads_as_it_trained(field, before):
    old = to_dict(TransferConfig(sources=("x",)))
    del old[field]
    assert getattr(from_dict(TransferConfig, old), field) == before
    assert field_defaults(TransferConfig)[field] == before  # a resume's missing key
    today = from_dict(TransferConfig, {"sources": ["x"]}, saved=False)
    assert getattr(today, field) == TRANSFER_PRESETS["finetune"][field] != before


def test_mixing_options_without_mixing_are_refused():
    for kw in ({"mix_output": True}, {"weighting": "performance"}, {"omega_temperature": 0.5}):
        with pytest.raises(ConfigError, match=r"only act\(s\) while p < 1.*--preset paper"):
            TransferConfig(sources=("x",), **kw)
        assert TransferConfig(sources=("x",), preset="paper", **kw).p_start == 0.0
        assert TransferConfig(sources=("x",), p_start=0.2, **kw).init_target  # finetune + mix


def test_every_transfer_option_of_the_command_reaches_the_config():
    from turret.cli.training import TransferCommand, transfer_config

    # A value of each option that differs from the paper preset's (and from the default).
    given = {
        "preset": "paper", "weighting": "performance", "p_start": 0.3, "p_ramp_fraction": 0.2,
        "omega_temperature": 0.5, "omega_distance": "relative", "mix_output": True,
        "lateral": "additive", "adapters": True, "learn_p": True, "init_target": True,
        "own_robot_kl": 0.02, "new_robot_std_scale": 0.5, "eps": 1e-6, "perf_episodes": 2,
        "perf_max_steps": 50, "perf_temperature": 0.5,
    }  # fmt: skip
    model = StructuredConfig(hidden=16)
    cfg = transfer_config(TransferCommand(env="Hopper", source=("a", "b"), model=model, **given))
    assert cfg.sources == ("a", "b") and cfg.target == model
    assert {k: getattr(cfg, k) for k in given} == given
    # the distillation acts beside a target that acts alone (p = 1), so on another preset
    kick = {
        "preset": "multi", "start_rule": "nearest", "rank_episodes": 3, "kickstart": 0.5,
        "kickstart_fraction": 0.3, "kickstart_omega": "value",
    }  # fmt: skip
    cfg = transfer_config(TransferCommand(env="Hopper", source=("a",), model=model, **kick))
    assert {k: getattr(cfg, k) for k in kick} == kick
    # the options of the command that configure TURRET's transfer are all covered above
    from turret.cli.training import _TURRET_ONLY

    assert set(_TURRET_ONLY) - {"init_from", "init_std_scale", "model"} == set(given) | set(kick)
    from turret.cli.training import _transfer_run

    run = _transfer_run(TransferCommand(env="Hopper", init_from="a", init_std_scale=0.4))
    assert (run.init_from, run.init_std_scale) == ("a", 0.4)  # the start's options reach the run
