"""Perception: a FiLM-conditioned ResNet-18-style image encoder (one per camera), a proprioception encoder,
and the observation encoder that turns an observation into one feature vector per history step.

The paper's small models use a ResNet with its last four layers removed (ResNet-18 keeps the stem and its
first two stages), trained from scratch, with the language instruction fused by FiLM. GroupNorm replaces
BatchNorm so that ``apply`` stays pure (no batch statistics to carry) and per-sample (padded samples cannot
leak into others).
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import linen as nn

from mee_jax.batch import observation_keys
from mee_jax.models.language import LearnedInstructionEncoder
from mee_jax.models.layers import TemporalTransformer
from mee_jax.models.policy import Batch, GenerativeConfig, PolicyConfig


class FiLM(nn.Module):
    """Feature-wise affine conditioning ``x * (1 + gamma(c)) + beta(c)`` (Perez et al., 2018).

    Zero-initialised, so every block starts as the unconditioned ResNet block.
    """

    @nn.compact
    def __call__(self, x: jax.Array, condition: jax.Array) -> jax.Array:
        """x (N, H, W, C), condition (N, E) -> (N, H, W, C)."""
        gamma, beta = jnp.split(
            nn.Dense(2 * x.shape[-1], kernel_init=nn.initializers.zeros)(condition), 2, axis=-1
        )
        return x * (1.0 + gamma[:, None, None, :]) + beta[:, None, None, :]


class BasicBlock(nn.Module):
    """The ResNet-18 basic block (two 3x3 convolutions and a shortcut), followed by FiLM."""

    channels: int
    stride: int
    groups: int

    @nn.compact
    def __call__(self, x: jax.Array, condition: jax.Array) -> jax.Array:
        """x (N, H, W, C_in), condition (N, E) -> (N, H / stride, W / stride, channels)."""
        strides = (self.stride, self.stride)
        y = nn.Conv(self.channels, (3, 3), strides, use_bias=False)(x)
        y = nn.relu(nn.GroupNorm(self.groups)(y))
        y = nn.Conv(self.channels, (3, 3), use_bias=False)(y)
        y = nn.GroupNorm(self.groups)(y)
        shortcut = x
        if x.shape[-1] != self.channels or self.stride != 1:
            shortcut = nn.GroupNorm(self.groups)(nn.Conv(self.channels, (1, 1), strides, use_bias=False)(x))
        return FiLM()(nn.relu(y + shortcut), condition)


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of learned keypoint heat maps (Levine et al., 2016; robomimic's encoder).

    Keeps where things are, which a global average pool would lose, with a parameter count that does not
    depend on the image size.
    """

    keypoints: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x (N, H, W, C) -> (N, 2 * keypoints): (x, y) in [-1, 1] per keypoint."""
        n, h, w, _ = x.shape
        logits = nn.Conv(self.keypoints, (1, 1))(x).reshape(n, h * w, self.keypoints)
        weights = jax.nn.softmax(logits, axis=1)
        ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
        grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # (H * W, 2)
        return jnp.einsum("npk,pc->nkc", weights, grid).reshape(n, 2 * self.keypoints)


class ImageEncoder(nn.Module):
    """ResNet-18 stem and stages, FiLM after every block, spatial softmax, linear projection."""

    config: PolicyConfig

    @nn.compact
    def __call__(self, images: jax.Array, condition: jax.Array) -> jax.Array:
        """images (N, H, W, 3) uint8, condition (N, E) -> (N, image_features) float32."""
        c = self.config
        x = images.astype(jnp.float32) / 127.5 - 1.0
        x = nn.Conv(c.stem_width, (7, 7), (2, 2), use_bias=False)(x)
        x = nn.relu(nn.GroupNorm(c.norm_groups)(x))
        x = nn.max_pool(x, (3, 3), (2, 2), padding="SAME")
        for stage, width in enumerate(c.stage_widths):
            for block in range(c.blocks_per_stage):
                stride = 2 if stage > 0 and block == 0 else 1
                x = BasicBlock(width, stride, c.norm_groups)(x, condition)
        return nn.Dense(c.image_features)(SpatialSoftmax(c.keypoints)(x))


class ObjectStateEncoder(nn.Module):
    """The object state (B, T, O) -> (B, T, features): a two-layer MLP whose hidden layer is FiLM-conditioned on
    the instruction, as the image encoders are (which object matters depends on the task)."""

    features: int

    @nn.compact
    def __call__(self, object_state: jax.Array, language: jax.Array) -> jax.Array:
        """object_state (B, T, O) float32, language (B, E) -> (B, T, features) float32."""
        hidden = nn.gelu(nn.Dense(2 * self.features)(object_state))
        gamma, beta = jnp.split(nn.Dense(4 * self.features, kernel_init=nn.initializers.zeros)(language), 2, axis=-1)
        hidden = hidden * (1.0 + gamma[:, None, :]) + beta[:, None, :]
        return nn.Dense(self.features)(nn.gelu(nn.Dense(2 * self.features)(hidden)))


class ObservationEncoder(nn.Module):
    """An observation -> per-step features (B, T, F): per step, the features of each of ``config.cameras``
    (``rgb``; the agent view, and the wrist view where the suite has one; each ``image_features`` wide,
    FiLM-conditioned on the instruction), the object-state features (``low_dim``;
    ``image_features`` wide), the proprioception features (``state_features``) and the instruction embedding
    (``language_features``), concatenated. Padded history steps (``obs_mask`` False) come out
    as zeros, so nothing downstream can depend on their content.
    """

    config: PolicyConfig

    @nn.compact
    def __call__(self, observation: Batch) -> jax.Array:
        """observation: the batch's observation keys (see ``mee_jax.batch``) -> (B, T, F) float32."""
        c = self.config
        obs_mask = observation["obs_mask"]
        b, t = obs_mask.shape
        if t != c.history:
            raise ValueError(f"observation has {t} history steps, the config expects {c.history}")
        language = LearnedInstructionEncoder(c.vocab_size, c.language_features, name="language")(
            observation["instruction_tokens"]
        )
        missing = [key for key in observation_keys(c.observation, c.cameras) if key not in observation]
        if missing:
            raise ValueError(f"observation mode {c.observation!r} needs the keys {missing}, which the batch lacks "
                             f"(it has {sorted(observation)})")
        parts = []
        if c.uses_cameras:
            condition = jnp.repeat(language, t, axis=0)  # (B * T, E), row b * T + t
            parts += [
                ImageEncoder(c, name=key)(observation[key].reshape(b * t, *observation[key].shape[2:]),
                                          condition).reshape(b, t, -1)
                for key in c.cameras
            ]
        if "object_state" in observation_keys(c.observation, c.cameras):
            parts.append(ObjectStateEncoder(c.image_features, name="object_state")(observation["object_state"],
                                                                                 language))
        parts.append(nn.Dense(c.state_features)(nn.gelu(nn.Dense(c.state_features)(observation["state"]))))
        parts.append(jnp.broadcast_to(language[:, None, :], (b, t, c.language_features)))
        features = jnp.concatenate(parts, axis=-1)
        return jnp.where(obs_mask[..., None], features, 0.0)


class HistoryBackbone(nn.Module):
    """BC-Transformer's backbone, the base of the generative heads' modules (BC-DP, flow matching): the
    observation encoder (``observation``) and the causal temporal transformer over its steps (``backbone``). A
    subclass adds its action head in ``setup`` after ``super().setup()``; the submodule names, and so the
    parameter trees of checkpoints, stay those of the modules that set the two up themselves.

    A subclass names its action head: ``head_module`` is built as ``head_module(width, depth, heads)`` of the
    config's ``denoiser_*`` fields into the attribute ``head_name`` (its name in the parameter tree)."""

    config: GenerativeConfig
    head_module: ClassVar[type[nn.Module] | None] = None
    head_name: ClassVar[str] = "head"

    def setup(self):
        c = self.config
        self.observation = ObservationEncoder(c)
        self.backbone = TemporalTransformer(c.width, c.depth, c.heads)
        if self.head_module is not None:
            setattr(self, self.head_name, self.head_module(c.denoiser_width, c.denoiser_depth, c.denoiser_heads))

    def encode(self, observation: Batch) -> jax.Array:
        """Observation -> per-step features (B, T, width); the feature at t reads steps <= t."""
        return self.backbone(self.observation(observation), observation["obs_mask"])
