"""Flow matching: an action expert in the style of GR00T / pi0 on the backbone of BC-Transformer.

The action expert is a transformer over the K chunk tokens (each the noisy action and the flow time, mixed by
an MLP as in pi0) with self-attention among them and cross-attention to the backbone's features of the history
steps up to the current one (as GR00T conditions its action head on the backbone's final-layer features). It
predicts the velocity of the straight path ``x_tau = tau * actions + (1 - tau) * noise`` (tau = 0 noise, 1
data), trained with tau drawn from pi0's Beta distribution that favours noisy times; inference integrates it
with a fixed number of Euler steps from tau = 0 to 1.

The paper gives no size for a small flow-matching model; the paper preset sizes the expert like BC-DP's head.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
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

# pi0's flow-time distribution: tau = TAU_MAX * (1 - u), u ~ Beta(1.5, 1); it never reaches tau = 1 exactly.
TAU_MAX = 0.999
TAU_BETA = (1.5, 1.0)


@dataclasses.dataclass(frozen=True)
class FlowMatchingConfig(GenerativeConfig):
    """Attributes (beyond ``GenerativeConfig``): integration_steps: Euler steps of ``act``."""

    integration_steps: int


PRESETS = {
    "paper": FlowMatchingConfig(**GENERATIVE_PRESETS["paper"], repeats=1, integration_steps=10),
    "small": FlowMatchingConfig(**GENERATIVE_PRESETS["small"], repeats=2, integration_steps=8),
    "tiny": FlowMatchingConfig(**GENERATIVE_PRESETS["tiny"], repeats=2, integration_steps=4),
}


class ActionExpertBlock(nn.Module):
    """Pre-LayerNorm self-attention over the chunk, cross-attention to the context, MLP."""

    width: int
    heads: int

    @nn.compact
    def __call__(
        self, x: jax.Array, context: jax.Array, self_mask: jax.Array, cross_mask: jax.Array
    ) -> jax.Array:
        """x (N, K, W), context (N, S, W), self_mask (N, 1, K, K), cross_mask (N, 1, K, S) -> (N, K, W)."""
        attention = lambda: nn.MultiHeadDotProductAttention(self.heads, qkv_features=self.width)
        x = x + attention()(nn.LayerNorm()(x), mask=self_mask)
        x = x + attention()(nn.LayerNorm()(x), context, mask=cross_mask)
        return x + MLP((4 * self.width, self.width))(nn.LayerNorm()(x))


class ActionExpert(nn.Module):
    """(noisy chunk, flow time, context tokens) -> velocity of the chunk."""

    width: int
    depth: int
    heads: int

    @nn.compact
    def __call__(
        self,
        noisy: jax.Array,
        time: jax.Array,
        context: jax.Array,
        context_mask: jax.Array,
        chunk_mask: jax.Array,
    ) -> jax.Array:
        """noisy (N, K, D), time (N,) in [0, 1], context (N, S, C), context_mask (N, S), chunk_mask (N, K)
        -> velocity (N, K, D). Masked context tokens and chunk steps are not attended to."""
        k = noisy.shape[1]
        tau = timestep_embedding(1000.0 * time, self.width)  # on the scale of diffusion timesteps
        tau = jnp.broadcast_to(tau[:, None, :], (*noisy.shape[:2], self.width))
        x = MLP((self.width, self.width))(jnp.concatenate([nn.Dense(self.width)(noisy), tau], axis=-1))
        x = x + self.param("positions", nn.initializers.normal(0.02), (k, self.width))
        context = nn.Dense(self.width)(context)
        queries = jnp.ones_like(chunk_mask)
        self_mask = nn.make_attention_mask(queries, chunk_mask)
        cross_mask = nn.make_attention_mask(queries, context_mask)
        for _ in range(self.depth):
            x = ActionExpertBlock(self.width, self.heads)(x, context, self_mask, cross_mask)
        return nn.Dense(noisy.shape[-1])(nn.LayerNorm()(x))


class FlowMatching(HistoryBackbone):
    """Backbone (``encode``) and action expert (``predict_velocity``); ``__call__`` is the training
    forward."""

    config: FlowMatchingConfig

    head_module = ActionExpert
    head_name = "expert"

    def predict_velocity(
        self,
        context: jax.Array,
        context_mask: jax.Array,
        noisy: jax.Array,
        time: jax.Array,
        chunk_mask: jax.Array,
    ) -> jax.Array:
        """context (..., T, width), context_mask (..., T), noisy (..., K, D), time (...), chunk_mask (..., K)
        -> velocity (..., K, D)."""
        return over_leading_axes(self.expert, noisy.ndim - 2, noisy, time, context, context_mask, chunk_mask)

    def __call__(
        self, observation: Batch, noisy: jax.Array, time: jax.Array, chunk_mask: jax.Array
    ) -> jax.Array:
        """noisy (R, B, P, K, D) chunks of the last P steps, time (R, B, P), chunk_mask (R, B, P, K) ->
        velocity.

        The chunk at history step s cross-attends to the backbone features of the unpadded steps <= s.
        """
        features = self.encode(observation)  # (B, T, W)
        obs_mask = observation["obs_mask"]
        steps, p = obs_mask.shape[1], noisy.shape[2]
        visible = jnp.arange(steps)[None, :] <= jnp.arange(steps - p, steps)[:, None]  # (P, T)
        context_mask = jnp.logical_and(obs_mask[:, None, :], visible[None])  # (B, P, T)
        lead = noisy.shape[:-2]
        context = jnp.broadcast_to(features[:, None], (*lead, *features.shape[1:]))
        return self.predict_velocity(
            context, jnp.broadcast_to(context_mask, (*lead, steps)), noisy, time, chunk_mask
        )


class FlowMatchingPolicy(GenerativePolicy):
    """Flow matching. ``errors`` returns (R, B, P, K, D) errors and their (R, B, P, K) mask."""

    def errors(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        c = self.config
        actions, mask = head_targets(batch, c)
        noise_rng, time_rng = jax.random.split(rng)
        noise = jax.random.normal(noise_rng, (*mask.shape, c.action_dim))
        time = TAU_MAX * (1.0 - jax.random.beta(time_rng, *TAU_BETA, mask.shape[:-1]))
        tau = time[..., None, None]
        noisy = tau * actions + (1 - tau) * noise
        velocity = self.module.apply(params, observation_of(batch), noisy, time, mask)
        velocity_error = velocity - (actions - noise)
        if c.error_kind == "target":
            return velocity_error, mask
        # The one-step clean estimate x_tau + (1 - tau) * v misses the actions by (1 - tau) * velocity_error.
        return (1 - tau) * velocity_error, mask

    def act(self, params: Params, observation: Batch, rng: jax.Array) -> jax.Array:
        """Euler integration from Gaussian noise drawn with ``rng``, ``integration_steps`` equal steps."""
        c = self.config
        observation = observation_of(observation)
        context = self.module.apply(params, observation, method=FlowMatching.encode)
        context_mask = observation["obs_mask"]
        b = context.shape[0]
        chunk_mask = jnp.ones((b, c.chunk), bool)
        dt = 1.0 / c.integration_steps

        def euler_step(i, x):
            time = jnp.full((b,), i * dt)
            velocity = self.module.apply(
                params, context, context_mask, x, time, chunk_mask, method=FlowMatching.predict_velocity
            )
            return x + dt * velocity

        start = jax.random.normal(rng, (b, c.chunk, c.action_dim))
        return jax.lax.fori_loop(0, c.integration_steps, euler_step, start)


def build(config: FlowMatchingConfig) -> FlowMatchingPolicy:
    """The policy of a config."""
    return FlowMatchingPolicy("flow_matching", config, FlowMatching(config))
