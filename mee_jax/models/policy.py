"""The policy contract: the shared config fields, the ``Policy`` interface the train step and evaluation call,
and the regression policy (BC-RNN, BC-Transformer) built on it.

A policy is a Flax module plus three pure, jit-able functions:

* ``init(rng, batch) -> params``: the Flax variables, deterministic from ``rng``;
* ``errors(params, batch, rng) -> (errors (..., K, D), mask (..., K))``: the error tensor the loss
  computes MSE and T-MEE on with ``where=mask``; padded history steps and chunk steps past an episode end
  are False in the mask and do not influence the kept errors;
* ``act(params, observation, rng) -> (B, K, D)``: the action chunk at the last history step.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from mee_jax.batch import (
    CAMERA_KEYS,
    OBSERVATION_KEYS,
    OBSERVATION_MODES,
    STATE_DIM,
    TOKEN_LENGTH,
    check_cameras,
)

Params = Any
Batch = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class WindowConfig:
    """Fields every policy shares: the window shape and what the policy observes.

    Attributes:
        history: T, history steps per window (the temporal models' maximum sequence length).
        chunk: K, action steps predicted at every history step.
        action_dim: D.
        image_size: the camera resolution the preset is meant for; tests, benchmarks and the data pipeline use
            it.
        vocab_size: size of the word-id vocabulary of ``instruction_tokens`` (id 0 is padding). Ids outside
            ``[0, vocab_size)`` give NaN embeddings, so set it to the dataset tokenizer's vocabulary size.
        observation: what the policy sees besides proprioception and the instruction (``mee_jax.batch.
            OBSERVATION_MODES``): ``"rgb"`` the cameras, ``"low_dim"`` the object state, ``"rgb_low_dim"`` both.
        object_state_dim: size of the object state (the suite's; 0 when ``observation`` has no ``low_dim``).
        cameras: the observation keys of the cameras it encodes with ``rgb``, a subsequence of ``mee_jax.batch.
            CAMERA_KEYS``: the suite's (``envs.suite_cameras``), ``("image",)`` for Bridge. Each camera has its own
            encoder parameters, named by its key; the presets have both.
    """

    history: int
    chunk: int
    action_dim: int
    image_size: int
    vocab_size: int
    observation: str
    object_state_dim: int
    cameras: tuple[str, ...]

    def __post_init__(self):
        if self.observation not in OBSERVATION_MODES:
            raise ValueError(f"observation must be one of {OBSERVATION_MODES}, got {self.observation!r}")
        check_cameras(self.cameras)
        if ("low_dim" in self.observation) != (self.object_state_dim > 0):
            raise ValueError(f"observation {self.observation!r} needs object_state_dim > 0 exactly when it "
                             f"includes low_dim, got {self.object_state_dim}")

    @property
    def uses_cameras(self) -> bool:
        return "rgb" in self.observation


@dataclasses.dataclass(frozen=True)
class PolicyConfig(WindowConfig):
    """The window (``WindowConfig``) and the observation encoder of ``encoders.py`` (the paper's small models).

    The encoder accepts any image size (its spatial softmax makes the parameter count independent of it).

    Attributes:
        language_features: width of the instruction embedding.
        stem_width: channels of the ResNet stem.
        stage_widths: channels of the ResNet stages kept (ResNet-18 keeps (64, 128) after removing its last
            four layers); every stage after the first halves the resolution.
        blocks_per_stage: basic blocks per stage (2 in ResNet-18).
        norm_groups: GroupNorm groups in the image encoder.
        keypoints: spatial-softmax keypoints per camera.
        image_features: output width per camera.
        state_features: output width of the proprioception encoder.
    """

    language_features: int
    stem_width: int
    stage_widths: tuple[int, ...]
    blocks_per_stage: int
    norm_groups: int
    keypoints: int
    image_features: int
    state_features: int


ERROR_KINDS = ("target", "action")


@dataclasses.dataclass(frozen=True)
class GenerativeConfig(PolicyConfig):
    """Fields shared by the generative heads (BC-DP, flow matching), beyond ``PolicyConfig``.

    Attributes:
        width, depth, heads: the causal temporal transformer over the history steps (the backbone).
        denoiser_width, denoiser_depth, denoiser_heads: the transformer over the K chunk tokens that
            predicts the noise (BC-DP) or the velocity (flow matching).
        repeats: R, noise draws per sample and step during training (the paper's BC-DP uses 8). They share one
            backbone pass, and appear as the leading axis of the errors.
        head_steps: P, the head is trained at the last P history steps (P = T uses the whole error set
            ``{e^t_{b,k}}`` like the regression policies; P = 1 is the cheaper Diffusion-Policy style).
        error_kind: what ``errors`` returns: ``"target"``, the regression target's error (predicted - true
            noise, or velocity), which is what the paper's authors feed to MEE; or ``"action"``, the implied action
            error (the one-step estimate of the clean chunk - the action chunk).
    """

    width: int
    depth: int
    heads: int
    denoiser_width: int
    denoiser_depth: int
    denoiser_heads: int
    repeats: int
    head_steps: int
    error_kind: str

    def __post_init__(self):
        super().__post_init__()
        if self.error_kind not in ERROR_KINDS:
            raise ValueError(f"error_kind must be one of {ERROR_KINDS}, got {self.error_kind!r}")
        if not 1 <= self.head_steps <= self.history:
            raise ValueError(f"head_steps must be in [1, history={self.history}], got {self.head_steps}")


# The shared fields of the two presets; each policy file adds its own fields to these.
SHARED_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "history": 10,
        "chunk": 10,
        "action_dim": 7,
        "image_size": 128,
        "vocab_size": 1024,
        "language_features": 128,
        "stem_width": 64,
        "stage_widths": (64, 128),
        "blocks_per_stage": 2,
        "norm_groups": 16,
        "keypoints": 32,
        "image_features": 64,
        "state_features": 64,
        "observation": "rgb",
        "object_state_dim": 0,
        "cameras": CAMERA_KEYS,
    },
    # CPU demos that must learn in minutes: 4 steps of history, 8-step chunks, twice the tiny widths or more.
    "small": {
        "history": 4,
        "chunk": 8,
        "action_dim": 7,
        "image_size": 64,
        "vocab_size": 64,
        "language_features": 32,
        "stem_width": 16,
        "stage_widths": (32, 64),
        "blocks_per_stage": 1,
        "norm_groups": 8,
        "keypoints": 16,
        "image_features": 64,
        "state_features": 64,
        "observation": "rgb",
        "object_state_dim": 0,
        "cameras": CAMERA_KEYS,
    },
    "tiny": {
        "history": 2,
        "chunk": 4,
        "action_dim": 7,
        "image_size": 32,
        "vocab_size": 32,
        "language_features": 16,
        "stem_width": 16,
        "stage_widths": (16, 32),
        "blocks_per_stage": 1,
        "norm_groups": 4,
        "keypoints": 8,
        "image_features": 32,
        "state_features": 16,
        "observation": "rgb",
        "object_state_dim": 0,
        "cameras": CAMERA_KEYS,
    },
}

# The presets' fields of the two generative heads (BC-DP, flow matching), which compare at one size: each head
# adds its ``repeats`` and its step counts to these.
GENERATIVE_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {**SHARED_PRESETS["paper"], "width": 384, "depth": 4, "heads": 6, "denoiser_width": 768,
              "denoiser_depth": 8, "denoiser_heads": 12, "head_steps": 10, "error_kind": "target"},
    "small": {**SHARED_PRESETS["small"], "width": 128, "depth": 2, "heads": 4, "denoiser_width": 128,
              "denoiser_depth": 2, "denoiser_heads": 4, "head_steps": 4, "error_kind": "target"},
    "tiny": {**SHARED_PRESETS["tiny"], "width": 32, "depth": 1, "heads": 4, "denoiser_width": 64,
             "denoiser_depth": 1, "denoiser_heads": 4, "head_steps": 2, "error_kind": "target"},
}


def observation_of(batch: Batch) -> Batch:
    """The keys of a batch a policy may read (never ``actions``, ``action_mask`` or ``task_id``); a batch may lack
    some (a low-dim batch has no cameras), and the encoder asks for those its observation mode needs."""
    return {key: batch[key] for key in OBSERVATION_KEYS if key in batch}


def step_mask(batch: Batch) -> jax.Array:
    """``action_mask & obs_mask``: (B, T, K) bool, True where an error counts."""
    return jnp.logical_and(batch["action_mask"], batch["obs_mask"][:, :, None])


def head_targets(batch: Batch, config: GenerativeConfig) -> tuple[jax.Array, jax.Array]:
    """The actions and mask a generative head is trained on.

    Returns:
        actions (B, P, K, D) of the last P = ``head_steps`` history steps, and the mask (R, B, P, K) of the
        errors (``action_mask & obs_mask`` of those steps, broadcast over the R = ``repeats`` noise draws).
    """
    p = config.head_steps
    mask = step_mask(batch)[:, -p:]
    return batch["actions"][:, -p:], jnp.broadcast_to(mask, (config.repeats, *mask.shape))


def example_batch(config: WindowConfig, batch_size: int = 1) -> Batch:
    """An abstract (``jax.ShapeDtypeStruct``) batch of the config's shapes (its cameras, with ``rgb``), for
    ``jax.eval_shape`` and counting."""
    b, t, k, s = batch_size, config.history, config.chunk, config.image_size
    cameras = {key: ((b, t, s, s, 3), jnp.uint8) for key in config.cameras}
    objects = {"object_state": ((b, t, config.object_state_dim), jnp.float32)}
    spec = {
        **(cameras if config.uses_cameras else {}),
        **(objects if config.object_state_dim else {}),
        "state": ((b, t, STATE_DIM), jnp.float32),
        "obs_mask": ((b, t), jnp.bool_),
        "instruction_tokens": ((b, TOKEN_LENGTH), jnp.int32),
        "task_id": ((b,), jnp.int32),
        "actions": ((b, t, k, config.action_dim), jnp.float32),
        "action_mask": ((b, t, k), jnp.bool_),
    }
    return {key: jax.ShapeDtypeStruct(shape, dtype) for key, (shape, dtype) in spec.items()}


def parameter_count(params: Params) -> int:
    """Number of scalars in a (possibly abstract) variables tree."""
    return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(params)))


@dataclasses.dataclass(frozen=True)
class Policy:
    """A policy: a Flax module with its config and the three functions of the contract (module docstring).

    Attributes:
        name: the registry name (``"bc_rnn"``, ...).
        config: the frozen config it was built from.
        module: the Flax module holding the parameters.
    """

    name: str
    config: WindowConfig
    module: nn.Module

    @property
    def chunk(self) -> int:
        """K, the action-chunk length."""
        return self.config.chunk

    @property
    def history(self) -> int:
        """T, the number of history steps the policy reads."""
        return self.config.history

    @property
    def base_loss(self) -> str:
        """The base loss MEE is added to: ``"mse"`` (the Objective's), or ``"l1"`` for a policy trained on the
        mean absolute error (the OFT family)."""
        return "mse"

    def init(self, rng: jax.Array, batch: Batch) -> Params:
        """Flax variables for a batch (or an observation) of this config's shapes."""
        raise NotImplementedError

    def errors(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The error tensor the loss uses and its mask (see the subclasses for the leading layout)."""
        raise NotImplementedError

    def act(self, params: Params, observation: Batch, rng: jax.Array) -> jax.Array:
        """The action chunk (B, K, D) float32 at the last history step."""
        raise NotImplementedError


class RegressionPolicy(Policy):
    """A policy whose module maps an observation to one chunk per history step, (B, T, K, D).

    ``errors`` returns ``prediction - actions`` (B, T, K, D) with the mask ``action_mask & obs_mask`` (B, T,
    K); ``rng`` is unused (no dropout, no sampling), and so is it in ``act``.
    """

    def init(self, rng: jax.Array, batch: Batch) -> Params:
        return self.module.init(rng, observation_of(batch))

    def errors(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        del rng
        prediction = self.module.apply(params, observation_of(batch))
        return prediction - batch["actions"], step_mask(batch)

    def act(self, params: Params, observation: Batch, rng: jax.Array) -> jax.Array:
        del rng
        return self.module.apply(params, observation_of(observation))[:, -1]



class GenerativePolicy(Policy):
    """A generative head (BC-DP, flow matching): its module's training forward takes the observation, noisy
    chunks (R, B, P, K, D), their times (R, B, P) and chunk mask (R, B, P, K); ``errors`` returns (R, B, P, K, D)
    errors and their (R, B, P, K) mask (``GenerativeConfig``)."""

    time_dtype: ClassVar[Any] = None  # of the times the module is initialised with (None: JAX's float)

    def init(self, rng: jax.Array, batch: Batch) -> Params:
        c = self.config
        observation = observation_of(batch)
        lead = (c.repeats, observation["obs_mask"].shape[0], c.head_steps)
        return self.module.init(
            rng,
            observation,
            jnp.zeros((*lead, c.chunk, c.action_dim)),
            jnp.zeros(lead, self.time_dtype),
            jnp.ones((*lead, c.chunk), bool),
        )
