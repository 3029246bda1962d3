"""Running normalisers: observations (inside every policy) and reward scaling (in PPO).

The observation normaliser lives *inside* the policy as buffers, so a checkpoint is
self-contained and a transfer source applies its own statistics to a target robot's
nodes (docs/spec.md §2, §4). For graph observations ``[B, N, F]`` the statistics have shape
``[F]``: one mean/variance per feature slot, shared over nodes, so they apply to any
robot's graph whatever its number of nodes.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn


class RunningNorm(nn.Module):
    """Running mean/variance (parallel Welford / Chan et al.) with clipped standardisation.

    Args:
        shape: Shape of the trailing feature dims, e.g. ``(F,)`` for graph obs ``[B, N, F]``
            or ``(D,)`` for flat obs ``[B, D]``. All leading dims are reduced over.
        clip: Normalised values are clipped to ``[-clip, clip]``.
        eps: Added to the variance before the square root.

    Shapes:
        update / forward input: ``[..., *shape]``; forward output: same shape, float32.
    """

    def __init__(self, shape: tuple[int, ...], clip: float = 10.0, eps: float = 1e-8):
        super().__init__()
        self.shape = tuple(shape)
        self.clip = clip
        self.eps = eps
        # float64 so that millions of updates do not drift.
        self.register_buffer("mean", torch.zeros(self.shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(self.shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def reset(self) -> None:
        """Back to the statistics of a fresh normaliser (mean 0, variance 1, count 1e-4)."""
        self.mean.zero_()
        self.var.fill_(1.0)
        self.count.fill_(1e-4)

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Folds a batch into the running statistics (reduces over all leading dims)."""
        x = x.detach().to(torch.float64).reshape(-1, *self.shape)
        if not torch.isfinite(x).all():
            raise ValueError(
                "non-finite observation passed to the normaliser; the environment produced "
                "NaN or inf (check the model's stability, timestep and action scaling)."
            )
        batch_mean = x.mean(0)
        batch_var = x.var(0, unbiased=False)
        n = x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        new_mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta.pow(2) * self.count * n / total
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        mean = self.mean.to(x.dtype)
        std = torch.sqrt(self.var + self.eps).to(x.dtype)
        return ((x - mean) / std).clamp(-self.clip, self.clip).float()

    def normalize_numpy(self, x: np.ndarray) -> np.ndarray:
        """``forward`` for a float32 numpy array ``[..., *shape]``, with the same arithmetic
        (for policies that differentiate themselves in numpy)."""
        mean = self.mean.numpy().astype(np.float32)
        std = np.sqrt(self.var.numpy() + self.eps).astype(np.float32)
        # min/max rather than np.clip: the same values without np.clip's Python wrapper.
        return np.minimum(np.maximum((x - mean) / std, -self.clip), self.clip)

    def extra_repr(self) -> str:
        return f"shape={self.shape}, clip={self.clip}"


class RewardScaler:
    """Divides rewards by the running std of the discounted return (as SB3 VecNormalize).

    One discounted-return accumulator per parallel env; reset where an episode ends. The
    statistics are the same parallel-Welford update as ``RunningNorm`` on scalars, kept in
    float64 numpy: it runs once per env step on ``[E]`` arrays, where each of a torch
    version's ~30 tiny ops costs more than the arithmetic (152 us per call, ~4% of a
    Hopper MLP update, against ~15 us here, 24 us with numpy's ``mean``/``var``/``clip``
    wrappers; all timed with the other core busy). State is saved as tensors in training
    checkpoints for exact resume.
    """

    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0, eps: float = 1e-8):
        self.gamma = gamma
        self.clip = clip
        self.eps = eps
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """Scales ``rewards [E]``; ``dones [E]`` (terminated or truncated) reset returns.

        Returns:
            float32 ``[E]``: ``clip(rewards / sqrt(var(returns) + eps))``.
        """
        rewards = np.asarray(rewards, dtype=np.float64)
        self.returns = self.returns * self.gamma + rewards
        if not np.isfinite(self.returns).all():
            raise ValueError(
                "non-finite reward from the environment (NaN or inf); check the model's "
                "stability and the reward terms."
            )
        n = self.returns.shape[0]
        # What .mean() and .var() compute, without their Python-level wrappers (~20 us).
        batch_mean = self.returns.sum() / n
        centred = self.returns - batch_mean
        batch_var = (centred * centred).sum() / n
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + batch_var * n + delta * delta * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total
        scaled = rewards / np.sqrt(self.var + self.eps)
        self.returns[np.asarray(dones, dtype=bool)] = 0.0
        return np.minimum(np.maximum(scaled, -self.clip), self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, Tensor]:
        f64 = torch.float64
        return {
            "returns": torch.from_numpy(self.returns.copy()),
            "mean": torch.tensor(self.mean, dtype=f64),
            "var": torch.tensor(self.var, dtype=f64),
            "count": torch.tensor(self.count, dtype=f64),
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.returns = state["returns"].double().numpy().copy()
        self.mean, self.var, self.count = (float(state[k]) for k in ("mean", "var", "count"))
