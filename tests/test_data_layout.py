"""Dataset layouts: LIBERO- and Bridge-release key names read into the batch contract, images resized to the
run's size, and the errors that name the layout, the key and the value. The datasets are array_record here (no
TensorFlow); tests/test_data_tfrecord.py reads the same layouts from tfrecord files written by TensorFlow."""

import dataclasses
import json
import pathlib
import types

import numpy as np
import pytest
from rlds_layouts import write_release

from mee_jax.data.checks import check_dataset_matches
from mee_jax.data.layout import LAYOUTS, OURS, DatasetLayout, LayoutError, pad_state, resolve_layout
from mee_jax.data.loader import load_training_data
from mee_jax.data.rlds import DatasetError, read_episodes
from mee_jax.training.config import PRESETS, TrainConfig
from mee_jax.training.loop import _check_training_resolution

SIZE = 256  # the releases' image size


@pytest.fixture(scope="module")
def libero_dir(tmp_path_factory):
    return write_release(tmp_path_factory.mktemp("libero"), "libero", SIZE)


@pytest.fixture(scope="module")
def bridge_dir(tmp_path_factory):
    return write_release(tmp_path_factory.mktemp("bridge"), "bridge", SIZE)


def test_a_libero_release_reads_resized_with_its_state(libero_dir):
    directory, expected = libero_dir
    episodes = read_episodes(directory, layout=LAYOUTS["libero"], image_size=16)
    assert len(episodes) == len(expected) == 4
    for episode, want in zip(episodes, expected):
        # 256 px of 16x16 one-coloured blocks, shrunk to 16 px: each block is one pixel of its colour.
        np.testing.assert_array_equal(episode.image, want["first"])
        np.testing.assert_array_equal(episode.wrist_image, want["second"])
        np.testing.assert_array_equal(episode.state, want["state"])
        np.testing.assert_array_equal(episode.action, want["action"])
        assert episode.object_state is None and episode.instruction == want["instruction"]
    # No task ids in the release: numbered by sorted instruction ("open the top drawer" < "put the bowl ...").
    assert [episode.task_id for episode in episodes] == [1, 0, 1, 0]


def test_a_bridge_release_reads_its_first_view_and_pads_its_7d_state(bridge_dir):
    directory, expected = bridge_dir
    episodes = read_episodes(directory, layout=LAYOUTS["bridge"], image_size=32)
    for episode, want in zip(episodes, expected):
        assert episode.wrist_image is None  # no wrist camera, and image_1 is not read as one
        assert episode.image.shape == (6, 32, 32, 3)
        # 16 px blocks shrunk to 32 px: 2x2 pixels of each block's colour.
        np.testing.assert_array_equal(episode.image[:, ::2, ::2], want["first"])
        assert episode.state.shape == (6, 8)
        np.testing.assert_array_equal(episode.state[:, :7], want["state"])
        assert np.all(episode.state[:, 7] == 0)


def test_a_bridge_release_gives_batches_without_a_wrist_camera(bridge_dir):
    directory, expected = bridge_dir
    data = load_training_data(directory, batch_size=4, history=2, chunk=3, layout=LAYOUTS["bridge"], image_size=16)
    batch = next(iter(data.loader))
    assert "wrist_image" not in batch and batch["image"].shape == (4, 2, 16, 16, 3)
    assert batch["state"].shape == (4, 2, 8) and batch["actions"].shape == (4, 2, 3, 7)
    # Statistics of the release's own states: the padded dimension has mean 0 and so normalises to 0.
    assert data.stats.state_mean[7] == 0 and np.all(batch["state"][..., 7] == 0)
    np.testing.assert_allclose(data.stats.state_mean[:7], np.concatenate([e["state"] for e in expected]).mean(0),
                               rtol=1e-5, atol=1e-6)


def test_our_layout_reads_a_libero_release_unresized(libero_dir):
    directory, _ = libero_dir
    episodes = read_episodes(directory, layout=OURS, image_size=16)  # ours never resizes
    assert episodes[0].image.shape == (6, SIZE, SIZE, 3)


def test_a_camera_policy_refuses_a_dataset_without_a_wrist_camera(bridge_dir, libero_dir):
    directory, _ = bridge_dir
    with pytest.raises(ValueError, match=r"has no wrist_image camera \(dataset layout 'bridge'\), but the run's "
                                         r"observation needs the cameras of suite 'spatial', image, wrist_image"):
        check_dataset_matches(directory, suite="spatial", image_size=16, needs_cameras=True,
                              layout=LAYOUTS["bridge"])
    check_dataset_matches(directory, suite="spatial", image_size=16, needs_cameras=False, layout=LAYOUTS["bridge"])
    # The Bridge suite has one camera, the one a Bridge release holds.
    check_dataset_matches(directory, suite="bridge", image_size=16, needs_cameras=True, layout=LAYOUTS["bridge"])
    # A LIBERO release at 256 px fits a 16-px run: its images are resized, not compared.
    check_dataset_matches(libero_dir[0], suite="spatial", image_size=16, needs_cameras=True,
                          layout=LAYOUTS["libero"])
    with pytest.raises(ValueError, match="has image_size 256, but the run asks for --image-size 16"):
        check_dataset_matches(libero_dir[0], suite="spatial", image_size=16, needs_cameras=True, layout=OURS)


