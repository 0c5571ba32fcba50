"""Test helpers: episodes in the layouts of two external RLDS releases, and their TFDS feature specs.

* LIBERO (OpenVLA's modified_libero_rlds): ``steps/observation/{image, wrist_image}`` 256 px,
  ``state`` (8,), ``joint_state`` (7,); no object state.
* Bridge (Open X-Embodiment's bridge): ``steps/observation/{image_0, image_1}``, ``state`` (7,); no wrist camera.

The images are 16x16-pixel blocks of one colour each, so a resize to a divisor of the size has a known answer
(each block becomes one pixel of its colour), whatever library resizes.
"""

from __future__ import annotations

import numpy as np
import tensorflow_datasets as tfds

from mee_jax.data.rlds import rlds_step_features

F = tfds.features
INSTRUCTIONS = ("put the bowl on the plate", "open the top drawer")


def block_images(rng: np.random.Generator, steps: int, size: int, blocks: int) -> tuple[np.ndarray, np.ndarray]:
    """(steps, size, size, 3) uint8 images of ``blocks`` x ``blocks`` one-coloured squares, and the colours
    (steps, blocks, blocks, 3): what the images are at ``blocks`` px."""
    colours = rng.integers(0, 256, (steps, blocks, blocks, 3), dtype=np.uint8)
    side = size // blocks
    return colours.repeat(side, axis=1).repeat(side, axis=2), colours


def step_features(layout: str, size: int, image_feature: str = "tensor") -> F.FeaturesDict:
    """The release's episode features; ``image_feature`` "tensor" (zlib ``Tensor``, no TensorFlow needed) or
    "jpeg"/"png" (``Image``, as the releases store them; encoding and decoding need TensorFlow)."""
    def camera():
        if image_feature == "tensor":
            return F.Tensor(shape=(size, size, 3), dtype=np.uint8, encoding=F.Encoding.ZLIB)
        return F.Image(shape=(size, size, 3), encoding_format=image_feature)

    if layout == "libero":
        observation = {"image": camera(), "wrist_image": camera(),
                       "state": F.Tensor(shape=(8,), dtype=np.float32),
                       "joint_state": F.Tensor(shape=(7,), dtype=np.float32)}
    else:
        observation = {"image_0": camera(), "image_1": camera(), "state": F.Tensor(shape=(7,), dtype=np.float32)}
    # The RLDS step keys are the standard's (ours write the same); the observation keys are the release's.
    return F.FeaturesDict({"steps": F.Dataset(rlds_step_features(observation, action_dim=7)),
                           "episode_metadata": {"file_path": F.Text()}})


def release_episodes(layout: str, size: int, *, num_episodes: int = 4, steps: int = 6, seed: int = 0):
    """(examples as the release stores them, expectations per episode: the first camera's colours at
    ``size // 16`` px, the second camera's, the state, the actions, the instruction)."""
    rng = np.random.default_rng(seed)
    blocks = size // 16
    examples, expected = [], []
    for episode in range(num_episodes):
        first, first_small = block_images(rng, steps, size, blocks)
        second, second_small = block_images(rng, steps, size, blocks)
        state = rng.normal(size=(steps, 8 if layout == "libero" else 7)).astype(np.float32)
        action = rng.uniform(-1, 1, (steps, 7)).astype(np.float32)
        instruction = INSTRUCTIONS[episode % 2]
        cameras = ({"image": first, "wrist_image": second} if layout == "libero"
                   else {"image_0": first, "image_1": second})
        extra = {"joint_state": rng.normal(size=(steps, 7)).astype(np.float32)} if layout == "libero" else {}
        examples.append({
            "steps": [{
                "observation": {**{key: value[t] for key, value in cameras.items()}, "state": state[t],
                                **{key: value[t] for key, value in extra.items()}},
                "action": action[t],
                "reward": np.float32(t == steps - 1),
                "discount": np.float32(1),
                "is_first": t == 0,
                "is_last": t == steps - 1,
                "is_terminal": t == steps - 1,
                "language_instruction": instruction,
            } for t in range(steps)],
            "episode_metadata": {"file_path": f"/data/{layout}/episode_{episode}.hdf5"},
        })
        expected.append({"first": first_small, "second": second_small, "state": state, "action": action,
                         "instruction": instruction})
    return examples, expected


class ReleaseWriter(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """Stores given examples with given features, as a dataset-builder script of a release would."""

    code_path = None  # no checksums or metadata files beside this module

    def __init__(self, *, name: str, features: F.FeaturesDict, examples: list, data_dir, file_format: str):
        self.name = name
        self.VERSION = tfds.core.Version("1.0.0")
        self._features = features
        self._examples_to_write = examples
        super().__init__(data_dir=str(data_dir), file_format=file_format)

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(builder=self, features=self._features, disable_shuffling=True)

    def _split_generators(self, dl_manager):
        del dl_manager
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        for index, example in enumerate(self._examples_to_write):
            yield f"episode_{index}", example


def write_release(root, layout: str, size: int, *, file_format: str = "array_record", image_feature="tensor",
                  **episode_options):
    """Writes a release-layout dataset under ``root``; returns (its directory, the expectations)."""
    examples, expected = release_episodes(layout, size, **episode_options)
    writer = ReleaseWriter(name=f"{layout}_like", features=step_features(layout, size, image_feature),
                           examples=examples, data_dir=root, file_format=file_format)
    writer.download_and_prepare()
    return root / f"{layout}_like" / "1.0.0", expected
