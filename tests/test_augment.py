"""Image augmentation (random shift, colour jitter) against NumPy and hand-made references, in the step."""

import itertools

import jax
import numpy as np
import pytest
from flax import jax_utils
from tiny_steps import tiny_sgd_setup

from mee_jax.data.loader import split_for_devices
from mee_jax.losses import Objective
from mee_jax.training.augment import apply_color_factors, augment_observation, color_jitter, random_shift
from mee_jax.training.step import StepOptions, make_train_step


def random_images(seed: int, shape: tuple[int, ...]) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)


def shift_offsets(images: np.ndarray, shifted: np.ndarray, pad: int) -> list[list[tuple[int, int]]]:
    """For each window, every offset (dy, dx) at which the edge-padded NumPy window, sliced there, equals the
    shifted window at all its T steps."""
    _, _, h, w, _ = images.shape
    padded = np.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = itertools.product(range(2 * pad + 1), repeat=2)
    found = [[] for _ in images]
    for dy, dx in offsets:
        for b in range(len(images)):
            if np.array_equal(padded[b, :, dy:dy + h, dx:dx + w], shifted[b]):
                found[b].append((dy, dx))
    return found


def test_random_shift_is_an_edge_padded_crop_with_one_offset_per_window():
    pad = 2
    images = random_images(0, (64, 3, 6, 5, 3))
    shifted = np.asarray(jax.jit(random_shift, static_argnums=2)(images, jax.random.key(0), pad))
    assert shifted.dtype == np.uint8 and shifted.shape == images.shape
    found = shift_offsets(images, shifted, pad)
    # Every window matches the padded NumPy window at one offset for all T steps at once (random pixels make
    # the offset unique), so its T steps share the offset.
    assert all(len(offsets) == 1 for offsets in found)
    drawn = np.array([offsets[0] for offsets in found])
    assert drawn.min() == 0 and drawn.max() == 2 * pad  # the whole range [0, 2·pad] is drawn...
    assert len({tuple(offset) for offset in drawn}) > 10  # ...independently per window


def test_random_shift_replicates_the_border():
    image = np.arange(4, dtype=np.uint8).reshape(1, 1, 2, 2, 1).repeat(3, axis=-1)  # [[0, 1], [2, 3]]
    shifted = np.asarray(random_shift(image.repeat(200, axis=0), jax.random.key(0), 1))  # 200 windows
    corners = {tuple(window.ravel()) for window in shifted[:, 0, :, :, 0]}
    # Offsets (0, 0) and (2, 2) of the edge-padded [[0,0,1,1],[0,0,1,1],[2,2,3,3],[2,2,3,3]].
    assert (0, 0, 0, 0) in corners and (3, 3, 3, 3) in corners and (0, 1, 2, 3) in corners


def test_shift_and_jitter_zero_are_the_identity():
    images = random_images(1, (4, 2, 8, 8, 3))
    assert random_shift(images, jax.random.key(0), 0) is images
    assert color_jitter(images, jax.random.key(0), 0.0) is images
    # The arithmetic itself is the identity at factors 1 too, bit for bit.
    unchanged = apply_color_factors(images, np.ones((4, 3), np.float32))
    np.testing.assert_array_equal(np.asarray(unchanged), images)


# Two-pixel images, the (brightness, contrast, saturation) factors, and the result worked out by hand.
HAND_CASES = {
    # Luma 0.299·10 + 0.587·20 + 0.114·30 = 18.15 and 58.15, the frame's mean 38.15; contrast 2 gives
    # 38.15 + 2·(x - 38.15) = 2x - 38.15: (-18.15 -> 0, 1.85, 21.85), (61.85, 81.85, 101.85).
    "contrast 2": ([[10, 20, 30], [50, 60, 70]], [1.0, 2.0, 1.0], [[0, 2, 22], [62, 82, 102]]),
    # Contrast 0.5: 38.15 + 0.5·(x - 38.15) = x/2 + 19.075.
    "contrast 0.5": ([[10, 20, 30], [50, 60, 70]], [1.0, 0.5, 1.0], [[24, 29, 34], [44, 49, 54]]),
    # Brightness 1.5 scales and saturates at 255.
    "brightness 1.5": ([[100, 200, 250], [10, 20, 30]], [1.5, 1.0, 1.0], [[150, 255, 255], [15, 30, 45]]),
    # Saturation 0: every pixel becomes its luma, 0.299·100 + 0.587·200 + 0.114·250 = 175.8 and 18.15.
    "saturation 0": ([[100, 200, 250], [10, 20, 30]], [1.0, 1.0, 0.0], [[176, 176, 176], [18, 18, 18]]),
}


