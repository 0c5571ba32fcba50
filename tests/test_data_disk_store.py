"""The on-disk store (``mee_jax.data.disk_store``) yields the in-memory store's batches, with a bounded cache of
corrupted episodes, over a step copy (``mee_jax.data.step_index``) that is opened from its index, rebuilt when
the dataset changes and never left half-written."""

import itertools
import json
import os
import shutil

import numpy as np
import pytest
from rlds_layouts import write_release

from mee_jax.data import loader, rlds, step_index
from mee_jax.data.layout import LAYOUTS
from mee_jax.data.regimes import DataRegime
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    """Eight episodes of 3-9 steps over three tasks, the last two held out; statistics saved beside them."""
    episodes = [synthetic_episode(seed, num_steps=3 + seed % 7, image_size=8, task_id=seed % 3,
                                  split="validation" if seed >= 8 else "train") for seed in range(10)]
    dataset_dir = rlds.write_dataset(episodes, root=tmp_path_factory.mktemp("disk"), name="toy", image_size=8,
                                     object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    loader.save_dataset_statistics(dataset_dir, [e for e in episodes if e.split == "train"])
    return dataset_dir


def _both(dataset_dir, **kwargs):
    memory = loader.load_training_data(dataset_dir, **kwargs)
    disk = loader.load_training_data(dataset_dir, data_source="array_record", max_cached_episodes=2, **kwargs)
    return memory, disk


def _assert_same_batches(first, second, count):
    for a, b in itertools.islice(zip(first, second), count):
        assert set(a) == set(b)
        for key in a:
            assert a[key].dtype == b[key].dtype, key
            assert np.array_equal(a[key], b[key]), key


@pytest.mark.parametrize("regime", [
    None,
    DataRegime(few_shot_fraction=0.5, seed=1),
    DataRegime(image_noise="salt_and_pepper", action_noise="cauchy"),
    DataRegime(action_noise="cauchy", seed=3),
    DataRegime(action_noise="impulse", action_noise_draw="per_batch"),
], ids=["standard", "few_shot", "noise_once", "action_noise_once", "noise_per_batch"])
def test_the_disk_store_yields_the_in_memory_batches_within_its_cache(toy_dataset, regime):
    memory, disk = _both(toy_dataset, batch_size=5, history=3, chunk=4, seed=2, regime=regime,
                         drop_remainder=False)
    assert disk.regime_record == memory.regime_record
    assert disk.loader.store.num_steps == memory.loader.store.num_steps
    per_epoch = memory.loader.batches_per_epoch
    _assert_same_batches(iter(memory.loader), iter(disk.loader), 2 * per_epoch + 1)  # over epoch boundaries
    _assert_same_batches(memory.loader.from_batch(per_epoch + 1), disk.loader.from_batch(per_epoch + 1), 2)
    store = disk.loader.store
    if regime is not None and regime.image_noise:
        assert 0 < store.cached_episodes <= store.max_cached_episodes == 2
        assert store.corrupted_episodes > store.num_episodes  # evicted and corrupted again: the bound held
    else:
        assert store.cached_episodes == store.corrupted_episodes == 0  # frames gathered from the step copy
    _assert_same_batches(loader.validation_batches(memory.validation, 3, 4, 4, 10),
                         loader.validation_batches(disk.validation, 3, 4, 4, 10), 10)
    assert disk.loader.store.frame_shape("image") == memory.loader.store.frame_shape("image") == (8, 8, 3)


def test_a_bad_data_source_is_named(toy_dataset):
    with pytest.raises(ValueError, match=r"data_source must be one of memory, array_record; got 'disk'"):
        loader.load_training_data(toy_dataset, batch_size=2, history=1, chunk=1, data_source="disk")


def test_an_external_release_reads_the_same_from_disk(tmp_path):
    # Bridge's layout: keys mapped, state padded, images resized, no task ids and no saved statistics.
    directory, _ = write_release(tmp_path, "bridge", 32)
    kwargs = {"batch_size": 4, "history": 2, "chunk": 3, "seed": 5, "layout": LAYOUTS["bridge"], "image_size": 16}
    memory, disk = _both(directory, **kwargs)
    assert np.array_equal(disk.stats.state_mean, memory.stats.state_mean)
    assert disk.tokenizer.to_dict() == memory.tokenizer.to_dict()
    _assert_same_batches(iter(memory.loader), iter(disk.loader), 2 * memory.loader.batches_per_epoch)
    assert disk.loader.store.frame_shape("wrist_image") is None


def test_a_dataset_not_stored_as_array_record_is_refused_in_one_line(toy_dataset, tmp_path):
    copy = tmp_path / "toy" / toy_dataset.name
    shutil.copytree(toy_dataset, copy)
    info = json.loads((copy / "dataset_info.json").read_text())
    (copy / "dataset_info.json").write_text(json.dumps({**info, "fileFormat": "tfrecord"}))
    with pytest.raises(rlds.DatasetError, match=r"is stored as tfrecord, not array_record: it cannot be read by "
                                                r"record index \(use --data-source memory\)$"):
        loader.load_training_data(copy, batch_size=2, history=1, chunk=1, data_source="array_record")


def _copy(dataset_dir, tmp_path):
    copy = tmp_path / "copy" / dataset_dir.name
    shutil.copytree(dataset_dir, copy, ignore=shutil.ignore_patterns("step_index"))
    return copy


def _never_decode(*args, **kwargs):
    raise AssertionError("a record was decoded")


def test_a_store_opens_from_its_small_index_and_rebuilds_it_when_the_dataset_changes(toy_dataset, tmp_path,
                                                                                     monkeypatch):
    dataset_dir = _copy(toy_dataset, tmp_path)
    kwargs = {"batch_size": 4, "history": 2, "chunk": 3, "seed": 1}
    loader.load_training_data(dataset_dir, data_source="array_record", **kwargs)  # builds the copy
    (index_file,) = dataset_dir.glob(f"step_index/*/{step_index.INDEX_FILENAME}")
    episodes = json.loads(index_file.read_text())["episodes"]
    assert len(episodes) == 10 and index_file.stat().st_size < 400 * len(episodes)  # no steps in the index
    monkeypatch.setattr(step_index, "episode_from_record", _never_decode)
    memory = loader.load_training_data(dataset_dir, **kwargs)
    disk = loader.load_training_data(dataset_dir, data_source="array_record", **kwargs)
    _assert_same_batches(iter(memory.loader), iter(disk.loader), memory.loader.batches_per_epoch)
    (shard,) = dataset_dir.glob("*.array_record-*")
    os.utime(shard, ns=(shard.stat().st_atime_ns, shard.stat().st_mtime_ns + 10**9))  # the dataset changed
    with pytest.raises(AssertionError, match="a record was decoded"):
        loader.load_training_data(dataset_dir, data_source="array_record", **kwargs)


def test_an_interrupted_build_leaves_no_copy_and_the_next_opening_builds_it(toy_dataset, tmp_path, monkeypatch):
    dataset_dir = _copy(toy_dataset, tmp_path)
    decode, calls = step_index.episode_from_record, []

    def dies_at_the_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return decode(*args, **kwargs)

    monkeypatch.setattr(step_index, "episode_from_record", dies_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        loader.load_training_data(dataset_dir, batch_size=4, history=2, chunk=3, data_source="array_record")
    assert list((dataset_dir / "step_index").iterdir()) == []  # neither a copy nor its staging directory
    monkeypatch.setattr(step_index, "episode_from_record", decode)
    memory, disk = _both(dataset_dir, batch_size=4, history=2, chunk=3, seed=4)
    _assert_same_batches(iter(memory.loader), iter(disk.loader), memory.loader.batches_per_epoch)


def test_a_dataset_directory_that_cannot_be_written_keeps_its_copy_in_the_cache(toy_dataset, tmp_path,
                                                                                monkeypatch):
    dataset_dir = _copy(toy_dataset, tmp_path)
    monkeypatch.setenv("MEE_JAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(step_index.os, "access", lambda path, mode: False)  # tests run as root: chmod is moot
    memory, disk = _both(dataset_dir, batch_size=4, history=2, chunk=3, seed=4)
    _assert_same_batches(iter(memory.loader), iter(disk.loader), memory.loader.batches_per_epoch)
    assert not (dataset_dir / "step_index").exists()
    assert len(list((tmp_path / "cache" / "step_index").glob(f"*/*/{step_index.INDEX_FILENAME}"))) == 1
