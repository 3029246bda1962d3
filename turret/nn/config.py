"""``StructuredConfig``: every size and choice of the structured network, and its presets.

A frozen dataclass whose field docstrings are the ``--model.*`` help. ``preset`` fills the
fields left unset (``None``): ``lean`` (the project default) or ``paper`` (docs/spec.md §3, the
network the zoo was trained with); see ``PRESETS`` and docs/structured_policy.md.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

import tyro

from turret.errors import ConfigError
from turret.nn.mlp import Activation

#: Names of ``StructuredConfig.preset``.
PRESET_NAMES = ("lean", "paper")

#: What each preset sets; every other field keeps its own default in both. ``paper`` is
#: docs/spec.md §3's network exactly as it was before presets existed (the zoo's policies);
#: ``lean`` is the project default, the measured trade-off of docs/structured_policy.md:
#: one ``G`` for actor and critic, ``F_read``'s PMA straight on ``P``'s output, and since
#: 2026-12-17 the local per-joint head (the transfer study's best: a policy of one robot
#: drives any other graph, and it trained faster than the other decoders on Centipede-4/6).
PRESETS: dict[str, dict[str, object]] = {
    "lean": {
        "shared_representation": True,
        "readout_encoder_layers": 0,
        "action_decoder": "per_joint_local",
    },
    "paper": {
        "shared_representation": False,
        "readout_encoder_layers": 2,
        "action_decoder": "global",
    },
}


@dataclasses.dataclass(frozen=True)
class StructuredConfig:
    """Sizes and choices of the structured network (``preset`` fills the fields left unset)."""

    preset: Literal["lean", "paper"] = "lean"
    """Network preset: lean (the default: one G shared by actor and critic, readout PMA directly on
    P's output) or paper (docs/spec.md §3 exactly, as the zoo was trained). Explicit --model.*
    options override it.

    lean trains 1.9-3.3x faster (docs/structured_policy.md)."""
    shared_representation: bool | None = None
    """One G feeding both the actor's F_out and the value head (default: from preset; lean True, paper False)."""
    hidden: int = 64
    """Node width ``D``: output of ``F_in``, of every layer of ``P``, and of ``F_read``."""
    in_hidden: tuple[int, ...] = ()
    """Hidden widths of ``F_in`` (empty: one linear layer ``F -> D`` plus activation)."""
    propagation: Annotated[
        Literal["attention", "mean"], tyro.conf.arg(aliases=("--propagation",))
    ] = "attention"
    """``P``'s layer: GAT (TURRET) or mean aggregation (the "w/o attention" ablation)."""
    num_layers: int = 3
    """Number ``K`` of propagation layers."""
    heads: int = 4
    """Attention heads per GAT layer."""
    head_combine: Literal["mean", "concat"] = "concat"
    """Combine GAT heads by concat (each head ``D / heads`` wide; GAT's hidden-layer form, 4x cheaper) or by mean (each head ``D`` wide). docs/spec.md §3 allows either."""
    negative_slope: float = 0.2
    """LeakyReLU slope of the GAT attention scores."""
    readout_heads: int = 4
    """Attention heads of every Set Transformer block in ``F_read``."""
    readout_encoder_layers: int | None = None
    """SABs in F_read's encoder; 0 puts the PMA directly on P's output (default: from preset; lean 0, paper 2)."""
    readout_seeds: int = 4
    """PMA seeds ``k``; ``s_emb`` is the mean over the ``k`` decoder outputs."""
    readout_decoder_layers: int = 1
    """SABs after the PMA in ``F_read``'s decoder."""
    readout_layer_norm: bool = True
    """LayerNorms inside the Set Transformer blocks (Lee et al.'s MAB equation)."""
    readout_mask: bool = True
    """Mask padded rows out of ``F_read`` (a deviation from the paper, docs/spec.md §3); False feeds them as zero rows."""
    s_emb_dim: int = 64
    """Width of the state embedding ``s_emb``."""
    action_decoder: Literal["global", "per_joint", "per_joint_local"] | None = None
    """How F_out makes the action means: global (the paper's MLP from s_emb to all A actions),
    per_joint (one MLP for every joint, on [h_v, s_emb]: it acts on any robot) or per_joint_local
    (on h_v alone, as NerveNet). Default: from preset (lean per_joint_local, paper global).

    h_v is the joint's node state from P; per_joint_local's action sees only its K-step
    neighbourhood (docs/structured_policy.md)."""
    out_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of ``F_out`` and of the value head (lateral mixing acts on these)."""
    activation: Activation = "tanh"
    """Activation of ``F_in`` and of the hidden layers of ``F_out`` / value head."""
    log_std_init: float = 0.0
    """Initial value of the trainable log-std vector."""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ConfigError(
                f"unknown preset {self.preset!r}; choose one of {', '.join(PRESET_NAMES)} "
                "(--model.preset)"
            )
        # Fields left at None take the preset's value; the stored config is always concrete,
        # so config.json and checkpoints say exactly which network was built.
        for name, value in PRESETS[self.preset].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        if self.action_decoder not in ("global", "per_joint", "per_joint_local"):
            raise ConfigError(
                "action_decoder must be 'global', 'per_joint' or 'per_joint_local', got "
                f"{self.action_decoder!r}"
            )
        if self.propagation not in ("attention", "mean"):
            raise ConfigError(
                f"propagation must be 'attention' or 'mean', got {self.propagation!r}"
            )
        if self.head_combine not in ("mean", "concat"):
            raise ConfigError(f"head_combine must be 'mean' or 'concat', got {self.head_combine!r}")
        if self.head_combine == "concat" and self.hidden % self.heads:
            raise ConfigError(
                f"head_combine='concat' needs hidden ({self.hidden}) divisible by heads "
                f"({self.heads}); change one of them or use head_combine='mean'."
            )
        if self.hidden % self.readout_heads:
            raise ConfigError(
                f"hidden ({self.hidden}) must be divisible by readout_heads ({self.readout_heads})."
            )
        if min(self.num_layers, self.heads, self.readout_seeds, self.hidden, self.s_emb_dim) < 1:
            raise ConfigError("num_layers, heads, readout_seeds, hidden and s_emb_dim must be >= 1")
        if min(self.readout_encoder_layers, self.readout_decoder_layers) < 0:
            raise ConfigError("readout_encoder_layers and readout_decoder_layers must be >= 0")

    @classmethod
    def from_preset(cls, name: str, **overrides: object) -> StructuredConfig:
        """The ``name`` preset with ``overrides`` applied (``--model.preset NAME --model.X``)."""
        return cls(preset=name, **overrides)

    @classmethod
    def legacy_defaults(cls) -> dict:
        """What a config written before presets existed stands for: ``paper`` in full.

        Every earlier run, checkpoint and zoo entry was docs/spec.md §3's network; a key it lacks
        (``preset``, ``shared_representation``) means the paper's value, not today's default.
        """
        return dataclasses.asdict(cls(preset="paper"))

    @classmethod
    def upgrade_dict(cls, d: dict) -> dict:
        """A saved config in today's form: one written before presets gets ``legacy_defaults``;
        one written before ``action_decoder`` existed had the global decoder, whatever its
        preset (``lean``'s default became ``per_joint_local`` on 2026-12-17)."""
        if "preset" not in d:
            return {**cls.legacy_defaults(), **d}
        return {"action_decoder": "global", **d}

    @classmethod
    def from_dict(cls, d: dict) -> StructuredConfig:
        """Inverse of ``dataclasses.asdict`` (JSON lists become tuples); see ``upgrade_dict``."""
        d = cls.upgrade_dict(d)
        for key in ("in_hidden", "out_hidden"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)
