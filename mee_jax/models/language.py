"""The instruction encoder: word ids (B, L) int32 -> one embedding (B, E) float32.

Every policy reaches language through this one interface (a linen module called as ``encoder(tokens)``), so a
pretrained text encoder, or embeddings computed once at dataset-build time, can replace the learned one later
without touching the policies.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn


class LearnedInstructionEncoder(nn.Module):
    """Learned word and position embeddings, mean-pooled over the non-padding tokens, then an MLP.

    Trained from scratch with the policy: it works offline with the word-id tokenizer built from a dataset's
    instructions. Positions make it sensitive to word order ("put A on B" vs "put B on A").

    Attributes:
        vocab_size: number of word ids; id 0 is padding and is excluded from the pooling.
        features: E, the embedding width.
    """

    vocab_size: int
    features: int

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        """tokens (B, L) int32 -> (B, E) float32. An all-padding instruction embeds as the MLP of zero."""
        words = nn.Embed(self.vocab_size, self.features, name="words")(tokens)
        positions = self.param(
            "positions", nn.initializers.normal(0.02), (tokens.shape[-1], self.features)
        )
        valid = (tokens != 0)[..., None]
        pooled = jnp.sum(jnp.where(valid, words + positions, 0.0), axis=-2) / jnp.maximum(
            jnp.sum(valid, axis=-2), 1
        )
        hidden = nn.gelu(nn.Dense(self.features)(nn.LayerNorm()(pooled)))
        return nn.Dense(self.features)(hidden)
