"""BC-DP: the observation encoder and causal temporal transformer of BC-Transformer, and a diffusion action
head: a DiT (adaLN-Zero transformer over the K chunk tokens) that predicts the noise of a DDPM-corrupted
action chunk, conditioned on the backbone's feature at the step and the diffusion timestep. Inference runs a
fixed number of deterministic DDIM steps.

Paper appendix: DiT-B-style head, action chunk 10, 8 repeated diffusion steps per sample, the same 4-layer,
6-head temporal transformer as BC-Transformer; ~100M parameters (the paper preset: 8 DiT blocks of width 768).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from mee_jax.models.encoders import HistoryBackbone
from mee_jax.models.layers import MLP, over_leading_axes, timestep_embedding
from mee_jax.models.policy import (
    GENERATIVE_PRESETS,
    Batch,
    GenerativeConfig,
    GenerativePolicy,
    Params,
    head_targets,
    observation_of,
)

# Floor of the cosine schedule's alpha-bar: bounds the noisiest step's amplification of noise errors into
# action errors, sqrt((1 - alpha_bar) / alpha_bar), at ~32 (error_kind="action").
MIN_ALPHA_BAR = 1e-3


@dataclasses.dataclass(frozen=True)
class BCDiffusionConfig(GenerativeConfig):
    """Attributes (beyond ``GenerativeConfig``):
    diffusion_steps: DDPM timesteps of training. inference_steps: DDIM steps of ``act``.
    """

    diffusion_steps: int
    inference_steps: int


PRESETS = {
    "paper": BCDiffusionConfig(**GENERATIVE_PRESETS["paper"], repeats=8, diffusion_steps=100, inference_steps=10),
    "small": BCDiffusionConfig(**GENERATIVE_PRESETS["small"], repeats=4, diffusion_steps=100, inference_steps=8),
    "tiny": BCDiffusionConfig(**GENERATIVE_PRESETS["tiny"], repeats=2, diffusion_steps=100, inference_steps=4),
}


def cosine_alpha_bars(steps: int) -> np.ndarray:
    """alpha_bar_t, t = 0..steps-1, of the cosine schedule (Nichol & Dhariwal, 2021), floored at
    MIN_ALPHA_BAR."""
    offset = 0.008
    phase = (np.arange(1, steps + 1) / steps + offset) / (1 + offset) * np.pi / 2
    alpha_bars = np.cos(phase) ** 2 / np.cos(offset / (1 + offset) * np.pi / 2) ** 2
    return np.maximum(alpha_bars, MIN_ALPHA_BAR).astype(np.float32)


class DiTBlock(nn.Module):
    """Self-attention and MLP, each modulated (shift, scale, gate) by the conditioning vector (adaLN-Zero)."""

    width: int
    heads: int

    @nn.compact
    def __call__(self, x: jax.Array, condition: jax.Array, mask: jax.Array) -> jax.Array:
        """x (N, K, W), condition (N, W), mask (N, 1, K, K) -> (N, K, W). Starts as the identity."""
        modulation = nn.Dense(6 * self.width, kernel_init=nn.initializers.zeros)(nn.silu(condition))
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = jnp.split(modulation[:, None, :], 6, axis=-1)
        h = nn.LayerNorm(use_bias=False, use_scale=False)(x) * (1 + scale_a) + shift_a
        x = x + gate_a * nn.MultiHeadDotProductAttention(self.heads, qkv_features=self.width)(h, mask=mask)
        h = nn.LayerNorm(use_bias=False, use_scale=False)(x) * (1 + scale_m) + shift_m
        return x + gate_m * MLP((4 * self.width, self.width))(h)


class NoisePredictor(nn.Module):
    """The DiT denoiser: (noisy chunk, timestep, step feature) -> predicted noise of the chunk."""

    width: int
    depth: int
    heads: int

    @nn.compact
    def __call__(
        self, noisy: jax.Array, time: jax.Array, condition: jax.Array, chunk_mask: jax.Array
    ) -> jax.Array:
        """noisy (N, K, D), time (N,) int, condition (N, C), chunk_mask (N, K) bool -> noise (N, K, D).

        Chunk steps with ``chunk_mask`` False are not attended to, so their (padded) actions cannot change the
        prediction at the others.
        """
        positions = self.param("positions", nn.initializers.normal(0.02), (noisy.shape[1], self.width))
        x = nn.Dense(self.width)(noisy) + positions
        c = MLP((self.width, self.width))(timestep_embedding(time, self.width))
        c = c + nn.Dense(self.width)(condition)
        mask = nn.make_attention_mask(jnp.ones_like(chunk_mask), chunk_mask)
        for _ in range(self.depth):
            x = DiTBlock(self.width, self.heads)(x, c, mask)
        shift, scale = jnp.split(
            nn.Dense(2 * self.width, kernel_init=nn.initializers.zeros)(nn.silu(c))[:, None, :], 2, axis=-1
        )
        x = nn.LayerNorm(use_bias=False, use_scale=False)(x) * (1 + scale) + shift
        return nn.Dense(noisy.shape[-1], kernel_init=nn.initializers.zeros)(x)


class BCDiffusion(HistoryBackbone):
    """Backbone (``encode``) and noise predictor (``predict_noise``); ``__call__`` is the training forward."""

    config: BCDiffusionConfig

    head_module = NoisePredictor
    head_name = "denoiser"

    def predict_noise(
        self, features: jax.Array, noisy: jax.Array, time: jax.Array, chunk_mask: jax.Array
    ) -> jax.Array:
        """features (..., width), noisy (..., K, D), time (...), chunk_mask (..., K) -> noise (..., K, D)."""
        return over_leading_axes(self.denoiser, noisy.ndim - 2, noisy, time, features, chunk_mask)

    def __call__(
        self, observation: Batch, noisy: jax.Array, time: jax.Array, chunk_mask: jax.Array
    ) -> jax.Array:
        """noisy (R, B, P, K, D) chunks of the last P steps, time (R, B, P), chunk_mask (R, B, P, K)
        -> noise (R, B, P, K, D)."""
        features = self.encode(observation)[:, -noisy.shape[2] :]
        features = jnp.broadcast_to(features, (*noisy.shape[:-2], features.shape[-1]))
        return self.predict_noise(features, noisy, time, chunk_mask)


class DiffusionPolicy(GenerativePolicy):
    """BC-DP. ``errors`` returns (R, B, P, K, D) errors and their (R, B, P, K) mask (``GenerativeConfig``)."""

    time_dtype = jnp.int32  # diffusion steps are integers

    def errors(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        c = self.config
        actions, mask = head_targets(batch, c)
        noise_rng, time_rng = jax.random.split(rng)
        noise = jax.random.normal(noise_rng, (*mask.shape, c.action_dim))
        time = jax.random.randint(time_rng, mask.shape[:-1], 0, c.diffusion_steps)
        alpha_bar = jnp.asarray(cosine_alpha_bars(c.diffusion_steps))[time][..., None, None]
        noisy = jnp.sqrt(alpha_bar) * actions + jnp.sqrt(1 - alpha_bar) * noise
        predicted = self.module.apply(params, observation_of(batch), noisy, time, mask)
        if c.error_kind == "target":
            return predicted - noise, mask
        clean = (noisy - jnp.sqrt(1 - alpha_bar) * predicted) / jnp.sqrt(alpha_bar)
        return clean - actions, mask

    def act(self, params: Params, observation: Batch, rng: jax.Array) -> jax.Array:
        """Deterministic DDIM from Gaussian noise drawn with ``rng``, ``inference_steps`` evenly spaced
        steps."""
        c = self.config
        features = self.module.apply(params, observation_of(observation), method=BCDiffusion.encode)[:, -1]
        b = features.shape[0]
        times = np.round(np.linspace(c.diffusion_steps - 1, 0, c.inference_steps)).astype(np.int32)
        alpha_bars = cosine_alpha_bars(c.diffusion_steps)
        alpha_bar = jnp.asarray(alpha_bars[times])
        alpha_bar_next = jnp.asarray(np.append(alpha_bars[times[1:]], 1.0).astype(np.float32))
        chunk_mask = jnp.ones((b, c.chunk), bool)

        def ddim_step(i, x):
            time = jnp.full((b,), jnp.asarray(times)[i])
            noise = self.module.apply(params, features, x, time, chunk_mask, method=BCDiffusion.predict_noise)
            clean = (x - jnp.sqrt(1 - alpha_bar[i]) * noise) / jnp.sqrt(alpha_bar[i])
            return jnp.sqrt(alpha_bar_next[i]) * clean + jnp.sqrt(1 - alpha_bar_next[i]) * noise

        start = jax.random.normal(rng, (b, c.chunk, c.action_dim))
        return jax.lax.fori_loop(0, c.inference_steps, ddim_step, start)


def build(config: BCDiffusionConfig) -> DiffusionPolicy:
    """The policy of a config."""
    return DiffusionPolicy("bc_diffusion", config, BCDiffusion(config))
