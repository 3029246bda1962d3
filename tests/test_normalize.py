"""Running normalisers: observation statistics and reward scaling, against direct formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from turret.algos.normalize import RewardScaler, RunningNorm


def test_running_norm_equals_the_statistics_of_all_data_seen():
    gen = torch.Generator().manual_seed(0)
    norm = RunningNorm((3,))
    chunks = [torch.randn(n, 3, generator=gen) * 2 + 5 for n in (7, 1, 30, 4)]
    for c in chunks:
        norm.update(c)
    data = torch.cat(chunks).double()
    # the prior (mean 0, var 1, count 1e-4) weighs 1e-4 / 42 of the result
    torch.testing.assert_close(norm.mean, data.mean(0), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(norm.var, data.var(0, unbiased=False), rtol=1e-4, atol=1e-4)
    x = torch.tensor([[5.0, 5.0, 100.0]])
    expected = ((x.double() - norm.mean) / torch.sqrt(norm.var + 1e-8)).clamp(-10, 10).float()
    torch.testing.assert_close(norm(x), expected)
    assert norm(x)[0, 2] == 10.0  # clipped


def test_reward_scaler_by_hand():
    scaler = RewardScaler(num_envs=2, gamma=0.5, clip=10.0, eps=0.0)
    scaler.mean, scaler.var, scaler.count = 0.0, 1.0, 0.0  # no prior: plain statistics
    out1 = scaler(np.array([1.0, 3.0]), np.array([False, True]))
    # returns [1, 3]: var 1 -> rewards / 1; env 1's return resets after its episode ended
    np.testing.assert_allclose(out1, [1.0, 3.0])
    np.testing.assert_allclose(scaler.returns, [1.0, 0.0])
    out2 = scaler(np.array([2.0, 2.0]), np.array([False, False]))
    # returns 0.5 * [1, 0] + [2, 2] = [2.5, 2]; all returns so far: 1, 3, 2.5, 2
    seen = np.array([1.0, 3.0, 2.5, 2.0])
    assert scaler.var == pytest.approx(seen.var())
    np.testing.assert_allclose(out2, np.array([2.0, 2.0]) / math.sqrt(seen.var()), rtol=1e-6)
    assert out2.dtype == np.float32


def test_reward_scaler_clips_refuses_nan_and_round_trips():
    scaler = RewardScaler(num_envs=3, gamma=0.99, clip=2.0)
    for _ in range(5):
        scaler(np.array([0.1, -0.1, 0.0]), np.zeros(3, dtype=bool))
    assert np.abs(scaler(np.array([1e6, -1e6, 0.0]), np.zeros(3, dtype=bool))).max() == 2.0
    copy = RewardScaler(num_envs=3, gamma=0.99, clip=2.0)
    copy.load_state_dict(scaler.state_dict())
    step = (np.array([0.3, 0.2, -0.4]), np.array([True, False, False]))
    np.testing.assert_array_equal(copy(*step), scaler(*step))
    np.testing.assert_array_equal(copy.returns, scaler.returns)
    with pytest.raises(ValueError, match="non-finite reward"):
        scaler(np.array([np.nan, 0.0, 0.0]), np.zeros(3, dtype=bool))


def test_running_norm_numpy_path_equals_forward_bit_for_bit():
    norm = RunningNorm((4,), clip=2.0)
    norm.update(torch.randn(300, 4, dtype=torch.float64) * 3 + 1)
    x = torch.randn(50, 4) * 4  # some entries clip
    expected = norm(x)
    assert (expected.abs() == 2.0).any()
    np.testing.assert_array_equal(norm.normalize_numpy(x.numpy()), expected.numpy())
