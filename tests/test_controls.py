"""The noise-source control: an untrained policy saved like a trained one (``turret untrained``)."""

from __future__ import annotations

import pytest
import torch
from test_presets import _info  # same folder (rootdir on sys.path)

from turret.algos.loading import load_policy
from turret.cli import main
from turret.experiments.zoo import ZOO_DIR
from turret.nn.structured import StructuredConfig
from turret.transfer.config import TransferConfig
from turret.transfer.sources import make_transfer_policy


def test_untrained_source_is_the_zoo_architecture_with_random_weights(tmp_path, capsys):
    out = tmp_path / "noise"
    argv = ["untrained", "--env", "Centipede-4", "--run-dir", str(out), "--seed", "3",
            "--normaliser-from", "Centipede-4-paper1m", "--model.preset", "paper"]  # fmt: skip
    main(argv)
    noise, meta = load_policy(out)
    zoo, _ = load_policy(ZOO_DIR / "Centipede-4-paper1m")
    assert meta["global_step"] == 0 and meta["untrained"]["seed"] == 3
    zoo_state, noise_state = zoo.state_dict(), noise.state_dict()
    assert {k: v.shape for k, v in zoo_state.items()} == {
        k: v.shape for k, v in noise_state.items()
    }
    for key, value in noise_state.items():
        same = torch.equal(value, zoo_state[key])
        if key.startswith("obs_normalizer."):  # only the weights differ from the trained one
            assert same, key
        elif key.endswith("weight") and value.numel() > 1:
            assert not same, key
    # the same seed gives the same network; a used directory is refused
    main([*argv[:4], str(tmp_path / "again"), *argv[5:]])
    again, _ = load_policy(tmp_path / "again")
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in noise_state.items())
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(argv)
    assert "already holds a policy" in capsys.readouterr().err
    # it stands in for a source like a trained one
    policy = make_transfer_policy(
        _info("Centipede-6"),
        TransferConfig(
            sources=(str(out), "Centipede-4-paper1m"), target=StructuredConfig(preset="paper")
        ),
    )
    assert len(policy.sources) == 2


def test_log_std_from_copies_the_trained_std_and_refuses_another_robot(tmp_path, capsys):
    base = ["untrained", "--env", "Centipede-4", "--model.preset", "paper"]
    main([*base, "--run-dir", str(tmp_path / "std"), "--log-std-from", "Centipede-4-paper1m"])
    noise, meta = load_policy(tmp_path / "std")
    zoo, _ = load_policy(ZOO_DIR / "Centipede-4-paper1m")
    assert torch.equal(noise.log_std, zoo.log_std) and float(zoo.log_std.mean()) < -0.5
    assert meta["untrained"]["log_std_from"] == "Centipede-4-paper1m"
    assert not torch.equal(noise.obs_normalizer.mean, zoo.obs_normalizer.mean)  # not asked
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main([*base, "--run-dir", str(tmp_path / "bad"), "--log-std-from", "Centipede-6-paper1m"])
    assert "needs a policy of the same robot" in capsys.readouterr().err
