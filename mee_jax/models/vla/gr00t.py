"""GR00T-style VLA: the backbone's last-layer tokens condition a flow-matching DiT action head (after
Isaac-GR00T's ``flow_matching_action_head.py``).

The head is a DiT over [state token, F learned future tokens, K noisy action tokens]: every block normalises
with adaptive LayerNorm on the timestep embedding, even blocks cross-attend to the backbone's tokens and odd
blocks self-attend among the head's tokens (bidirectionally); the output of the action tokens is the velocity.
The flow time is discretised into 1,000 buckets before it is embedded; ``act`` takes 4 Euler steps.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import linen as nn

from mee_jax.models.layers import MLP, timestep_embedding
from mee_jax.models.vla.backbone import (
    BACKBONE_PRESETS,
    AttentionOutput,
    Backbone,
    Projection,
    attend,
)
from mee_jax.models.vla.flow import GR00T_PATH, FlowConfig, FlowModule, FlowPolicy

TIME_BUCKETS = 1000


@dataclasses.dataclass(frozen=True)
class GR00TConfig(FlowConfig):
    """Attributes (beyond ``FlowConfig``): head_width, head_depth, head_heads: the DiT; future_tokens: F, the
    learned tokens between the state token and the action tokens (GR00T has 32)."""

    head_width: int
    head_depth: int
    head_heads: int
    future_tokens: int

    def __post_init__(self):
        super().__post_init__()
        if self.head_width % self.head_heads:
            raise ValueError(f"head_width {self.head_width} is not a multiple of head_heads {self.head_heads}")


HEAD_PRESETS = {
    "small": {"head_width": 256, "head_depth": 8, "head_heads": 4, "future_tokens": 8, "repeats": 2,
              "integration_steps": 4},
    "tiny": {"head_width": 64, "head_depth": 2, "head_heads": 4, "future_tokens": 4, "repeats": 2,
             "integration_steps": 4},
}
PRESETS = {name: GR00TConfig(**BACKBONE_PRESETS[name], **HEAD_PRESETS[name]) for name in HEAD_PRESETS}


def time_buckets(time: jax.Array) -> jax.Array:
    """Flow times (N,) in [0, 1] -> their bucket index in [0, 1000) as float (GR00T's ``(t * 1000).long()``)."""
    return jnp.clip(jnp.floor(time * TIME_BUCKETS), 0, TIME_BUCKETS - 1)


class AdaptiveLayerNorm(nn.Module):
    """LayerNorm without learned affine whose scale and shift come from the timestep embedding."""

    @nn.compact
    def __call__(self, x: jax.Array, embedding: jax.Array) -> jax.Array:
        """x (N, S, W), embedding (N, E) -> (N, S, W)."""
        scale, shift = jnp.split(nn.Dense(2 * x.shape[-1])(nn.silu(embedding)), 2, axis=-1)
        return nn.LayerNorm(use_scale=False, use_bias=False)(x) * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """Adaptive-norm attention (cross-attention to the context, or self-attention) and a LayerNorm MLP."""

    heads: int
    cross: bool

    @nn.compact
    def __call__(self, x: jax.Array, embedding: jax.Array, context: jax.Array, context_valid: jax.Array) -> jax.Array:
        """x (N, S, W), embedding (N, E), context (N, C, Wc), context_valid (N, C) -> (N, S, W)."""
        width = x.shape[-1]
        h = AdaptiveLayerNorm()(x, embedding)
        source = context if self.cross else h
        valid = context_valid if self.cross else jnp.ones(h.shape[:2], bool)
        mask = jnp.broadcast_to(valid[:, None, :], (x.shape[0], x.shape[1], valid.shape[1]))
        head_dim = width // self.heads
        query = Projection(self.heads, head_dim, name="query")(h)
        key, value = Projection(self.heads, head_dim, name="key")(source), Projection(self.heads, head_dim,
                                                                                      name="value")(source)
        x = x + AttentionOutput(width)(attend(query, key, value, mask))
        return x + MLP((4 * width, width))(nn.LayerNorm()(x))


class DiTActionHead(nn.Module):
    """(context tokens, proprioception, noisy chunk, flow time) -> velocity of the chunk."""

    config: GR00TConfig

    @nn.compact
    def __call__(self, context: jax.Array, context_valid: jax.Array, state: jax.Array, noisy: jax.Array,
                 time: jax.Array) -> jax.Array:
        """context (N, C, Wc), context_valid (N, C), state (N, S), noisy (N, K, D), time (N,) -> (N, K, D)."""
        c = self.config
        w, (n, k, _) = c.head_width, noisy.shape
        sinusoid = timestep_embedding(time_buckets(time), w)  # (N, W)
        embedding = MLP((w, w), name="timestep")(sinusoid)
        # The action encoder mixes each noisy action with the bucketed time (GR00T's W1, W2, W3).
        tau = jnp.broadcast_to(sinusoid[:, None], (n, k, w))
        actions = nn.Dense(w)(nn.swish(nn.Dense(w)(jnp.concatenate([nn.Dense(w)(noisy), tau], axis=-1))))
        actions = actions + self.param("action_positions", nn.initializers.normal(0.02), (k, w))
        state_token = MLP((w, w), name="state")(state)[:, None]
        future = jnp.broadcast_to(self.param("future_tokens", nn.initializers.normal(0.02), (c.future_tokens, w)),
                                  (n, c.future_tokens, w))
        x = jnp.concatenate([state_token, future, actions], axis=1)
        for block in range(c.head_depth):
            x = DiTBlock(c.head_heads, cross=block % 2 == 0)(x, embedding, context, context_valid)
        shift, scale = jnp.split(nn.Dense(2 * w)(nn.silu(embedding)), 2, axis=-1)
        x = nn.LayerNorm(use_scale=False, use_bias=False)(x) * (1 + scale[:, None]) + shift[:, None]
        return MLP((w, noisy.shape[-1]), name="action_decoder")(x[:, -k:])


class GR00T(FlowModule):
    """The backbone and the DiT head conditioned on its last layer."""

    config: GR00TConfig

    def setup(self):
        self.backbone = Backbone(self.config)
        self.head = DiTActionHead(self.config)

    def encode(self, observation):
        output = self.backbone(observation)
        return {"tokens": output.hidden, "valid": output.valid, "state": observation["state"][:, -1]}

    def velocity(self, context, noisy: jax.Array, time: jax.Array) -> jax.Array:
        return self.head(context["tokens"], context["valid"], context["state"], noisy, time)


def build(config: GR00TConfig) -> FlowPolicy:
    """The policy of a config."""
    return FlowPolicy("vla_gr00t", config, GR00T(config), GR00T_PATH)
