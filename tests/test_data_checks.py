"""Bad or mismatched datasets are refused with a message naming the dataset, the field and both values: a run
that disagrees with its dataset, an edited ``features.json``, a damaged shard, bad ``normalization.json``."""

import json
import math
import re

import numpy as np
import pytest

from mee_jax.data import rlds
from mee_jax.data.checks import check_dataset_matches, describe_dataset
from mee_jax.data.loader import load_training_data, save_dataset_statistics
from mee_jax.data.stats import STATS_FILENAME
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode

STEPS = 4


def _write(root, image_size=16, suite="spatial"):
    episodes = [synthetic_episode(seed, num_steps=STEPS, image_size=image_size, task_id=seed % 2, suite=suite)
                for seed in range(3)]
    name = f"{suite}_{image_size}px" if image_size else f"{suite}_lowdim"
    dataset_dir = rlds.write_dataset(episodes, root=root, name=name, image_size=image_size,
                                     object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(dataset_dir, episodes)
    return dataset_dir


# ----------------------------------------------------------------------------------- dataset vs the run's config
def test_a_matching_run_passes(tmp_path):
    dataset_dir = _write(tmp_path)
    check_dataset_matches(dataset_dir, suite="spatial", image_size=16, needs_cameras=True)
    check_dataset_matches(dataset_dir, suite="spatial", image_size=64, needs_cameras=False)  # no image read


def test_another_image_size_is_refused_naming_both(tmp_path):
    dataset_dir = _write(tmp_path)
    expected = f"dataset {dataset_dir} has image_size 16, but the run asks for --image-size 64"
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        check_dataset_matches(dataset_dir, suite="spatial", image_size=64, needs_cameras=True)


def test_another_suite_is_refused_naming_both(tmp_path):
    dataset_dir = _write(tmp_path)
    expected = f"dataset {dataset_dir} has suite 'spatial', but the run asks for --suite object"
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        check_dataset_matches(dataset_dir, suite="object", image_size=16, needs_cameras=False)


def test_a_low_dim_dataset_cannot_feed_a_camera_run(tmp_path):
    dataset_dir = _write(tmp_path, image_size=0)
    check_dataset_matches(dataset_dir, suite="spatial", image_size=32, needs_cameras=False)
    with pytest.raises(ValueError, match=re.escape(f"dataset {dataset_dir} has no cameras (a low-dim dataset)")):
        check_dataset_matches(dataset_dir, suite="spatial", image_size=32, needs_cameras=True)


def test_an_external_dataset_is_compared_on_what_it_records(tmp_path):
    from test_data_rlds import ExternalRlds  # no suite recorded, 4x4 images, maybe no wrist camera

    with_wrist = ExternalRlds(with_wrist=True, data_dir=str(tmp_path / "a"), file_format="array_record")
    with_wrist.download_and_prepare()
    check_dataset_matches(with_wrist.data_dir, suite="object", image_size=4, needs_cameras=True)
    with pytest.raises(ValueError, match="has image_size 4, but the run asks for --image-size 8$"):
        check_dataset_matches(with_wrist.data_dir, suite="object", image_size=8, needs_cameras=True)
    without = ExternalRlds(with_wrist=False, data_dir=str(tmp_path / "b"), file_format="array_record")
    without.download_and_prepare()
    with pytest.raises(ValueError, match=re.escape("has no 'steps/observation/wrist_image' camera, but the run's "
                                                   "observation needs cameras")):
        check_dataset_matches(without.data_dir, suite="object", image_size=4, needs_cameras=True)


def test_the_description_a_run_records(tmp_path):
    cameras = describe_dataset(_write(tmp_path / "rgb"))
    low_dim = describe_dataset(_write(tmp_path / "low", image_size=0))
    assert cameras["suite"] == low_dim["suite"] == "spatial"
    assert (cameras["cameras"], cameras["image_size"]) == (["image", "wrist_image"], 16)
    assert (low_dim["cameras"], low_dim["image_size"]) == ([], 0)
    assert cameras["step_shapes"]["observation/image"] == cameras["step_shapes"]["observation/wrist_image"] == [16, 16, 3]
    assert cameras["step_shapes"]["action"] == [7] and cameras["step_shapes"]["observation/state"] == [8]
    assert cameras["step_shapes"]["observation/object_state"] == [SYNTHETIC_OBJECT_STATE_DIM]
    assert "observation/image" not in low_dim["step_shapes"]
    json.dumps(cameras)  # recordable as is


# ------------------------------------------------------------------------------------ edited features.json
def _edit_step_shape(dataset_dir, keys, shape):
    path = dataset_dir / "features.json"
    features = json.loads(path.read_text())
    steps = features["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]
    for key in keys:
        node = steps
        *parents, leaf = key.split("/")
        for parent in parents:
            node = node[parent]["featuresDict"]["features"]
        node[leaf]["tensor"]["shape"]["dimensions"] = [str(d) for d in shape]
    path.write_text(json.dumps(features))


@pytest.mark.parametrize(
    "keys, shape, message",
    [
        # same number of bytes as 16x16 (8*32 = 16*16): only the episode's image_size tells them apart
        (("observation/image", "observation/wrist_image"), (8, 32, 3),
         (r"episode 0: features.json declares 'steps/observation/image' with shape \(8, 32, 3\), but the episode's "
          r"episode_metadata/image_size is 16: \(16, 16, 3\)")),
        (("observation/image", "observation/wrist_image"), (8, 8, 3),
         (r"episode 0: features.json declares 'steps/observation/image' with shape \(8, 8, 3\) \(192 values per "
          r"step\), but the episode stores 768 values per step")),
        (("observation/image",), (8, 32, 3),
         (r"features.json declares 'steps/observation/image' with shape \(8, 32, 3\) but "
          r"'steps/observation/wrist_image' with \(16, 16, 3\)")),
        (("action",), (6,),
         (r"features.json declares 'steps/action' with shape \(6,\), but the batch contract \(mee_jax/batch.py\) "
          r"has \(7,\)")),
        (("observation/object_state",), (6,),  # 4 steps x 12 values = 8 "steps" of 6: decodes without the check
         (r"episode 0: features.json declares 'steps/observation/object_state' with shape \(6,\) \(6 values per "
          r"step\), but the episode stores 48 values for its 4 steps \(12 per step\)")),
    ],
)
def test_declared_shapes_that_do_not_fit_the_bytes_are_named(tmp_path, keys, shape, message):
    dataset_dir = _write(tmp_path)
    _edit_step_shape(dataset_dir, keys, shape)
    pattern = r"^dataset 'spatial_16px/1.1.0'(, episode 0)?: " + message.removeprefix("episode 0: ")
    with pytest.raises(rlds.DatasetError, match=pattern):
        rlds.read_episodes(dataset_dir)
    with pytest.raises(rlds.DatasetError, match=pattern):
        load_training_data(dataset_dir, batch_size=2, history=1, chunk=2)


# ---------------------------------------------------------------------------------------------- damaged shard
@pytest.mark.parametrize("keep", [0.0, 0.5, 0.99])
def test_a_truncated_shard_is_one_line_naming_the_file(tmp_path, keep):
    dataset_dir = _write(tmp_path)
    (shard,) = dataset_dir.glob("*.array_record-*")
    data = shard.read_bytes()
    shard.write_bytes(data[: math.floor(len(data) * keep)])
    with pytest.raises(OSError) as raised:
        load_training_data(dataset_dir, batch_size=2, history=1, chunk=2)
    message = str(raised.value)
    assert isinstance(raised.value, ValueError)  # a DatasetError too
    assert message.startswith(f"{shard}: unreadable array_record file, truncated or corrupt") and "\n" not in message
    assert raised.value.__cause__ is None and raised.value.__suppress_context__


def test_a_missing_shard_is_named(tmp_path):
    dataset_dir = _write(tmp_path)
    (shard,) = dataset_dir.glob("*.array_record-*")
    shard.unlink()
    with pytest.raises(OSError, match=f"^{re.escape(str(shard))}: missing array_record file"):
        rlds.read_episodes(dataset_dir)


# ------------------------------------------------------------------------------------------ normalization.json
def _edit_stats(dataset_dir, key, change):
    path = dataset_dir / STATS_FILENAME
    stats = json.loads(path.read_text())
    stats[key] = change(stats[key])
    path.write_text(json.dumps(stats))  # NaN and Infinity are written as JSON's NaN / Infinity tokens
    return path


def _set(index, value):
    return lambda vector: [value if i == index else v for i, v in enumerate(vector)]


@pytest.mark.parametrize(
    "key, change, message",
    [
        ("state_std", _set(2, float("nan")), r"key 'state_std' has a non-finite value nan at index 2"),
        ("action_center", _set(0, float("inf")), r"key 'action_center' has a non-finite value inf at index 0"),
        ("object_state_mean", _set(5, float("-inf")),
         r"key 'object_state_mean' has a non-finite value -inf at index 5"),
        ("state_std", _set(1, 0.0), r"key 'state_std' has 0.0 at index 1; it divides, so it must be > 0"),
        ("action_half_range", _set(3, -0.5), r"key 'action_half_range' has -0.5 at index 3"),
        ("state_mean", lambda vector: vector[:7], (r"keys of one quantity have different lengths: "
                                                   r"\{'state_mean': 7, 'state_std': 8\}")),
        ("action_passthrough", lambda vector: [0.5] * len(vector), r"key 'action_passthrough' must hold booleans"),
    ],
)
def test_bad_normalization_values_name_the_file_and_key(tmp_path, key, change, message):
    dataset_dir = _write(tmp_path)
    path = _edit_stats(dataset_dir, key, change)
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: {message}"):
        load_training_data(dataset_dir, batch_size=2, history=1, chunk=2)


@pytest.mark.parametrize(
    "keys, length, feature, size",
    [
        (("state_mean", "state_std"), 7, "observation/state", 8),
        (("object_state_mean", "object_state_std"), 11, "observation/object_state", SYNTHETIC_OBJECT_STATE_DIM),
        (("action_center", "action_half_range", "action_q01", "action_q99", "action_passthrough"), 6, "action", 7),
    ],
)
def test_normalization_vectors_of_the_wrong_length_name_the_file_and_key(tmp_path, keys, length, feature, size):
    dataset_dir = _write(tmp_path)
    for key in keys:
        path = _edit_stats(dataset_dir, key, lambda vector: vector[:length])
    expected = (f"{path}: key {keys[0]!r} has {length} values, but dataset {str(dataset_dir)!r}'s {feature!r} "
                f"has {size}")
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        load_training_data(dataset_dir, batch_size=2, history=1, chunk=2)


def test_valid_saved_statistics_are_used_as_saved(tmp_path):
    dataset_dir = _write(tmp_path)
    path = _edit_stats(dataset_dir, "state_mean", lambda vector: [1.5] * len(vector))
    data = load_training_data(dataset_dir, batch_size=2, history=1, chunk=2)
    np.testing.assert_array_equal(data.stats.state_mean, np.full(8, 1.5, np.float32))
    assert path.exists()
