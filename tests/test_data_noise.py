import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mee_jax.data import noise


def _images(seed=0, shape=(3, 12, 16, 3)):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_motion_blur_against_a_loop_reference():
    images = _images()
    blurred = noise.motion_blur(images)
    width = images.shape[2]
    reference = np.zeros(images.shape)
    for x in range(width):
        for offset in range(-2, 3):
            source = x + offset
            source = -source if source < 0 else (2 * (width - 1) - source if source >= width else source)
            reference[:, :, x] += images[:, :, source] / 5
    np.testing.assert_array_equal(blurred, np.rint(reference).astype(np.uint8))
    # a constant image is unchanged, a vertical edge is spread over 5 columns
    edge = np.zeros((1, 2, 10, 3), np.uint8)
    edge[:, :, 5:] = 250
    np.testing.assert_array_equal(
        noise.motion_blur(edge)[0, 0, :, 0], [0, 0, 0, 50, 100, 150, 200, 250, 250, 250]
    )


def test_motion_blur_jax_matches_numpy_under_jit():
    images = _images(1)
    np.testing.assert_array_equal(
        np.asarray(jax.jit(noise.motion_blur_jax)(jnp.asarray(images))), noise.motion_blur(images)
    )


def _salt_pepper_fractions(noisy, clean):
    changed_white = np.all(noisy == 255, axis=-1) & ~np.all(clean == 255, axis=-1)
    changed_black = np.all(noisy == 0, axis=-1) & ~np.all(clean == 0, axis=-1)
    return changed_white.mean(), changed_black.mean()


def _corrupted(backend: str, kind: str, clean: np.ndarray) -> np.ndarray:
    """``clean`` through ``noise.<kind>`` (NumPy, seeded 0) or its jitted ``<kind>_jax`` (key 0)."""
    if backend == "numpy":
        return getattr(noise, kind)(clean, np.random.default_rng(0))
    return np.asarray(jax.jit(getattr(noise, f"{kind}_jax"))(jnp.asarray(clean), jax.random.key(0)))


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_salt_and_pepper_fraction(backend):
    clean = np.full((8, 64, 64, 3), 128, np.uint8)
    noisy = _corrupted(backend, "salt_and_pepper", clean)
    salt, pepper = _salt_pepper_fractions(noisy, clean)
    # 32768 pixels: binomial standard error of each fraction ~0.0017
    assert abs(salt - 0.1) < 0.01 and abs(pepper - 0.1) < 0.01
    untouched = np.all(noisy == 128, axis=-1)
    assert abs(untouched.mean() - 0.8) < 0.01
    assert np.all(untouched | np.all(noisy == 255, axis=-1) | np.all(noisy == 0, axis=-1))  # whole pixels


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_gaussian_noise_sigma(backend):
    noisy = _corrupted(backend, "gaussian_noise", np.full((4, 64, 64, 3), 100, np.uint8))
    difference = noisy.astype(np.float64) - 100
    assert noisy.dtype == np.uint8
    assert abs(difference.mean()) < 0.2
    assert abs(difference.std() - np.sqrt(10.0**2 + 1 / 12)) < 0.15  # rounding adds 1/12 of variance


def test_gaussian_noise_clips_to_the_byte_range():
    noisy = noise.gaussian_noise(
        np.array([[[[0, 255, 0]]]], np.uint8).repeat(1000, 1), np.random.default_rng(1)
    )
    assert noisy[..., 0].min() == 0 and noisy[..., 1].max() == 255


def test_corrupt_images_dispatch_and_unknown_kind():
    images = _images(2)
    np.testing.assert_array_equal(
        noise.corrupt_images("motion_blur", images, np.random.default_rng(0)), noise.motion_blur(images)
    )
    with pytest.raises(ValueError, match="unknown image noise 'fog'"):
        noise.corrupt_images("fog", images, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"expected uint8 images \(..., H, W, 3\), got float32"):
        noise.motion_blur(images.astype(np.float32))


