"""External RLDS releases stored as tfrecord, as the real LIBERO and Bridge downloads are: files written by
TensorFlow's own ``tf.io.TFRecordWriter`` (examples serialised by the TFDS feature spec, JPEG images as the
releases store them; ``dataset_info.json`` by ``tfds.folder_dataset.write_metadata``), read through
``as_dataset`` with a dataset layout, and a policy trained on them.

TensorFlow is not in the README's install (it doubles it): ``pip install -e ".[rlds]"`` runs these tests.
"""

import dataclasses

import numpy as np
import pytest
import tensorflow_datasets as tfds
from rlds_layouts import release_episodes, step_features

from mee_jax.data.layout import LAYOUTS
from mee_jax.data.rlds import read_episodes

tf = pytest.importorskip("tensorflow", reason="tfrecord datasets need TensorFlow: pip install -e '.[rlds]'")

SIZE = 256


def write_tfrecord_release(root, layout: str, **options):
    """A release-layout dataset in ``root/<layout>_like/1.0.0``: one tfrecord shard written by TensorFlow."""
    examples, expected = release_episodes(layout, SIZE, **options)
    features = step_features(layout, SIZE, image_feature="jpeg")
    directory = root / f"{layout}_like" / "1.0.0"
    directory.mkdir(parents=True)
    with tf.io.TFRecordWriter(str(directory / f"{layout}_like-train.tfrecord-00000-of-00001")) as writer:
        for example in examples:
            writer.write(features.serialize_example(example))
    tfds.folder_dataset.write_metadata(data_dir=str(directory), features=features, check_data=True)
    return directory, expected


@pytest.fixture(scope="module")
def libero_dir(tmp_path_factory):
    return write_tfrecord_release(tmp_path_factory.mktemp("libero"), "libero")


def test_the_files_are_tfrecord(libero_dir):
    directory, _ = libero_dir
    builder = tfds.builder_from_directory(str(directory))
    assert builder.info.file_format.value == "tfrecord" and builder.info.splits["train"].num_examples == 4
    assert isinstance(builder.info.features["steps"]["observation"]["image"], tfds.features.Image)


def test_a_libero_release_reads_resized(libero_dir):
    directory, expected = libero_dir
    episodes = read_episodes(directory, layout=LAYOUTS["libero"], image_size=16)
    assert len(episodes) == 4
    for episode, want in zip(episodes, expected):
        assert episode.image.shape == episode.wrist_image.shape == (6, 16, 16, 3)
        # JPEG changes one-coloured 16x16 blocks by a few levels; shrinking averages that away.
        for got, colours in ((episode.image, want["first"]), (episode.wrist_image, want["second"])):
            error = np.abs(got.astype(np.int16) - colours)
            assert error.mean() < 4 and error.max() < 40, (error.mean(), error.max())
        np.testing.assert_array_equal(episode.state, want["state"])
        np.testing.assert_array_equal(episode.action, want["action"])
        assert episode.instruction == want["instruction"]


def test_a_bridge_release_reads_its_first_view_and_pads_its_state(tmp_path):
    directory, expected = write_tfrecord_release(tmp_path, "bridge", num_episodes=2, steps=3)
    episodes = read_episodes(directory, layout=LAYOUTS["bridge"], image_size=16)
    for episode, want in zip(episodes, expected):
        assert episode.wrist_image is None and episode.image.shape == (3, 16, 16, 3)
        assert np.abs(episode.image.astype(np.int16) - want["first"]).mean() < 4
        np.testing.assert_array_equal(episode.state[:, :7], want["state"])
        assert np.all(episode.state[:, 7] == 0)


@pytest.mark.slow
def test_a_policy_trains_on_a_libero_release_and_refuses_other_resolutions(libero_dir, tmp_path):
    from mee_jax import load_policy
    from mee_jax.training.config import PRESETS
    from mee_jax.training.loop import train
    from mee_jax.training.metrics import read_metrics

    directory, _ = libero_dir
    config = dataclasses.replace(PRESETS["demo-rgb"], dataset_dir=str(directory), dataset_layout="libero",
                                 image_size=16, model_preset="tiny", batch_size=4, steps=2, log_every=1,
                                 checkpoint_every=2, validate_every=0, eval_trials=0)
    run_dir = train(config, tmp_path / "run")
    rows = read_metrics(run_dir / "metrics.jsonl")
    assert [row["step"] for row in rows if "loss" in row] == [0, 1]  # two steps trained, counted from 0
    assert all(np.isfinite(row["loss"]) for row in rows if "loss" in row)
    policy = load_policy(run_dir)
    policy.reset(["put the bowl on the plate"])
    observation = {"image": np.zeros((1, 16, 16, 3), np.uint8), "wrist_image": np.zeros((1, 16, 16, 3), np.uint8),
                   "state": np.zeros((1, 8), np.float32)}
    assert policy(observation).shape == (1, 7)
    # The release's own resolution is not what the policy was trained at: an error, not a broadcast failure.
    policy.reset(["put the bowl on the plate"])
    full = {**observation, "image": np.zeros((1, SIZE, SIZE, 3), np.uint8)}
    with pytest.raises(ValueError, match=r"observation 'image' is 256x256 px, but the policy was trained at "
                                         r"16x16 \(the run's image_size\)"):
        policy(full)
