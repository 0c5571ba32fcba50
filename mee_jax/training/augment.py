"""Image augmentation of training batches: random shifts (DrQ) and colour jitter, pure JAX, in the train step.

Both draw their random parameters per *window* and apply them to all T history steps of it, so a window stays
a temporally consistent clip (a shift that jumped between steps would look like camera motion the policy has
to explain). Images stay uint8 in and out: the batch contract (:mod:`mee_jax.batch`) does not change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax.batch import CAMERA_KEYS

# ITU-R 601 luma weights, as torchvision's rgb_to_grayscale. NumPy, not jnp: a jnp array made at import time
# would start the JAX backend before an entry point has set its XLA flags (mee_jax.platform.configure).
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def random_shift(images: jax.Array, rng: jax.Array, pad: int) -> jax.Array:
    """uint8 (B, T, H, W, 3) -> uint8 (B, T, H, W, 3): each window padded by ``pad`` pixels (edge replication)
    and cropped back at a random integer offset in [0, 2·pad]² — the same offset for its T steps, independent
    across windows (DrQ's shift, robomimic's crop of a padded image). No interpolation: pixels are copied."""
    if pad == 0:
        return images
    _, t, h, w, c = images.shape
    padded = jnp.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(rng, (images.shape[0], 2), 0, 2 * pad + 1)

    def crop(window: jax.Array, offset: jax.Array) -> jax.Array:  # (T, H + 2p, W + 2p, 3) -> (T, H, W, 3)
        return jax.lax.dynamic_slice(window, (0, offset[0], offset[1], 0), (t, h, w, c))

    return jax.vmap(crop)(padded, offsets)


def _grayscale(images: jax.Array) -> jax.Array:
    """float (..., 3) -> float (..., 1): the luma of each pixel."""
    return (images @ _LUMA)[..., None]


def apply_color_factors(images: jax.Array, factors: jax.Array) -> jax.Array:
    """uint8 (B, T, H, W, 3) and float (B, 3) per-window (brightness, contrast, saturation) factors -> uint8.

    torchvision's definitions, in that fixed order, each clipped to [0, 255] as torchvision clips: brightness
    scales the pixels; contrast blends each frame with the mean luma of that frame; saturation blends each
    pixel with its own luma. Factors of 1 leave the images unchanged; the result is rounded back to uint8.
    """
    x = images.astype(jnp.float32)
    brightness, contrast, saturation = (factors[:, i].reshape(-1, 1, 1, 1, 1) for i in range(3))
    x = jnp.clip(x * brightness, 0.0, 255.0)
    mean = _grayscale(x).mean(axis=(2, 3), keepdims=True)  # (B, T, 1, 1, 1)
    x = jnp.clip(mean + contrast * (x - mean), 0.0, 255.0)
    gray = _grayscale(x)
    x = jnp.clip(gray + saturation * (x - gray), 0.0, 255.0)
    return jnp.round(x).astype(jnp.uint8)


def color_jitter(images: jax.Array, rng: jax.Array, strength: float) -> jax.Array:
    """uint8 (B, T, H, W, 3) -> uint8 (B, T, H, W, 3): brightness, contrast and saturation factors drawn
    uniformly in [1 - strength, 1 + strength], one triple per window shared by its T steps
    (:func:`apply_color_factors`). Strength 0 returns the images as they are."""
    if strength == 0:
        return images
    factors = jax.random.uniform(rng, (images.shape[0], 3), minval=1.0 - strength, maxval=1.0 + strength)
    return apply_color_factors(images, factors)


def augment_observation(batch: dict, rng: jax.Array, shift: int, jitter: float) -> dict:
    """The batch with its camera images (``image``, ``wrist_image``, whichever are present: low-dimensional
    batches have none) shifted by up to ``shift`` pixels, then colour-jittered with ``jitter``; every camera
    gets its own draws. With both 0 the batch itself is returned and nothing is traced."""
    if shift == 0 and jitter == 0:
        return batch
    augmented = dict(batch)
    for index, key in enumerate(CAMERA_KEYS):
        if key in batch:
            shift_rng, jitter_rng = jax.random.split(jax.random.fold_in(rng, index))
            augmented[key] = color_jitter(random_shift(batch[key], shift_rng, shift), jitter_rng, jitter)
    return augmented