def test_cauchy_noise_median_absolute_deviation():
    actions = np.zeros((20000, 7), np.float32)
    noisy = noise.cauchy_noise(actions, np.random.default_rng(0))
    # the median of |Cauchy(0, gamma)| is gamma
    assert abs(np.median(np.abs(noisy)) - 0.02) < 0.001
    assert noisy.min() >= -1 and noisy.max() <= 1
    assert np.mean(np.abs(noisy) == 1) > 0  # the heavy tail reaches the bounds (P(|e| > 1) ~ 1.3 %)
    assert noisy.dtype == np.float32


def test_impulse_noise_probability_and_spread():
    actions = np.full((20000, 7), 0.1, np.float32)
    noisy = noise.impulse_noise(actions, np.random.default_rng(0))
    hit = np.any(noisy != actions, axis=1)
    assert abs(hit.mean() - 0.05) < 0.005  # standard error ~0.0015
    offsets = (noisy - actions)[hit]
    inside = np.abs(actions[hit] + offsets) < 0.99  # not clipped
    assert abs(offsets[inside].std() - 0.5) < 0.1
    assert noisy.min() >= -1 and noisy.max() <= 1


def _binomial_band(rate: float, probability: float, trials: int) -> bool:
    """Whether an observed rate lies within 5 standard deviations of a Binomial(trials, probability) rate."""
    return abs(rate - probability) < 5 * math.sqrt(probability * (1 - probability) / trials)


def test_impulse_noise_hits_whole_steps():
    # The paper's impulse: a + delta, delta in R^d, with probability p per step. Zero actions: a hit entry
    # always changes (a Gaussian offset is never 0, and clipping to [-1, 1] keeps it non-zero).
    actions = np.zeros((20000, 7), np.float32)
    changed = noise.corrupt_actions("impulse", actions, np.random.default_rng(1)) != actions
    hits_per_step = changed.sum(axis=1)
    assert set(np.unique(hits_per_step).tolist()) == {0, 7}  # all D entries of a step change together
    assert _binomial_band(np.mean(hits_per_step == 7), noise.IMPULSE_PROBABILITY, len(actions))


def test_impulse_element_noise_hits_single_elements():
    actions = np.zeros((20000, 7), np.float32)
    noisy = noise.corrupt_actions("impulse_element", actions, np.random.default_rng(2))
    changed = noisy != actions
    p = noise.IMPULSE_PROBABILITY
    assert _binomial_band(changed.mean(), p, changed.size)  # each element on its own with probability p
    # Steps with some but not all entries hit are common (P(1 <= hits <= 6) = 1 - 0.95^7 - 0.05^7 ≈ 0.30), and
    # the share of steps hit at all is 1 - (1 - p)^D, not p.
    hits_per_step = changed.sum(axis=1)
    assert _binomial_band(np.mean(hits_per_step > 0), 1 - (1 - p) ** 7, len(actions))
    assert np.mean((hits_per_step > 0) & (hits_per_step < 7)) > 0.25
    offsets = noisy[changed]
    inside = np.abs(offsets) < 0.99  # not clipped
    assert abs(offsets[inside].std() - noise.IMPULSE_SCALE) < 0.1
    assert noisy.min() >= -1 and noisy.max() <= 1 and noisy.dtype == np.float32
    assert "impulse_element" in noise.ACTION_NOISES


class _FixedDraws:
    """A stand-in for np.random.Generator whose Cauchy draws are given."""

    def __init__(self, draws):
        self.draws = np.asarray(draws, np.float64)

    def standard_cauchy(self, shape):
        assert shape == self.draws.shape
        return self.draws


def test_normalised_targets_are_clipped_to_the_unit_range_or_their_clean_value():
    clean = np.array([[0.5, 1.5, -2.0, 0.9]], np.float32)
    # scale 0.02: offsets +0.2, +2, -2, +2 -> 0.7 (kept), 3.5 (clipped to its clean 1.5), -4 (to its clean -2),
    # 2.9 (to 1, the clean value lies inside the unit range).
    noisy = noise.corrupt_normalized_actions("cauchy", clean, _FixedDraws([[10.0, 100.0, -100.0, 100.0]]))
    np.testing.assert_allclose(noisy, [[0.7, 1.5, -2.0, 1.0]], rtol=1e-6)
    assert noisy.dtype == np.float32
