"""BC-Transformer: the observation encoder, a causal temporal transformer over the history steps and an MLP
head that regresses the action chunk at every step (paper appendix: 4 layers, 6 heads, sequence length 10,
2-layer MLP head, hidden 1024; ~10M)."""

from __future__ import annotations

import dataclasses

import jax
from flax import linen as nn

from mee_jax.models.encoders import ObservationEncoder
from mee_jax.models.layers import MLP, TemporalTransformer
from mee_jax.models.policy import SHARED_PRESETS, Batch, PolicyConfig, RegressionPolicy


@dataclasses.dataclass(frozen=True)
class BCTransformerConfig(PolicyConfig):
    """Attributes (beyond ``PolicyConfig``; ``history`` is the sequence length):
    width: transformer width (heads * 64 in the paper preset). depth: blocks. heads: attention heads.
    head_hidden: MLP head width. head_layers: hidden layers of the head (before the output layer).
    """

    width: int
    depth: int
    heads: int
    head_hidden: int
    head_layers: int


PRESETS = {
    "paper": BCTransformerConfig(
        **SHARED_PRESETS["paper"], width=384, depth=4, heads=6, head_hidden=1024, head_layers=2
    ),
    "small": BCTransformerConfig(
        **SHARED_PRESETS["small"], width=128, depth=3, heads=4, head_hidden=256, head_layers=2
    ),
    "tiny": BCTransformerConfig(
        **SHARED_PRESETS["tiny"], width=32, depth=2, heads=4, head_hidden=64, head_layers=2
    ),
}


class BCTransformer(nn.Module):
    """Observation (B, T, ...) -> predicted chunks (B, T, K, D); the prediction at t reads steps <= t."""

    config: BCTransformerConfig

    @nn.compact
    def __call__(self, observation: Batch) -> jax.Array:
        c = self.config
        features = ObservationEncoder(c, name="observation")(observation)
        x = TemporalTransformer(c.width, c.depth, c.heads, name="backbone")(features, observation["obs_mask"])
        chunk = MLP((*[c.head_hidden] * c.head_layers, c.chunk * c.action_dim), name="head")(x)
        return chunk.reshape(*x.shape[:2], c.chunk, c.action_dim)


def build(config: BCTransformerConfig) -> RegressionPolicy:
    """The policy of a config."""
    return RegressionPolicy("bc_transformer", config, BCTransformer(config))
