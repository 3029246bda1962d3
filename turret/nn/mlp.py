"""Small MLPs that can run layer by layer, for ``F_in``, ``F_out`` and the value head.

TURRET's transfer (paper §"Adaptive Policy Transfer", docs/spec.md §4) mixes the *pre-activation*
of every hidden layer ``j`` of the target's ``F_out`` (and value head) with those of the
frozen sources:

    z^j  <-  p * z^j + (1 - p) * sum_i omega_i * z_i^j

so an MLP here exposes its hidden pre-activations (``hidden_preactivations``) and accepts a
``lateral`` hook that replaces ``z^j`` before the activation is applied (``mlp_forward``).
With ``lateral=None`` both paths are exactly ``nn.Sequential(Linear, act, ..., Linear)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from torch import Tensor, nn

Activation = Literal["tanh", "relu", "elu"]

#: ``lateral(j, z_j) -> z_j'``: called with the pre-activation ``z_j [..., H_j]`` of hidden
#: layer ``j`` (0-based) and returns the tensor that the activation is applied to.
LateralFn = Callable[[int, Tensor], Tensor]

_ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {
    "tanh": torch.tanh,
    "relu": torch.relu,
    "elu": nn.functional.elu,
}


def activation_fn(name: Activation) -> Callable[[Tensor], Tensor]:
    """The elementwise function named ``name`` (``"tanh"``, ``"relu"`` or ``"elu"``)."""
    try:
        return _ACTIVATIONS[name]
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; choose one of {sorted(_ACTIVATIONS)}"
        ) from None


def mlp_forward(
    layers: Sequence[nn.Linear],
    x: Tensor,
    activation: Callable[[Tensor], Tensor],
    lateral: LateralFn | None = None,
    activate_output: bool = False,
) -> tuple[Tensor, list[Tensor]]:
    """Runs ``layers`` in order; returns the output and the hidden pre-activations.

    Every layer but the last is a *hidden* layer ``j``: ``z^j = layers[j](h^{j-1})``, then
    ``z^j = lateral(j, z^j)`` if a hook is given, then ``h^j = activation(z^j)``. The last
    layer is the output layer and is never mixed (docs/spec.md §4: output layers stay
    task-specific).

    Args:
        layers: The linear layers, input first.
        x: Input ``[..., D_in]``.
        activation: Applied after every hidden layer (and after the last one if
            ``activate_output``).
        lateral: Optional hook ``(j, z^j) -> z^j`` applied to hidden pre-activations.
        activate_output: Apply ``activation`` to the last layer too (for ``F_in``).

    Returns:
        ``(out [..., D_out], [z^0, ..., z^{J-1}])`` where ``z^j [..., H_j]`` are the hidden
        pre-activations *before* the lateral hook (a source's own ``z_i^j``).
    """
    hidden: list[Tensor] = []
    h = x
    last = len(layers) - 1
    for j, layer in enumerate(layers):
        z = layer(h)
        if j == last:
            return (activation(z) if activate_output else z), hidden
        hidden.append(z)
        if lateral is not None:
            z = lateral(j, z)
        h = activation(z)
    raise ValueError("mlp_forward needs at least one layer")


class MLP(nn.Module):
    """``D_in -> hidden[0] -> ... -> D_out`` with one activation after every hidden layer.

    Args:
        in_channels: Input width ``D_in``.
        hidden: Widths of the hidden layers (may be empty: one linear layer).
        out_channels: Output width ``D_out``.
        activation: ``"tanh"``, ``"relu"`` or ``"elu"``.
        activate_output: Also apply the activation to the output (``F_in``'s node codes).
        output_gain: Gain of the orthogonal init of the output layer; ``None`` keeps
            PyTorch's default init for every layer. PPO convention (CleanRL): hidden
            layers ``sqrt(2)``, policy mean ``0.01``, value ``1.0``, biases zero.

    Shapes:
        input ``[..., D_in]``; output ``[..., D_out]``; ``hidden_preactivations``: a list
        with one ``[..., H_j]`` per hidden layer.
    """

    def __init__(
        self,
        in_channels: int,
        hidden: Sequence[int],
        out_channels: int,
        activation: Activation = "tanh",
        activate_output: bool = False,
        output_gain: float | None = None,
    ):
        super().__init__()
        sizes = [in_channels, *hidden, out_channels]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        self.activation = activation
        self.activate_output = activate_output
        self._act = activation_fn(activation)
        self.output_gain = output_gain
        self.reset_parameters()

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        """Widths ``H_j`` of the hidden layers (those that lateral mixing touches)."""
        return tuple(layer.out_features for layer in self.layers[:-1])

    def reset_parameters(self) -> None:
        for layer in self.layers:
            layer.reset_parameters()
        if self.output_gain is None:
            return
        for layer in self.layers[:-1]:
            nn.init.orthogonal_(layer.weight, math.sqrt(2.0))
            nn.init.zeros_(layer.bias)
        nn.init.orthogonal_(self.layers[-1].weight, self.output_gain)
        nn.init.zeros_(self.layers[-1].bias)

    def forward(self, x: Tensor, lateral: LateralFn | None = None) -> Tensor:
        """Output ``[..., D_out]``; ``lateral`` optionally mixes hidden pre-activations."""
        return mlp_forward(self.layers, x, self._act, lateral, self.activate_output)[0]

    def forward_with_hidden(
        self, x: Tensor, lateral: LateralFn | None = None
    ) -> tuple[Tensor, list[Tensor]]:
        """``(output, hidden pre-activations before the hook)`` in one pass."""
        return mlp_forward(self.layers, x, self._act, lateral, self.activate_output)

    def hidden_preactivations(self, x: Tensor) -> list[Tensor]:
        """``[z^0, ..., z^{J-1}]``, each ``[..., H_j]``: the plain chain, no mixing.

        The output layer is not evaluated.
        """
        hidden: list[Tensor] = []
        h = x
        for layer in self.layers[:-1]:
            z = layer(h)
            hidden.append(z)
            h = self._act(z)
        return hidden

    def extra_repr(self) -> str:
        return f"activation={self.activation}, activate_output={self.activate_output}"
