"""The shared backbone of the VLA families: one small transformer, trained from scratch, over
[observation tokens | instruction tokens], whose hidden states the action heads read.

Observation tokens are the non-overlapping patches of each of the config's cameras (a ViT patch embedding, one
learned position table per camera) for ``rgb``, and ``object_tokens`` learned projections of the object state in their place for
``low_dim`` (both for ``rgb_low_dim``). Instruction tokens are the word ids of the instruction (at most
``mee_jax.batch.TOKEN_LENGTH`` = 25, the paper's maximum) with learned positions; padding ids (0) are never
attended to. This stands in for the paper's pretrained VLMs: no pretrained vision or language weights are
available offline, so every weight here starts from random.

Attention follows a block rule (openpi's ``make_attn_mask``): every token has a block index, and token i may
attend to token j iff j is valid and ``block[j] <= block[i]``. The backbone's own tokens are block 0
(bidirectional among themselves); a family may append suffix tokens of later blocks (OFT's action tokens), which
see the prefix while the prefix never sees them.

VLAs read one observation: every VLA config has ``history`` 1.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax import struct

from mee_jax.batch import CAMERA_KEYS, TOKEN_LENGTH
from mee_jax.models.layers import MLP
from mee_jax.models.policy import Batch, WindowConfig


@dataclasses.dataclass(frozen=True)
class VLAConfig(WindowConfig):
    """The window (``history`` must be 1) and the backbone.

    Attributes:
        width: W, the backbone's width (``heads`` * head size).
        depth: transformer blocks of the backbone.
        heads: attention heads of the backbone.
        patch_size: side of the square image patches (must divide ``image_size``).
        object_tokens: tokens the object state is projected to for ``low_dim`` observations.
    """

    width: int
    depth: int
    heads: int
    patch_size: int
    object_tokens: int

    def __post_init__(self):
        super().__post_init__()
        if self.history != 1:
            raise ValueError(f"the VLA policies read one observation: history must be 1, got {self.history}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not a multiple of heads {self.heads}")
        if self.uses_cameras and self.image_size % self.patch_size:
            raise ValueError(f"patch_size {self.patch_size} does not divide image_size {self.image_size}")

    @property
    def head_dim(self) -> int:
        return self.width // self.heads


# The backbone sizes of the presets; each family adds its head's fields (and may override these).
BACKBONE_PRESETS: dict[str, dict] = {
    # ~10-20M parameters per family with its head: GPU.
    "small": {"history": 1, "chunk": 8, "action_dim": 7, "image_size": 64, "vocab_size": 64, "observation": "rgb",
              "object_state_dim": 0, "cameras": CAMERA_KEYS, "width": 256, "depth": 8, "heads": 4, "patch_size": 8, "object_tokens": 8},
    # CPU, minutes.
    "tiny": {"history": 1, "chunk": 8, "action_dim": 7, "image_size": 32, "vocab_size": 32, "observation": "rgb",
             "object_state_dim": 0, "cameras": CAMERA_KEYS, "width": 64, "depth": 2, "heads": 4, "patch_size": 8, "object_tokens": 4},
}


def block_attention_mask(valid: jax.Array, blocks: jax.Array) -> jax.Array:
    """valid (N, L) bool, blocks (L,) int -> mask (N, L, L) bool: query i may attend to key j iff ``valid[j]`` and
    ``blocks[j] <= blocks[i]``."""
    visible = blocks[None, :] <= blocks[:, None]  # (L_query, L_key)
    return jnp.logical_and(visible[None], valid[:, None, :])


def attend(query: jax.Array, key: jax.Array, value: jax.Array, mask: jax.Array) -> jax.Array:
    """Scaled dot-product attention. query (N, Q, H, Dh), key and value (N, S, H, Dh), mask (N, Q, S) bool ->
    (N, Q, H, Dh). A query with no visible key gets the mean of the values (it never occurs here: every
    observation has at least one token)."""
    logits = jnp.einsum("nqhd,nshd->nhqs", query, key) / jnp.sqrt(query.shape[-1]).astype(query.dtype)
    logits = jnp.where(mask[:, None], logits, jnp.finfo(logits.dtype).min)
    return jnp.einsum("nhqs,nshd->nqhd", jax.nn.softmax(logits, axis=-1), value)


class Projection(nn.Module):
    """Dense (..., F) -> (..., heads, head_dim): the query, key or value projection of one attention."""

    heads: int
    head_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return nn.DenseGeneral((self.heads, self.head_dim))(x)


class AttentionOutput(nn.Module):
    """Dense (..., heads, head_dim) -> (..., width): the output projection of one attention."""

    width: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return nn.DenseGeneral(self.width, axis=(-2, -1))(x)


class Block(nn.Module):
    """Pre-LayerNorm self-attention and MLP (ratio 4). Returns its keys and values too, for a family whose
    tokens share attention with the backbone (pi0's action expert)."""

    heads: int
    head_dim: int

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        """x (N, L, W), mask (N, L, L) -> (x (N, L, W), (keys, values) (N, L, heads, head_dim))."""
        width = x.shape[-1]
        h = nn.LayerNorm()(x)
        query, key, value = (Projection(self.heads, self.head_dim, name=n)(h) for n in ("query", "key", "value"))
        x = x + AttentionOutput(width)(attend(query, key, value, mask))
        return x + MLP((4 * width, width))(nn.LayerNorm()(x)), (key, value)


class ObservationTokens(nn.Module):
    """The last observation of a window -> (B, N, W) tokens: the patches of each of ``config.cameras``
    (``rgb``) and object-state tokens (``low_dim``), each source with its own learned positions."""

    config: VLAConfig
    width: int

    @nn.compact
    def __call__(self, observation: Batch) -> jax.Array:
        c = self.config
        parts = []
        if c.uses_cameras:
            for camera in c.cameras:
                images = observation[camera][:, -1].astype(jnp.float32) / 127.5 - 1.0  # (B, H, W, 3)
                patches = nn.Conv(self.width, (c.patch_size,) * 2, (c.patch_size,) * 2, padding="VALID",
                                  name=f"{camera}_patches")(images)
                patches = patches.reshape(patches.shape[0], -1, self.width)
                parts.append(patches + self.param(f"{camera}_positions", nn.initializers.normal(0.02),
                                                  patches.shape[1:]))
        if "low_dim" in c.observation:
            objects = nn.Dense(c.object_tokens * self.width, name="object_state")(observation["object_state"][:, -1])
            objects = objects.reshape(objects.shape[0], c.object_tokens, self.width)
            parts.append(objects + self.param("object_positions", nn.initializers.normal(0.02),
                                              objects.shape[1:]))
        return jnp.concatenate(parts, axis=1)


def observation_token_count(config: VLAConfig) -> int:
    """N, the number of observation tokens of a config (camera patches and object-state tokens)."""
    per_camera = (config.image_size // config.patch_size) ** 2
    patches = len(config.cameras) * per_camera if config.uses_cameras else 0
    return patches + (config.object_tokens if "low_dim" in config.observation else 0)


@struct.dataclass
class BackboneOutput:
    """What the heads read. L = observation tokens + ``TOKEN_LENGTH`` instruction tokens + any suffix tokens.

    Attributes:
        hidden: (B, L, W) the last layer's hidden states, layer-normalised.
        layers: one (B, L, W) per block, its output hidden states (the layer-wise heads' context).
        keys, values: one (B, L, heads, head_dim) per block (shared attention).
        valid: (B, L) bool, False for instruction padding (never attended to).
    """

    hidden: jax.Array
    layers: tuple[jax.Array, ...]
    keys: tuple[jax.Array, ...]
    values: tuple[jax.Array, ...]
    valid: jax.Array


class Backbone(nn.Module):
    """[observation tokens | instruction tokens | suffix] -> ``BackboneOutput``, under the block rule."""

    config: VLAConfig

    @nn.compact
    def __call__(self, observation: Batch, suffix: jax.Array | None = None,
                 suffix_blocks: jax.Array | None = None) -> BackboneOutput:
        """observation: a batch's observation keys; suffix (B, S, W) tokens appended after the instruction with
        their blocks (S,) int >= 1 (None: no suffix)."""
        c = self.config
        tokens = observation["instruction_tokens"]
        if tokens.shape[-1] != TOKEN_LENGTH:
            raise ValueError(f"instruction_tokens have {tokens.shape[-1]} ids, the backbone expects {TOKEN_LENGTH}")
        words = nn.Embed(c.vocab_size, c.width, name="words")(tokens)
        words = words + self.param("word_positions", nn.initializers.normal(0.02), (TOKEN_LENGTH, c.width))
        seen = ObservationTokens(c, c.width, name="observation")(observation)
        parts, valid = [seen, words], [jnp.ones(seen.shape[:2], bool), tokens != 0]
        blocks = [jnp.zeros(seen.shape[1] + TOKEN_LENGTH, jnp.int32)]
        if suffix is not None:
            parts.append(suffix)
            valid.append(jnp.ones(suffix.shape[:2], bool))
            blocks.append(jnp.asarray(suffix_blocks, jnp.int32))
        x, valid = jnp.concatenate(parts, axis=1), jnp.concatenate(valid, axis=1)
        mask = block_attention_mask(valid, jnp.concatenate(blocks))
        layers, keys, values = [], [], []
        for _ in range(c.depth):
            x, (key, value) = Block(c.heads, c.head_dim)(x, mask)
            layers.append(x)
            keys.append(key)
            values.append(value)
        return BackboneOutput(nn.LayerNorm()(x), tuple(layers), tuple(keys), tuple(values), valid)
