"""The paper's corruption models (appendix "Noise Types"), as pure functions.

Image noise (after CronusVLA's setup): horizontal motion blur with a normalised linear kernel of size 5,
salt-and-pepper on a fraction 0.2 of the pixels (salt and pepper equally likely; a corrupted pixel has all
three channels set to 255 or 0), additive Gaussian noise with sigma 10 on the 0-255 scale. Images are uint8
``(..., H, W, 3)`` in and out. Each has a NumPy version (corrupting training data, seeded by a
``np.random.Generator``) and a ``*_jax`` version (corrupting observations inside a jitted rollout, seeded by a
PRNG key); the blur is deterministic and both versions agree exactly.

Action noise: Cauchy noise (location 0, scale gamma = 0.02) and impulse noise (with probability p = 0.05 per
step the whole action vector gets a zero-mean Gaussian offset delta of scale 0.5 — "large" next to the
actions' spread; the paper's a + delta with delta in R^d). ``impulse_element`` is the authors' code's variant:
each action element is hit on its own with the same p, by the same N(0, 0.5^2) offset (docs/protocol.md).
All are applied to every action dimension and the corrupted actions are clipped to the env's action bounds
(the paper truncates the Cauchy noise "to a bounded range"; clipping the impulses too keeps every target a
valid env action). Actions are float32 ``(N, D)``.

When the noise is drawn (``ACTION_NOISE_DRAWS``): ``once``, on the raw actions of the kept training episodes
(the default: a fixed corrupted dataset); ``per_batch``, anew on every training batch's normalised targets, as the
authors' code does (``corrupt_normalized_actions``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

MOTION_BLUR_KERNEL = 5
SALT_AND_PEPPER_FRACTION = 0.2
GAUSSIAN_SIGMA = 10.0
CAUCHY_SCALE = 0.02
IMPULSE_PROBABILITY = 0.05
IMPULSE_SCALE = 0.5
ACTION_BOUNDS = (-1.0, 1.0)

IMAGE_NOISES = ("motion_blur", "salt_and_pepper", "gaussian")
ACTION_NOISES = ("cauchy", "impulse", "impulse_element")
ACTION_NOISE_DRAWS = ("once", "per_batch")


def _check_images(images) -> None:
    if images.dtype != np.uint8 or images.ndim < 3 or images.shape[-1] != 3:
        raise ValueError(f"expected uint8 images (..., H, W, 3), got {images.dtype} {tuple(images.shape)}")


def _check_kernel_size(kernel_size: int) -> None:
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"motion blur kernel size must be odd and positive, got {kernel_size}")


def _motion_blur(xp, images, kernel_size: int):
    """The horizontal box blur of ``motion_blur`` written once for NumPy and jax.numpy (``xp``)."""
    _check_images(images)
    _check_kernel_size(kernel_size)
    half = kernel_size // 2
    pad = [(0, 0)] * (images.ndim - 2) + [(half, half), (0, 0)]
    padded = xp.pad(images.astype(xp.float32), pad, mode="reflect")
    width = images.shape[-2]
    total = sum(padded[..., shift : shift + width, :] for shift in range(kernel_size))
    return xp.rint(total / kernel_size).astype(xp.uint8)


def motion_blur(images: np.ndarray, kernel_size: int = MOTION_BLUR_KERNEL) -> np.ndarray:
    """Mean over ``kernel_size`` horizontal neighbours (borders reflected without repeating the edge pixel,
    like OpenCV's default), rounded to the nearest integer."""
    return _motion_blur(np, images, kernel_size)


def motion_blur_jax(images: jax.Array, kernel_size: int = MOTION_BLUR_KERNEL) -> jax.Array:
    """``motion_blur`` in jax.numpy (same result bit for bit)."""
    return _motion_blur(jnp, images, kernel_size)


def salt_and_pepper(
    images: np.ndarray, rng: np.random.Generator, fraction: float = SALT_AND_PEPPER_FRACTION
) -> np.ndarray:
    """Each pixel independently becomes white (prob ``fraction/2``) or black (prob ``fraction/2``)."""
    _check_images(images)
    draw = rng.random(images.shape[:-1])[..., None]
    salted = np.where(draw < fraction / 2, np.uint8(255), images)
    return np.where((draw >= fraction / 2) & (draw < fraction), np.uint8(0), salted)


def salt_and_pepper_jax(
    images: jax.Array, key: jax.Array, fraction: float = SALT_AND_PEPPER_FRACTION
) -> jax.Array:
    """``salt_and_pepper`` in jax.numpy (same distribution, different random stream)."""
    _check_images(images)
    draw = jax.random.uniform(key, images.shape[:-1])[..., None]
    salted = jnp.where(draw < fraction / 2, jnp.uint8(255), images)
    return jnp.where((draw >= fraction / 2) & (draw < fraction), jnp.uint8(0), salted)


def gaussian_noise(images: np.ndarray, rng: np.random.Generator, sigma: float = GAUSSIAN_SIGMA) -> np.ndarray:
    """Adds N(0, sigma^2) to every channel value, rounds and clips to 0-255."""
    _check_images(images)
    noisy = images + rng.normal(0.0, sigma, images.shape)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def gaussian_noise_jax(images: jax.Array, key: jax.Array, sigma: float = GAUSSIAN_SIGMA) -> jax.Array:
    """``gaussian_noise`` in jax.numpy."""
    _check_images(images)
    noisy = images + sigma * jax.random.normal(key, images.shape)
    return jnp.clip(jnp.rint(noisy), 0, 255).astype(jnp.uint8)


# The image noises by name, each (images, random source) -> images: a NumPy Generator or a JAX key.
_NUMPY_IMAGE_NOISES = {"motion_blur": lambda images, rng: motion_blur(images), "salt_and_pepper": salt_and_pepper,
                       "gaussian": gaussian_noise}
_JAX_IMAGE_NOISES = {"motion_blur": lambda images, key: motion_blur_jax(images),
                     "salt_and_pepper": salt_and_pepper_jax, "gaussian": gaussian_noise_jax}


def _image_noise(table: dict, kind: str):
    if kind not in table:
        raise ValueError(f"unknown image noise {kind!r}; expected one of {IMAGE_NOISES}")
    return table[kind]


def corrupt_images(kind: str, images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The image noise ``kind`` (one of ``IMAGE_NOISES``) with the paper's parameters, in NumPy."""
    return _image_noise(_NUMPY_IMAGE_NOISES, kind)(images, rng)


def corrupt_images_jax(kind: str, images: jax.Array, key: jax.Array) -> jax.Array:
    """The image noise ``kind`` with the paper's parameters, in jax.numpy (``kind`` is static under jit)."""
    return _image_noise(_JAX_IMAGE_NOISES, kind)(images, key)


def cauchy_noise(
    actions: np.ndarray,
    rng: np.random.Generator,
    scale: float = CAUCHY_SCALE,
    bounds: tuple[float, float] = ACTION_BOUNDS,
) -> np.ndarray:
    """``actions + scale * standard_cauchy``, clipped to ``bounds``."""
    noisy = actions + scale * rng.standard_cauchy(actions.shape)
    return np.clip(noisy, *bounds).astype(actions.dtype)


def impulse_noise(
    actions: np.ndarray,
    rng: np.random.Generator,
    probability: float = IMPULSE_PROBABILITY,
    scale: float = IMPULSE_SCALE,
    bounds: tuple[float, float] = ACTION_BOUNDS,
    per_element: bool = False,
) -> np.ndarray:
    """With probability ``probability`` per step (row), adds ``delta ~ N(0, scale^2 I)``; clipped to ``bounds``.

    ``per_element``: each element is hit independently instead, and only that element changes, so a step has
    Binomial(D, p) corrupted dimensions instead of all or none (the ``impulse_element`` kind)."""
    hit_shape = actions.shape if per_element else actions.shape[:-1] + (1,)
    hit = rng.random(hit_shape) < probability
    delta = rng.normal(0.0, scale, actions.shape)
    return np.clip(np.where(hit, actions + delta, actions), *bounds).astype(actions.dtype)


def corrupt_actions(kind: str, actions: np.ndarray, rng: np.random.Generator,
                    bounds: tuple[float, float] = ACTION_BOUNDS) -> np.ndarray:
    """The action noise ``kind`` (one of ``ACTION_NOISES``) with the paper's parameters, clipped to ``bounds``."""
    if kind == "cauchy":
        return cauchy_noise(actions, rng, bounds=bounds)
    if kind == "impulse":
        return impulse_noise(actions, rng, bounds=bounds)
    if kind == "impulse_element":
        return impulse_noise(actions, rng, per_element=True, bounds=bounds)
    raise ValueError(f"unknown action noise {kind!r}; expected one of {ACTION_NOISES}")


def corrupt_normalized_actions(kind: str, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The noise ``kind`` on normalised targets ``(..., D)`` (q01 -> -1, q99 -> +1), the authors' per-batch draw.

    A noisy value is clipped to [-1, 1], widened to the clean value where that lies outside (the 2% of clean
    targets past the quantiles stay as they are), so a Cauchy draw cannot send a target far off the data."""
    noisy = corrupt_actions(kind, actions, rng, bounds=(-np.inf, np.inf))
    return np.clip(noisy, np.minimum(actions, -1.0), np.maximum(actions, 1.0)).astype(actions.dtype)