def test_the_wrong_layout_names_the_missing_key_and_the_state_size(libero_dir, bridge_dir):
    with pytest.raises(DatasetError, match=r"dataset 'libero_like/1.0.0': features.json declares "
                                           r"'steps/observation/state' with shape \(8,\), but dataset layout "
                                           r"'bridge' expects \(7,\)"):
        read_episodes(libero_dir[0], layout=LAYOUTS["bridge"])
    with pytest.raises(DatasetError, match=r"dataset layout 'libero' reads its wrist_image from "
                                           r"'steps/observation/wrist_image', which features.json does not declare"):
        read_episodes(bridge_dir[0], layout=dataclasses.replace(LAYOUTS["libero"], image="observation/image_0",
                                                                state_dim=7))


def test_a_layout_file_is_read_and_checked(tmp_path):
    path = tmp_path / "bridge.json"
    path.write_text(json.dumps({"image": "observation/image_0", "wrist_image": None, "state_dim": 7,
                                "object_state": None}))
    layout = resolve_layout(str(path))
    assert dataclasses.replace(layout, name="bridge") == LAYOUTS["bridge"] and layout.name == str(path)
    path.write_text(json.dumps({"image": "observation/image_0", "wrist": None}))
    with pytest.raises(LayoutError, match=rf"dataset layout {path}: unknown keys \['wrist'\]"):
        resolve_layout(str(path))
    with pytest.raises(LayoutError, match=rf"dataset layout {tmp_path / 'none.json'}: no such file"):
        resolve_layout(str(tmp_path / "none.json"))
    with pytest.raises(LayoutError, match=r"dataset layout 'libro': expected one of mee_jax, libero, bridge"):
        resolve_layout("libro")
    with pytest.raises(LayoutError, match=r"key 'state_dim' must be an integer in 1..8 .* got 9"):
        DatasetLayout("nine", state_dim=9)
    with pytest.raises(LayoutError, match=r"key 'image' must be a step key .* got '/observation/image'"):
        DatasetLayout("slash", image="/observation/image")


def test_pad_state_pads_short_states_and_refuses_long_ones():
    np.testing.assert_array_equal(pad_state(np.ones((2, 7)), where="w", key="k"),
                                  np.concatenate([np.ones((2, 7)), np.zeros((2, 1))], axis=1))
    with pytest.raises(LayoutError, match=r"w: key 'k' has 9 values per step, more than the 8"):
        pad_state(np.ones((2, 9)), where="w", key="k")


def test_the_config_names_a_bad_layout_before_anything_runs():
    with pytest.raises(ValueError, match=r"dataset_layout must be one of mee_jax, libero, bridge or a .json file; "
                                         r"got 'libro'"):
        dataclasses.replace(PRESETS["demo"], dataset_layout="libro", dataset_dir="/data")
    with pytest.raises(ValueError, match=r"dataset_layout 'libero' is for an external dataset: pass its "
                                         r"--dataset-dir"):
        dataclasses.replace(PRESETS["demo"], dataset_layout="libero")
    config = dataclasses.replace(PRESETS["demo"], dataset_layout="libero", dataset_dir="/data")
    assert TrainConfig.from_dict(config.to_dict()) == config


def test_training_images_of_another_size_than_the_run_are_an_error():
    config = dataclasses.replace(PRESETS["demo-rgb"], image_size=16)
    store = types.SimpleNamespace(frame_shape={"image": (16, 16, 3), "wrist_image": None}.get)
    _check_training_resolution(store, config, pathlib.Path("d"))  # the run's size: fine
    store = types.SimpleNamespace(frame_shape={"image": (32, 32, 3), "wrist_image": None}.get)
    with pytest.raises(ValueError, match=r"dataset d: key 'observation/image' holds 32x32 images, but the run "
                                         r"trains and evaluates at --image-size 16"):
        _check_training_resolution(store, config, pathlib.Path("d"))


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_a_policy_trains_two_steps_on_a_libero_release(libero_dir, tmp_path):
    from mee_jax.training.loop import train
    from mee_jax.training.metrics import read_metrics

    config = dataclasses.replace(PRESETS["demo-rgb"], dataset_dir=str(libero_dir[0]), dataset_layout="libero",
                                 image_size=16, model_preset="tiny", batch_size=4, steps=2, log_every=1,
                                 checkpoint_every=2, validate_every=0, eval_trials=0)
    run_dir = train(config, tmp_path / "run")
    losses = [row["loss"] for row in read_metrics(run_dir / "metrics.jsonl") if "loss" in row]
    assert len(losses) == 2 and np.all(np.isfinite(losses))
    assert TrainConfig.load(run_dir / "config.json").dataset_layout == "libero"
