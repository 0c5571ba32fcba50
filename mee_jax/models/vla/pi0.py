"""pi0-style VLA: an action expert with its own weights that shares attention with the backbone (openpi's
``pi0.py``), the shared-attention variant rather than the paper's layer-wise DiT.

Expert layer i has its own query, key, value, output and MLP weights and width, and attends to the keys and
values of backbone layer i over the image/object and instruction tokens together with its own tokens, so both
run as one transformer of two weight sets. The blocks follow openpi: [observation | instruction] is block 0 (it
attends among itself only, so the backbone runs once and its keys and values serve every Euler step), the state
token block 1, the K action tokens block 2 (they see everything). Each action token is the noisy action mixed
with the flow time by an MLP, plus a learned position per chunk step: the action tokens attend to each other
bidirectionally, so without positions the expert could not tell chunk step k from any other (openpi's tokens
carry their sequence positions through RoPE). Actions are zero-padded to ``action_pad_dim`` (openpi pads to 32); the velocity
error the loss sees covers the real ``action_dim`` only. ``act`` takes 10 Euler steps from t = 1 (noise) to 0.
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
    block_attention_mask,
)
from mee_jax.models.vla.flow import PI0_PATH, FlowConfig, FlowModule, FlowPolicy

STATE_BLOCK, ACTION_BLOCK = 1, 2


@dataclasses.dataclass(frozen=True)
class Pi0Config(FlowConfig):
    """Attributes (beyond ``FlowConfig``): expert_width: the expert's residual width (its layers, heads and head
    size are the backbone's, since they share attention); action_pad_dim: the action width the expert works on
    (>= ``action_dim``)."""

    expert_width: int
    action_pad_dim: int

    def __post_init__(self):
        super().__post_init__()
        if self.action_pad_dim < self.action_dim:
            raise ValueError(f"action_pad_dim {self.action_pad_dim} is below action_dim {self.action_dim}")

    @property
    def model_action_dim(self) -> int:
        return self.action_pad_dim


HEAD_PRESETS = {
    "small": {"expert_width": 192, "action_pad_dim": 32, "repeats": 2, "integration_steps": 10},
    "tiny": {"expert_width": 64, "action_pad_dim": 8, "repeats": 2, "integration_steps": 10},
}
PRESETS = {name: Pi0Config(**BACKBONE_PRESETS[name], **HEAD_PRESETS[name]) for name in HEAD_PRESETS}


def suffix_blocks(chunk: int) -> jax.Array:
    """The blocks (1 + K,) of the expert's tokens: the state token, then the K action tokens."""
    return jnp.asarray([STATE_BLOCK] + [ACTION_BLOCK] * chunk, jnp.int32)


def expert_mask(prefix_valid: jax.Array, chunk: int) -> jax.Array:
    """prefix_valid (N, L) -> the expert's mask (N, 1 + K, L + 1 + K): the rows of the state and action tokens
    in the block mask of [prefix (block 0) | state | actions]."""
    n, length = prefix_valid.shape
    valid = jnp.concatenate([prefix_valid, jnp.ones((n, 1 + chunk), bool)], axis=1)
    blocks = jnp.concatenate([jnp.zeros(length, jnp.int32), suffix_blocks(chunk)])
    return block_attention_mask(valid, blocks)[:, length:]


class ExpertLayer(nn.Module):
    """One expert layer: its tokens' queries attend to [backbone layer keys/values | its own]."""

    heads: int
    head_dim: int

    @nn.compact
    def __call__(self, x: jax.Array, prefix_keys: jax.Array, prefix_values: jax.Array, mask: jax.Array) -> jax.Array:
        """x (N, S, We), prefix keys/values (N, L, H, Dh), mask (N, S, L + S) -> (N, S, We)."""
        width = x.shape[-1]
        h = nn.LayerNorm()(x)
        query, key, value = (Projection(self.heads, self.head_dim, name=n)(h) for n in ("query", "key", "value"))
        keys = jnp.concatenate([prefix_keys, key], axis=1)
        values = jnp.concatenate([prefix_values, value], axis=1)
        x = x + AttentionOutput(width)(attend(query, keys, values, mask))
        return x + MLP((4 * width, width))(nn.LayerNorm()(x))


class Pi0(FlowModule):
    """The backbone and the action expert sharing its attention."""

    config: Pi0Config

    def setup(self):
        c = self.config
        self.backbone = Backbone(c)
        self.layers = [ExpertLayer(c.heads, c.head_dim) for _ in range(c.depth)]
        self.state_projection = nn.Dense(c.expert_width)
        self.action_in = nn.Dense(c.expert_width)
        self.action_time = MLP((c.expert_width, c.expert_width))
        self.action_positions = self.param("action_positions", nn.initializers.normal(0.02),
                                           (c.chunk, c.expert_width))
        self.final_norm = nn.LayerNorm()
        self.action_out = nn.Dense(c.action_pad_dim)

    def encode(self, observation):
        output = self.backbone(observation)
        return {"keys": output.keys, "values": output.values, "valid": output.valid,
                "state": observation["state"][:, -1]}

    def velocity(self, context, noisy: jax.Array, time: jax.Array) -> jax.Array:
        c = self.config
        n, k, _ = noisy.shape
        tau = jnp.broadcast_to(timestep_embedding(1000.0 * time, c.expert_width)[:, None], (n, k, c.expert_width))
        actions = self.action_time(jnp.concatenate([self.action_in(noisy), tau], axis=-1)) + self.action_positions
        x = jnp.concatenate([self.state_projection(context["state"])[:, None], actions], axis=1)
        mask = expert_mask(context["valid"], k)
        for layer, keys, values in zip(self.layers, context["keys"], context["values"], strict=True):
            x = layer(x, keys, values, mask)
        return self.action_out(self.final_norm(x)[:, -k:])


def build(config: Pi0Config) -> FlowPolicy:
    """The policy of a config."""
    return FlowPolicy("vla_pi0", config, Pi0(config), PI0_PATH)
