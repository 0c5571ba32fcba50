"""DS-VLA-style dual system (starVLA's ``QwenDual``): the GR00T-style DiT head whose context is the backbone's
last-layer tokens (the slow System 2) concatenated with the projected tokens of a separate, from-scratch
observation encoder (System 1; starVLA uses DINOv2 ViT-S/14 patch tokens).

The separate encoder has its own patch (or object-state) embedding and ``encoder_depth`` bidirectional
transformer blocks of ``encoder_width``; it does not see the instruction.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import linen as nn

from mee_jax.models.vla.backbone import BACKBONE_PRESETS, Backbone, Block, ObservationTokens
from mee_jax.models.vla.flow import GR00T_PATH, FlowModule, FlowPolicy
from mee_jax.models.vla.gr00t import HEAD_PRESETS as GR00T_HEAD_PRESETS
from mee_jax.models.vla.gr00t import DiTActionHead, GR00TConfig


@dataclasses.dataclass(frozen=True)
class DualConfig(GR00TConfig):
    """Attributes (beyond ``GR00TConfig``): encoder_width, encoder_depth, encoder_heads: the System-1 encoder."""

    encoder_width: int
    encoder_depth: int
    encoder_heads: int

    def __post_init__(self):
        super().__post_init__()
        if self.encoder_width % self.encoder_heads:
            raise ValueError(f"encoder_width {self.encoder_width} is not a multiple of encoder_heads "
                             f"{self.encoder_heads}")


ENCODER_PRESETS = {
    "small": {"encoder_width": 192, "encoder_depth": 4, "encoder_heads": 3},
    "tiny": {"encoder_width": 32, "encoder_depth": 1, "encoder_heads": 2},
}
PRESETS = {
    name: DualConfig(**BACKBONE_PRESETS[name], **GR00T_HEAD_PRESETS[name], **ENCODER_PRESETS[name])
    for name in ENCODER_PRESETS
}


class FastEncoder(nn.Module):
    """System 1: the observation's tokens through their own transformer -> (B, N, encoder_width)."""

    config: DualConfig

    @nn.compact
    def __call__(self, observation) -> jax.Array:
        c = self.config
        x = ObservationTokens(c, c.encoder_width, name="tokens")(observation)
        mask = jnp.ones((x.shape[0], x.shape[1], x.shape[1]), bool)
        for _ in range(c.encoder_depth):
            x, _ = Block(c.encoder_heads, c.encoder_width // c.encoder_heads)(x, mask)
        return nn.LayerNorm()(x)


class Dual(FlowModule):
    """The backbone, the System-1 encoder and the DiT head over both."""

    config: DualConfig

    def setup(self):
        self.backbone = Backbone(self.config)
        self.fast = FastEncoder(self.config)
        self.fast_projection = nn.Dense(self.config.width)
        self.head = DiTActionHead(self.config)

    def encode(self, observation):
        slow = self.backbone(observation)
        fast = self.fast_projection(self.fast(observation))
        return {"tokens": jnp.concatenate([slow.hidden, fast], axis=1),
                "valid": jnp.concatenate([slow.valid, jnp.ones(fast.shape[:2], bool)], axis=1),
                "state": observation["state"][:, -1]}

    def velocity(self, context, noisy: jax.Array, time: jax.Array) -> jax.Array:
        return self.head(context["tokens"], context["valid"], context["state"], noisy, time)


def build(config: DualConfig) -> FlowPolicy:
    """The policy of a config."""
    return FlowPolicy("vla_dual", config, Dual(config), GR00T_PATH)