@pytest.mark.parametrize("pixels, factors, expected", HAND_CASES.values(), ids=HAND_CASES.keys())
def test_color_factors_on_a_two_pixel_image_match_hand_arithmetic(pixels, factors, expected):
    image = np.array(pixels, np.uint8).reshape(1, 1, 1, 2, 3)
    result = apply_color_factors(image, np.array([factors], np.float32))
    np.testing.assert_array_equal(np.asarray(result).reshape(2, 3), expected)


def test_color_jitter_draws_per_window_in_range_and_shares_it_over_time():
    # A uniform gray image: contrast and saturation leave it as it is, brightness b gives round(100·b).
    images = np.full((64, 3, 4, 4, 3), 100, np.uint8)
    jittered = np.asarray(jax.jit(color_jitter, static_argnums=2)(images, jax.random.key(0), 0.2))
    assert jittered.dtype == np.uint8
    assert (jittered == jittered[:, :1]).all()  # the T steps of a window share the draw
    values = jittered[:, 0, 0, 0, 0]
    assert values.min() >= 80 and values.max() <= 120  # brightness in [0.8, 1.2]
    assert values.min() < 90 and values.max() > 110 and len(set(values)) > 10  # independent draws


@pytest.mark.parametrize("shift,jitter", [(2, 0.0), (0, 0.3), (2, 0.3)])
def test_augment_observation_draws_per_camera_and_leaves_the_rest(shift, jitter):
    frames = random_images(2, (4, 2, 8, 8, 3))
    batch = {"image": frames, "wrist_image": frames.copy(), "state": np.ones((4, 2, 8), np.float32)}
    augmented = jax.jit(augment_observation, static_argnums=(2, 3))(batch, jax.random.key(0), shift, jitter)
    assert set(augmented) == set(batch)
    np.testing.assert_array_equal(augmented["state"], batch["state"])
    assert not np.array_equal(augmented["image"], frames)
    assert not np.array_equal(augmented["image"], augmented["wrist_image"])  # independent draws per camera


def test_augment_observation_off_or_without_cameras():
    batch = {"state": np.ones((2, 2, 8), np.float32), "object_state": np.zeros((2, 2, 5), np.float32)}
    assert augment_observation(batch, jax.random.key(0), 0, 0.0) is batch
    augmented = augment_observation(batch, jax.random.key(0), 3, 0.2)  # a low-dimensional batch: no images
    assert augmented.keys() == batch.keys() and all(augmented[k] is batch[k] for k in batch)


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_the_train_step_augments_only_when_asked():
    policy, batch, optimizer, state = tiny_sgd_setup(batch_size=4)
    devices = jax.local_devices()[:1]

    def loss(**augment) -> float:
        options = StepOptions(10, lambda s: 0.1, entropy_every=1, **augment)
        step = make_train_step(policy, optimizer, Objective(loss="mse"), options, devices=devices)
        replicated = jax_utils.replicate(state, devices)  # the step donates its state
        key = jax_utils.replicate(jax.random.key(1), devices)
        _, metrics = step(replicated, split_for_devices(batch, 1), key)
        return float(metrics["loss"][0])

    plain = loss()
    assert loss(augment_shift=0, color_jitter=0.0) == plain
    assert loss(augment_shift=2) != plain and loss(color_jitter=0.3) != plain
