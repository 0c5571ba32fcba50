"""OFT-style VLA (OpenVLA-OFT): K * D empty action tokens decoded in parallel by the backbone itself.

After [observation | instruction] the backbone reads a proprioception token and K * D action tokens whose input
embeddings are zero (only their learned positions tell them apart). These suffix tokens attend bidirectionally
among themselves and to the prefix, which never sees them (the prompt comes first in OFT's causal LLM). Their
last-layer hidden states, grouped per chunk step (B, K, D * W), go through a residual MLP (OFT's ``MLPResNet``,
2 residual blocks) to the chunk (B, K, D).

The base loss is L1 (``base_loss``), and MEE is attached to the action error ``prediction - actions``, as in
the authors' code. OFT's LIBERO setting executes the whole chunk open loop: ``--replan-steps`` = ``chunk``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import linen as nn

from mee_jax.batch import TOKEN_LENGTH
from mee_jax.models.policy import Batch, Params, Policy, observation_of, step_mask
from mee_jax.models.vla.backbone import BACKBONE_PRESETS, Backbone, VLAConfig, observation_token_count

BASE_LOSSES = ("l1", "mse")
SUFFIX_BLOCK = 1


@dataclasses.dataclass(frozen=True)
class OFTConfig(VLAConfig):
    """Attributes (beyond ``VLAConfig``): head_hidden: width of the residual MLP head; residual_blocks: its
    residual blocks (OFT: 2); base_loss: ``"l1"`` (OFT) or ``"mse"``, the loss MEE is added to."""

    head_hidden: int
    residual_blocks: int
    base_loss: str

    def __post_init__(self):
        super().__post_init__()
        if self.base_loss not in BASE_LOSSES:
            raise ValueError(f"base_loss must be one of {', '.join(BASE_LOSSES)}, got {self.base_loss!r}")


HEAD_PRESETS = {
    "small": {"depth": 12, "head_hidden": 1024, "residual_blocks": 2, "base_loss": "l1"},
    "tiny": {"head_hidden": 128, "residual_blocks": 2, "base_loss": "l1"},
}
PRESETS = {name: OFTConfig(**(BACKBONE_PRESETS[name] | HEAD_PRESETS[name])) for name in HEAD_PRESETS}


def action_token_positions(config: OFTConfig) -> jax.Array:
    """The sequence positions (K * D,) of the action tokens: after the observation tokens, the instruction and
    the proprioception token."""
    start = observation_token_count(config) + TOKEN_LENGTH + 1
    return jnp.arange(start, start + config.chunk * config.action_dim)


class MLPResNet(nn.Module):
    """LayerNorm, Dense + ReLU, residual blocks x + ReLU(Dense(LayerNorm(x))), LayerNorm, Dense."""

    hidden: int
    blocks: int
    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden)(nn.LayerNorm()(x)))
        for _ in range(self.blocks):
            x = x + nn.relu(nn.Dense(self.hidden)(nn.LayerNorm()(x)))
        return nn.Dense(self.features)(nn.LayerNorm()(x))


class OFT(nn.Module):
    """Observation -> chunk (B, K, D) in one parallel pass."""

    config: OFTConfig

    def setup(self):
        c = self.config
        self.backbone = Backbone(c)
        self.state_token = nn.Dense(c.width)
        self.action_positions = self.param("action_positions", nn.initializers.normal(0.02),
                                           (c.chunk * c.action_dim, c.width))
        self.head = MLPResNet(c.head_hidden, c.residual_blocks, c.action_dim)

    def sequence(self, observation: Batch) -> jax.Array:
        """The backbone's last-layer hidden states (B, L, W) of the whole sequence, suffix included."""
        c = self.config
        b = observation["obs_mask"].shape[0]
        empty = jnp.zeros((b, c.chunk * c.action_dim, c.width))  # zeroed input embeddings
        suffix = jnp.concatenate([self.state_token(observation["state"][:, -1])[:, None],
                                  empty + self.action_positions], axis=1)
        blocks = jnp.full(suffix.shape[1], SUFFIX_BLOCK, jnp.int32)
        return self.backbone(observation, suffix, blocks).hidden

    def decode(self, action_hidden: jax.Array) -> jax.Array:
        """The action tokens' hidden states (B, K * D, W) -> chunk (B, K, D)."""
        c = self.config
        grouped = action_hidden.reshape(action_hidden.shape[0], c.chunk, c.action_dim * c.width)
        return self.head(grouped)

    def __call__(self, observation: Batch) -> jax.Array:
        hidden = self.sequence(observation)
        return self.decode(hidden[:, -self.config.chunk * self.config.action_dim:])


@dataclasses.dataclass(frozen=True)
class OFTPolicy(Policy):
    """``errors`` returns the action errors (B, 1, K, D) of the one history step with their (B, 1, K) mask."""

    @property
    def base_loss(self) -> str:
        return self.config.base_loss

    def init(self, rng: jax.Array, batch: Batch) -> Params:
        return self.module.init(rng, observation_of(batch))

    def errors(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        del rng
        prediction = self.module.apply(params, observation_of(batch))
        return (prediction - batch["actions"][:, -1])[:, None], step_mask(batch)[:, -1:]

    def act(self, params: Params, observation: Batch, rng: jax.Array) -> jax.Array:
        del rng
        return self.module.apply(params, observation_of(observation))


def build(config: OFTConfig) -> OFTPolicy:
    """The policy of a config."""
    return OFTPolicy("vla_oft", config, OFT(config))
