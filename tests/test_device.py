"""``--device``: resolved before anything is written, and a CPU run is the same under auto."""

from __future__ import annotations

import pytest
import torch

from tests.test_experiments import _grid_metrics
from turret.algos.ppo import train
from turret.algos.run_setup import resolve_device
from turret.errors import ConfigError
from turret.persist.config import PPOConfig, RunConfig


def test_auto_takes_a_gpu_only_where_torch_sees_one():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device("cpu").type == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_is_a_clear_error_before_the_run_directory(tmp_path):
    cfg = RunConfig(env="Hopper", method="ppo", device="cuda", run_dir=tmp_path / "run")
    with pytest.raises(ConfigError, match=r"sees no CUDA GPU.*--device cpu"):
        train(cfg)
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="auto would pick the GPU")
@pytest.mark.parametrize("method", ["ppo", "turret-transfer"])
def test_device_is_an_execution_field_and_auto_trains_like_cpu_here(tmp_path, method):
    from turret.transfer.config import TransferConfig

    model = (
        TransferConfig(sources=("Centipede-4-pjl",), preset="paper")  # the default network
        if method == "turret-transfer"
        else None
    )
    ppo = PPOConfig(steps_per_update=64, num_minibatches=2, update_epochs=2)
    common = dict(env="Centipede-4", method=method, total_timesteps=3 * 64, num_envs=2, ppo=ppo)
    for device in ("cpu", "auto"):
        train(
            RunConfig(run_dir=tmp_path / device / f"x__s{device}", device=device, **common), model
        )
    cpu, auto = (_grid_metrics(tmp_path / d) for d in ("cpu", "auto"))
    assert list(cpu.values()) == list(auto.values())
    # a run may resume with another --device (it does not change what the run is)
    resumed = RunConfig(run_dir=tmp_path / "cpu" / "x__scpu", device="auto", resume=True, **common)
    assert train(resumed, model).metrics == []  # already complete, and accepted
