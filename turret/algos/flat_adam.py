"""Adam (Kingma & Ba 2015) with global gradient-norm clipping, over one flat parameter buffer.

PPO's minibatches are small (64 samples), so on a CPU the time of an optimiser step is
mostly per-tensor overhead: ``clip_grad_norm_`` and ``torch.optim.Adam`` each loop over
every parameter tensor and go through several Python layers. ``FlatAdam`` makes the
trainable parameters of a module views into one contiguous tensor, and their ``.grad``
views into one contiguous gradient (backward accumulates into an existing ``.grad`` in
place), so zeroing, clipping and the update are a few operations on one array. The
arithmetic is that of ``clip_grad_norm_`` followed by ``torch.optim.Adam``
(``foreach=False``), which ``tests/test_ppo_train.py`` checks.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn


class FlatAdam:
    """Adam over all trainable parameters of ``module``, with gradient-norm clipping.

    Args:
        module: Its parameters with ``requires_grad`` (one dtype) are flattened in place;
            frozen parameters are left alone.
        lr: Step size (change it with ``set_lr``).
        eps: Added to the denominator.
        max_grad_norm: Gradients are scaled so that their global L2 norm is at most this.
        betas: Adam's moment decay rates.
    """

    def __init__(
        self,
        module: nn.Module,
        lr: float,
        eps: float,
        max_grad_norm: float,
        betas: tuple[float, float] = (0.9, 0.999),
    ):
        self.params = [q for q in module.parameters() if q.requires_grad]
        if not self.params or len({q.dtype for q in self.params}) != 1:
            raise TypeError("FlatAdam needs trainable parameters of one dtype")
        self.flat = torch.cat([q.detach().reshape(-1) for q in self.params])
        self.grad = torch.zeros_like(self.flat)
        offset = 0
        for q in self.params:
            n = q.numel()
            q.data = self.flat[offset : offset + n].view_as(q)
            q.grad = self.grad[offset : offset + n].view_as(q)
            offset += n
        self.lr, self.eps, self.betas, self.max_grad_norm = lr, eps, betas, max_grad_norm
        self.steps = 0
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        buffers = (self.flat, self.grad, self.exp_avg, self.exp_avg_sq, torch.zeros_like(self.flat))
        # numpy views where the buffers live on the CPU (the tensors stay the state); on a
        # GPU the same arithmetic runs as torch ops (``_step_torch``).
        on_cpu = self.flat.device.type == "cpu"
        self._arrays = [t.numpy() for t in buffers] if on_cpu else None
        self._tmp = buffers[-1]

    def mask_of(self, params: list[nn.Parameter]) -> torch.Tensor:
        """Float ``[P]`` over the flat gradient: 1 where it belongs to one of ``params``."""
        chosen = {id(q) for q in params}
        mask = torch.zeros_like(self.grad)
        offset = 0
        for q in self.params:
            if id(q) in chosen:
                mask[offset : offset + q.numel()] = 1.0
            offset += q.numel()
        return mask

    def set_lr(self, lr: float) -> None:
        self.lr = lr

    def zero_grad(self) -> None:
        self.grad.zero_()

    @torch.no_grad()
    def step(self) -> float:
        """Clips the accumulated gradient and takes an Adam step.

        Computed in numpy on views of the flat buffers, in place: a dozen elementwise
        passes, each about a microsecond for the MLP's ~9k parameters against ~3 us for a
        torch op (the step runs 320 times per PPO update): 28 against 50 us per step. At
        the TURRET network's ~233k parameters numpy is ~20% slower than torch (0.79 against
        0.66 ms for 200k), which is 0.3% of that network's update time.

        Returns:
            The gradient norm before clipping. If it is not finite no step is taken (the
            caller reports it) and the parameters stay as they were.
        """
        if self.params[0].grad is None or self.params[0].grad.data_ptr() != self.grad.data_ptr():
            raise RuntimeError("a parameter's .grad was replaced; FlatAdam needs in-place grads")
        if self._arrays is None:
            return self._step_torch()
        flat, grad, exp_avg, exp_avg_sq, tmp = self._arrays
        norm = math.sqrt(float(np.dot(grad, grad)))
        if not math.isfinite(norm):
            return norm
        grad *= np.float32(min(1.0, self.max_grad_norm / (norm + 1e-6)))
        beta1, beta2 = self.betas
        self.steps += 1
        np.subtract(grad, exp_avg, out=tmp)  # exp_avg.lerp_(grad, 1 - beta1)
        tmp *= 1 - beta1
        exp_avg += tmp
        exp_avg_sq *= beta2  # exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        np.multiply(grad, grad, out=tmp)
        tmp *= 1 - beta2
        exp_avg_sq += tmp
        step_size = self.lr / (1 - beta1**self.steps)
        np.sqrt(exp_avg_sq, out=tmp)  # denominator: sqrt(v / bias_correction2) + eps
        tmp /= math.sqrt(1 - beta2**self.steps)
        tmp += self.eps
        np.divide(exp_avg, tmp, out=tmp)
        tmp *= step_size
        flat -= tmp
        return norm

    def _step_torch(self) -> float:
        """``step``'s arithmetic in torch ops, for buffers that numpy cannot view."""
        flat, grad, exp_avg, exp_avg_sq, tmp = (
            self.flat, self.grad, self.exp_avg, self.exp_avg_sq, self._tmp
        )  # fmt: skip
        norm = math.sqrt(float(torch.dot(grad, grad)))
        if not math.isfinite(norm):
            return norm
        grad.mul_(min(1.0, self.max_grad_norm / (norm + 1e-6)))
        beta1, beta2 = self.betas
        self.steps += 1
        torch.sub(grad, exp_avg, out=tmp).mul_(1 - beta1)
        exp_avg.add_(tmp)
        exp_avg_sq.mul_(beta2)
        torch.mul(grad, grad, out=tmp).mul_(1 - beta2)
        exp_avg_sq.add_(tmp)
        step_size = self.lr / (1 - beta1**self.steps)
        torch.sqrt(exp_avg_sq, out=tmp).div_(math.sqrt(1 - beta2**self.steps)).add_(self.eps)
        torch.div(exp_avg, tmp, out=tmp).mul_(step_size)
        flat.sub_(tmp)
        return norm

    def state_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "lr": self.lr,
            "exp_avg": self.exp_avg.clone(),
            "exp_avg_sq": self.exp_avg_sq.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["exp_avg"].shape != self.exp_avg.shape:
            raise ValueError(
                f"optimizer state has {state['exp_avg'].numel()} parameters, "
                f"the policy {self.exp_avg.numel()}"
            )
        self.steps, self.lr = int(state["steps"]), float(state["lr"])
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
