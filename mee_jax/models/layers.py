"""Building blocks shared by the policies: an MLP, a pre-LayerNorm transformer block, the causal temporal
transformer over history steps (BC-Transformer's backbone, reused by BC-DP and flow matching), and the
sinusoidal embedding of a denoising time."""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import linen as nn


class MLP(nn.Module):
    """Dense layers with GELU between them (none after the last).

    Attributes:
        features: output width of every layer, the last one's included.
    """

    features: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x (..., F_in) -> (..., features[-1])."""
        for layer, width in enumerate(self.features):
            if layer:
                x = nn.gelu(x)
            x = nn.Dense(width)(x)
        return x


class TransformerBlock(nn.Module):
    """Pre-LayerNorm self-attention and MLP (ratio 4), each with a residual connection."""

    width: int
    heads: int

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
        """x (N, S, W), mask broadcastable to (N, heads, S, S) bool (True = may attend) -> (N, S, W)."""
        x = x + nn.MultiHeadDotProductAttention(self.heads, qkv_features=self.width)(
            nn.LayerNorm()(x), mask=mask
        )
        return x + MLP((4 * self.width, self.width))(nn.LayerNorm()(x))


class TemporalTransformer(nn.Module):
    """Causal transformer over the T history steps; padded steps are never attended to.

    Attributes:
        width: model width W (heads * head size).
        depth: number of blocks.
        heads: attention heads.
    """

    width: int
    depth: int
    heads: int

    @nn.compact
    def __call__(self, features: jax.Array, obs_mask: jax.Array) -> jax.Array:
        """features (B, T, F), obs_mask (B, T) bool -> (B, T, W): the output at t sees steps <= t only."""
        steps = features.shape[1]
        positions = self.param("positions", nn.initializers.normal(0.02), (steps, self.width))
        x = nn.Dense(self.width)(features) + positions
        mask = nn.combine_masks(
            nn.make_causal_mask(obs_mask), nn.make_attention_mask(jnp.ones_like(obs_mask), obs_mask)
        )
        for _ in range(self.depth):
            x = TransformerBlock(self.width, self.heads)(x, mask)
        return nn.LayerNorm()(x)


def timestep_embedding(time: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal embedding (N,) -> (N, dim) of a denoising time on the scale of diffusion timesteps
    (0..~1000).

    Periods run geometrically from 2*pi to ``max_period``, as in DDPM / DiT.
    """
    half = dim // 2
    frequencies = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    angles = time.astype(jnp.float32)[:, None] * frequencies[None, :]
    return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


def over_leading_axes(module: Callable[..., jax.Array], leading: int, *arrays: jax.Array) -> jax.Array:
    """``module`` (written for inputs of shape (N, ...)) applied to ``arrays`` that share their first ``leading``
    axes: those are flattened into N before the call and restored on the output, (L..., ...) -> (L..., ...)."""
    lead = arrays[0].shape[:leading]
    output = module(*(array.reshape(-1, *array.shape[leading:]) for array in arrays))
    return output.reshape(*lead, *output.shape[1:])
