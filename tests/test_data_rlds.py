import dataclasses
import hashlib

import jax
import numpy as np
import pytest
import tensorflow_datasets as tfds

from mee_jax.data import rlds
from mee_jax.data.loader import load_training_data
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.models import make_policy


def _episodes():
    return [synthetic_episode(seed, num_steps=5 + seed, task_id=seed % 2) for seed in range(4)]


def _digests(directory):
    return {path.name: hashlib.sha256(path.read_bytes()).hexdigest() for path in sorted(directory.iterdir())}


def test_write_read_round_trip(tmp_path):
    episodes = _episodes()
    dataset_dir = rlds.write_dataset(episodes, root=tmp_path, name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    assert (dataset_dir / "dataset_info.json").exists()
    read = rlds.read_episodes(dataset_dir)
    assert len(read) == len(episodes)
    for original, copy in zip(episodes, read):  # episode order is kept
        for field in ("image", "wrist_image", "state", "action", "reward"):
            value = getattr(copy, field)
            assert value.dtype == getattr(original, field).dtype, field
            np.testing.assert_array_equal(value, getattr(original, field), err_msg=field)
        assert copy.instruction == original.instruction
        assert copy.task_id == original.task_id
        assert set(copy.metadata) == set(original.metadata)
        for key, value in original.metadata.items():
            np.testing.assert_array_equal(copy.metadata[key], value, err_msg=key)
        assert copy.metadata["initial_qpos"].dtype == np.float64  # exact replay state


def test_rlds_step_flags(tmp_path):
    dataset_dir = rlds.write_dataset(_episodes()[:1], root=tmp_path, name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    steps = list(tfds.builder_from_directory(str(dataset_dir)).as_data_source("train")[0]["steps"])
    assert [bool(step["is_first"]) for step in steps] == [True, False, False, False, False]
    assert [bool(step["is_last"]) for step in steps] == [False, False, False, False, True]
    assert [bool(step["is_terminal"]) for step in steps] == [False, False, False, False, True]
    assert all(step["discount"] == 1.0 for step in steps)


def test_identical_episodes_give_identical_files(tmp_path):
    first = rlds.write_dataset(_episodes(), root=tmp_path / "a", name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    second = rlds.write_dataset(_episodes(), root=tmp_path / "b", name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    assert _digests(first) == _digests(second)


def test_existing_dataset_is_not_overwritten(tmp_path):
    rlds.write_dataset(_episodes(), root=tmp_path, name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    with pytest.raises(FileExistsError, match="'toy' already exists"):
        rlds.write_dataset(_episodes(), root=tmp_path, name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)


def _with(episode, **changes):
    return dataclasses.replace(episode, **changes)


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (
            lambda e: _with(e, action=np.where(np.arange(7) == 3, np.nan, e.action).astype(np.float32)),
            r"key 'action' has a non-finite value nan at step 0, element 3",
        ),
        (
            lambda e: _with(e, action=e.action.astype(np.float64)),
            r"key 'action' has dtype float64, expected float32",
        ),
        (
            lambda e: _with(e, state=e.state[:, :6]),
            r"key 'observation/state' has shape \(6, 6\), expected \(6, 8\)",
        ),
        (
            lambda e: _with(e, image=e.image[:, :8]),
            r"key 'observation/image' has shape \(6, 8, 16, 3\), expected \(6, 16, 16, 3\)",
        ),
        (
            lambda e: _with(e, metadata={k: v for k, v in e.metadata.items() if k != "seed"}),
            r"key 'episode_metadata' lacks \['seed'\]",
        ),
        (
            lambda e: _with(
                e,
                image=e.image[:0],
                wrist_image=e.wrist_image[:0],
                state=e.state[:0],
                action=e.action[:0],
                reward=e.reward[:0],
            ),
            r"key 'steps' is empty",
        ),
    ],
)
def test_bad_data_is_named(tmp_path, corrupt, message):
    episodes = _episodes()
    episodes[1] = corrupt(episodes[1])
    with pytest.raises(
        rlds.DatasetError, match=r"^dataset 'toy', episode 1 \('task01_seed00001'\): " + message
    ):
        rlds.write_dataset(episodes, root=tmp_path, name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)


class ExternalRlds(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """An RLDS dataset as another project would write it: no task ids, maybe missing a camera."""

    VERSION = tfds.core.Version("1.0.0")
    code_path = None

    def __init__(self, *, with_wrist: bool, with_state: bool = True, **kwargs):
        self._with_wrist, self._with_state = with_wrist, with_state
        super().__init__(**kwargs)

    def _info(self):
        observation = {"image": tfds.features.Tensor(shape=(4, 4, 3), dtype=np.uint8)}
        if self._with_state:
            observation["state"] = tfds.features.Tensor(shape=(8,), dtype=np.float32)
        if self._with_wrist:
            observation["wrist_image"] = tfds.features.Tensor(shape=(4, 4, 3), dtype=np.uint8)
        steps = {
            "observation": observation,
            "action": tfds.features.Tensor(shape=(7,), dtype=np.float32),
            "reward": np.float32,
            "language_instruction": tfds.features.Text(),
        }
        return tfds.core.DatasetInfo(
            builder=self,
            features=tfds.features.FeaturesDict(
                {
                    "steps": tfds.features.Dataset(steps),
                    "episode_metadata": {"file_path": tfds.features.Text()},
                }
            ),
        )

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        for index, instruction in enumerate(["open the drawer", "close the drawer", "open the drawer"]):
            observation = {"image": np.full((4, 4, 3), index, np.uint8)}
            if self._with_state:
                observation["state"] = np.zeros(8, np.float32)
            if self._with_wrist:
                observation["wrist_image"] = np.zeros((4, 4, 3), np.uint8)
            step = {
                "observation": observation,
                "action": np.full(7, index / 10, np.float32),
                "reward": 0.0,
                "language_instruction": instruction,
            }
            yield f"{index}", {"steps": [step, step], "episode_metadata": {"file_path": f"demo_{index}.hdf5"}}


def test_external_dataset_reads_with_task_ids_from_instructions(tmp_path):
    builder = ExternalRlds(with_wrist=True, data_dir=str(tmp_path), file_format="array_record")
    builder.download_and_prepare()
    episodes = rlds.read_episodes(builder.data_dir)
    # key order on disk is tfds's (hashed); match episodes by their recorded file path
    task_of = {episode.metadata["file_path"]: episode.task_id for episode in episodes}
    # sorted distinct instructions: "close the drawer" -> 0, "open the drawer" -> 1
    assert task_of == {"demo_0.hdf5": 1, "demo_1.hdf5": 0, "demo_2.hdf5": 1}


def test_external_dataset_without_a_wrist_camera_reads_and_an_rgb_policy_names_the_missing_key(tmp_path):
    builder = ExternalRlds(with_wrist=False, data_dir=str(tmp_path), file_format="array_record")
    builder.download_and_prepare()
    episodes = rlds.read_episodes(builder.data_dir)
    assert all(e.wrist_image is None and e.image.shape == (2, 4, 4, 3) and e.object_state is None for e in episodes)
    data = load_training_data(builder.data_dir, batch_size=2, history=2, chunk=4)
    batch = next(iter(data.loader))
    assert "wrist_image" not in batch and "object_state" not in batch and batch["image"].shape == (2, 2, 4, 4, 3)
    policy = make_policy("bc_transformer", "tiny", vocab_size=data.tokenizer.vocab_size, image_size=4)
    with pytest.raises(ValueError, match=r"observation mode 'rgb' needs the keys \['wrist_image'\]"):
        policy.init(jax.random.key(0), batch)


def test_held_out_episodes_are_kept_out_of_the_training_stream(tmp_path):
    episodes = [synthetic_episode(seed, task_id=seed % 2, num_steps=5 + seed,
                                  split="validation" if seed >= 4 else "train") for seed in range(6)]
    dataset_dir = rlds.write_dataset(episodes, root=tmp_path, name="toy", image_size=16,
                                     object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    data = load_training_data(dataset_dir, batch_size=4, history=2, chunk=3)
    train_steps = sum(5 + seed for seed in range(4))
    assert data.loader.store.num_steps == train_steps
    assert data.validation.num_steps == (5 + 4) + (5 + 5)
    assert sorted(data.validation.episode_length.tolist()) == [9, 10]


def test_external_dataset_missing_a_required_key_is_named(tmp_path):
    builder = ExternalRlds(with_wrist=True, with_state=False, data_dir=str(tmp_path), file_format="array_record")
    builder.download_and_prepare()
    with pytest.raises(
        rlds.DatasetError,
        match=r"dataset 'external_rlds/1.0.0', episode 0: missing key 'observation/state'",
    ):
        rlds.read_episodes(builder.data_dir)
