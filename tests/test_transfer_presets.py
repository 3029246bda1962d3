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
from turret.persist.config import field_defaults, from_dict, to_dict
from turret.transfer.config import TRANSFER_PRESETS, TransferConfig
from turret.transfer.sources import load_source, make_transfer_policy, nearest_source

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
    sources = [load_source(p)[0] for p in (c4, c6)]  # 10 and 16 actions
    assert nearest_source(sources, 16) == 1 and nearest_source(sources, 22) == 1
    assert nearest_source(sources, 10) == 0 and nearest_source(sources, 13) == 0  # tie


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
    }  # fmt: skip
    model = StructuredConfig(hidden=16)
    cfg = transfer_config(TransferCommand(env="Hopper", source=("a", "b"), model=model, **given))
    assert cfg.sources == ("a", "b") and cfg.target == model
    assert {k: getattr(cfg, k) for k in given} == given
    # the options of the command that configure TURRET's transfer are all covered above
    from turret.cli.training import _TURRET_ONLY

    assert set(_TURRET_ONLY) - {"init_from", "model"} == set(given)
