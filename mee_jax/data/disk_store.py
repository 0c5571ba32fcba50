"""Training episodes read from the dataset's ``array_record`` files by record index: datasets larger than memory.

``EpisodeStore`` (``loader.py``) holds every step of every episode in RAM. ``DiskEpisodeStore`` holds only an
index of the episodes (their record number, length, task, instruction tokens) and decodes, when a batch needs
it, the one serialised record of each episode the batch touches, normalised and with the regime's noise, into a
small LRU cache (``max_cached_episodes``). Memory is bounded by that cache, not by the dataset.

It yields the same batches as the in-memory store for the same seed (``BatchLoader`` draws the order; both
stores compute their windows with ``loader.window_times``), with every data regime: few-shot and imbalance
select from the index (``regimes.select_regime`` reads only task ids), and the image and once-drawn action
noise is drawn per episode from a stream seeded by its position (``regimes.corrupt_episode``), so corrupting
an episode when it is read gives the arrays corrupting all of them up front gives.

Opening the store reads every record once (one at a time) to validate it as ``rlds.read_episodes`` does and to
compute the statistics a dataset without ``normalization.json`` needs; only states and actions are kept for
that. Random shuffling over all steps means a batch of B windows touches up to B episodes, each decoded whole
(its images included): throughput is bounded by decoding, see ``bench/data.py``.
"""

from __future__ import annotations

import collections
import dataclasses
import pathlib
from collections.abc import Sequence

import numpy as np

from mee_jax.batch import TOKEN_LENGTH
from mee_jax.data.layout import OURS, DatasetLayout
from mee_jax.data.regimes import DataRegime, corrupt_episode, select_regime
from mee_jax.data.rlds import DatasetError, DatasetFileError, Episode, episode_from_record, open_shards
from mee_jax.data.stats import NormalizationStats, normalize_actions, normalize_object_state, normalize_state
from mee_jax.data.tokenizer import InstructionTokenizer

# Where a run's batches come from: ``memory`` (``loader.EpisodeStore``) or ``array_record`` (this module).
DATA_SOURCES = ("memory", "array_record")
DEFAULT_MAX_CACHED_EPISODES = 32

# The per-step keys of a store, with the name of their Episode field.
_STEP_KEYS = {"image": "image", "wrist_image": "wrist_image", "object_state": "object_state", "state": "state",
              "actions": "action"}


class _Shards:
    """Random access to the records of one split, numbered across its shards in episode order."""

    def __init__(self, dataset_dir: pathlib.Path, split: str = "train"):
        self.builder, self._readers = open_shards(dataset_dir, split)
        counts = [reader.num_records() for reader in self._readers]
        self._first = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # (shards + 1,)
        self._paths = [str(path) for path in self.builder.info.splits[split].filepaths]

    def __len__(self) -> int:
        return int(self._first[-1])

    def read(self, record: int) -> bytes:
        shard = int(np.searchsorted(self._first, record, side="right")) - 1
        try:
            return self._readers[shard].read([record - int(self._first[shard])])[0]
        except RuntimeError as error:
            raise DatasetFileError(f"{self._paths[shard]}: cannot read record {record - int(self._first[shard])}, "
                                   f"truncated or corrupt (rebuild the dataset): {' '.join(str(error).split())}"
                                   ) from None

    def close(self) -> None:
        for reader in self._readers:
            reader.close()
        self._readers = []


@dataclasses.dataclass(frozen=True)
class _IndexEntry:
    """One episode as the index keeps it: no images, states and actions only until the statistics exist."""

    record: int  # the record number in the split
    episode: Episode  # cameras dropped
    shapes: dict[str, tuple[int, ...] | None]  # per-step shape of each of _STEP_KEYS' fields, None: absent


def _check_same_keys(entries: Sequence[_IndexEntry], dataset: str) -> None:
    """Every episode of a store must have the keys and per-step shapes of the first (as ``build_store``)."""
    first = entries[0].shapes
    for index, entry in enumerate(entries):
        for field, shape in entry.shapes.items():
            key = "action" if field == "action" else f"observation/{field}"
            if (shape is None) != (first[field] is None):
                raise DatasetError(f"dataset {dataset!r}, episode {index} ({entry.episode.episode_id!r}): key "
                                   f"{key!r} is {'missing' if shape is None else 'present'}, unlike in episode 0")
            if shape is not None and shape != first[field]:
                raise DatasetError(f"dataset {dataset!r}, episode {index} ({entry.episode.episode_id!r}): key "
                                   f"{key!r} has per-step shape {shape}, episode 0 has {first[field]}")


class DiskEpisodeStore:
    """The episodes of ``entries`` read on demand from ``shards``, normalised by ``stats``, corrupted by
    ``regime`` (episode i at training-split position ``positions[i]``; None: clean, the held-out store).

    Satisfies ``loader.WindowStore``. ``cached_episodes`` is how many decoded episodes are held now, never more
    than ``max_cached_episodes``; ``decoded_episodes`` counts decodes (cache misses) since opening.
    """

    def __init__(self, shards: _Shards, entries: Sequence[_IndexEntry], *, stats: NormalizationStats,
                 tokenizer: InstructionTokenizer, dataset: str, layout: DatasetLayout, image_size: int | None,
                 regime: DataRegime | None = None, positions: Sequence[int] | None = None,
                 max_cached_episodes: int = DEFAULT_MAX_CACHED_EPISODES):
        if max_cached_episodes < 1:
            raise ValueError(f"max_cached_episodes must be >= 1, got {max_cached_episodes}")
        if not entries:
            raise DatasetError(f"dataset {dataset!r}: no episodes to load")
        _check_same_keys(entries, dataset)
        self._shards, self._stats, self._dataset = shards, stats, dataset
        self._layout, self._image_size, self._regime = layout, image_size, regime
        self._records = np.array([entry.record for entry in entries], np.int64)  # (E,)
        self._positions = None if positions is None else np.asarray(positions, np.int64)  # (E,)
        self.episode_length = np.array([entry.episode.num_steps for entry in entries], np.int64)  # (E,)
        self.episode_start = np.concatenate([[0], np.cumsum(self.episode_length)[:-1]]).astype(np.int64)  # (E,)
        self.instruction_tokens = tokenizer.encode([entry.episode.instruction for entry in entries],
                                                   TOKEN_LENGTH)  # int32 (E, L)
        self.task_id = np.array([entry.episode.task_id for entry in entries], np.int32)  # (E,)
        shapes = dict(entries[0].shapes)
        if shapes["object_state"] is not None and stats.object_state_mean is None:
            shapes["object_state"] = None  # statistics without object state: the key is not offered (as in memory)
        self._shapes = {key: shapes[field] for key, field in _STEP_KEYS.items()}
        self._dtypes = {key: np.uint8 if key in ("image", "wrist_image") else np.float32 for key in _STEP_KEYS}
        self.max_cached_episodes = max_cached_episodes
        self._cache: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()
        self.decoded_episodes = 0

    @property
    def num_steps(self) -> int:
        return int(self.episode_length.sum())

    @property
    def num_episodes(self) -> int:
        return len(self._records)

    @property
    def cached_episodes(self) -> int:
        return len(self._cache)

    def frame_shape(self, key: str) -> tuple[int, ...] | None:
        """The per-step shape of ``key`` (``"image"``, ``"state"``...), None where the store has none."""
        return self._shapes[key]

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """Episode ``index``'s per-step arrays by store key (``"image"`` uint8 (N, H, W, 3), ``"state"`` float32
        (N, S) normalised, ...), from the cache or decoded from its record (then the most recently used)."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        record = int(self._records[index])
        episode = episode_from_record(self._shards.read(record), self._shards.builder.info.features,
                                      dataset=self._dataset, index=record, layout=self._layout,
                                      image_size=self._image_size)
        if self._regime is not None:
            episode = corrupt_episode(episode, int(self._positions[index]), self._regime, dataset=self._dataset)
        arrays = {"state": normalize_state(episode.state, self._stats),
                  "actions": normalize_actions(episode.action, self._stats)}
        for key in ("image", "wrist_image"):
            if self._shapes[key] is not None:
                arrays[key] = getattr(episode, key)
        if self._shapes["object_state"] is not None:
            arrays["object_state"] = normalize_object_state(episode.object_state, self._stats)
        self.decoded_episodes += 1
        self._cache[index] = arrays
        while len(self._cache) > self.max_cached_episodes:
            self._cache.popitem(last=False)
        return arrays

    def windows(self, steps: np.ndarray, history: int, chunk: int) -> dict[str, np.ndarray]:
        """The windows ending at the flat step indices ``steps`` (B,), as ``loader.gather_windows`` gives them
        from an in-memory store; each episode the batch touches is fetched once, in index order."""
        from mee_jax.data.loader import window_times  # the loader imports this module

        steps = np.asarray(steps, np.int64)
        episode = np.searchsorted(self.episode_start, steps, side="right") - 1  # (B,)
        obs_time, obs_mask, action_time, action_mask = window_times(
            steps - self.episode_start[episode], self.episode_length[episode], history, chunk)
        size = len(steps)
        out = {key: np.empty((size, history, *([chunk] if key == "actions" else []), *shape), self._dtypes[key])
               for key, shape in self._shapes.items() if shape is not None}
        for index in np.unique(episode):
            rows = np.flatnonzero(episode == index)
            arrays = self.episode(int(index))
            for key, values in arrays.items():
                out[key][rows] = values[(action_time if key == "actions" else obs_time)[rows]]
        return {**out, "obs_mask": obs_mask, "instruction_tokens": self.instruction_tokens[episode],
                "task_id": self.task_id[episode], "action_mask": action_mask}

    def close(self) -> None:
        """Closes the shard readers (shared by a training and a held-out store: closing one closes both)."""
        self._cache.clear()
        self._shards.close()


def _index(shards: _Shards, dataset: str, layout: DatasetLayout, image_size: int | None) -> list[_IndexEntry]:
    """Every record of ``shards`` decoded and validated once, one at a time, kept without its cameras; task ids
    numbered by sorted instruction where the metadata has none (as ``read_episodes``)."""
    entries = []
    for record in range(len(shards)):
        episode = episode_from_record(shards.read(record), shards.builder.info.features, dataset=dataset,
                                      index=record, layout=layout, image_size=image_size)
        shapes = {field: None if getattr(episode, field) is None else getattr(episode, field).shape[1:]
                  for field in _STEP_KEYS.values()}
        entries.append(_IndexEntry(record, dataclasses.replace(episode, image=None, wrist_image=None), shapes))
    if not entries:
        raise DatasetError(f"dataset {dataset!r}: split 'train' has no episodes")
    if any(entry.episode.task_id < 0 for entry in entries):
        task_of = {text: i for i, text in enumerate(sorted({entry.episode.instruction for entry in entries}))}
        entries = [dataclasses.replace(entry, episode=dataclasses.replace(
            entry.episode, task_id=task_of[entry.episode.instruction])) for entry in entries]
    return entries


@dataclasses.dataclass(frozen=True)
class DiskStores:
    """What ``open_disk_stores`` returns: the training store (under the regime), the held-out one, the
    statistics, the tokenizer and the regime's record (as ``loader.load_training_data`` needs them)."""

    training: DiskEpisodeStore
    validation: DiskEpisodeStore | None
    stats: NormalizationStats
    tokenizer: InstructionTokenizer
    regime_record: dict


def open_disk_stores(dataset_dir: str | pathlib.Path, *, regime: DataRegime | None = None,
                     layout: DatasetLayout = OURS, image_size: int | None = None,
                     max_cached_episodes: int = DEFAULT_MAX_CACHED_EPISODES) -> DiskStores:
    """The on-disk stores of an ``array_record`` dataset's training and held-out (``split == "validation"``)
    episodes, with the statistics and tokenizer ``loader.saved_statistics`` gives. A tfrecord dataset is a
    ``DatasetError`` (it cannot be read by record index)."""
    from mee_jax.data.loader import saved_statistics  # the loader imports this module

    dataset_dir = pathlib.Path(dataset_dir)
    shards = _Shards(dataset_dir)
    name = shards.builder.info.full_name
    entries = _index(shards, name, layout, image_size)
    training = [entry for entry in entries if entry.episode.split != "validation"]
    held_out = [entry for entry in entries if entry.episode.split == "validation"]
    if not training:
        raise DatasetError(f"dataset {str(dataset_dir)!r}: every episode is in the validation split")
    stats, tokenizer = saved_statistics(dataset_dir, [entry.episode for entry in training])
    regime = regime or DataRegime()
    kept, record = select_regime([entry.episode for entry in training], regime, dataset=str(dataset_dir))
    if regime.image_noise is not None:
        for position in kept:
            if training[position].shapes["image"] is None or training[position].shapes["wrist_image"] is None:
                raise DatasetError(f"dataset {str(dataset_dir)!r}: image_noise {regime.image_noise!r} needs both "
                                   f"cameras, episode {training[position].episode.episode_id!r} lacks one "
                                   "(a low-dim dataset?)")
    common = {"stats": stats, "tokenizer": tokenizer, "dataset": str(dataset_dir), "layout": layout,
              "image_size": image_size, "max_cached_episodes": max_cached_episodes}
    store = DiskEpisodeStore(shards, [training[position] for position in kept], regime=regime, positions=kept,
                             **common)
    validation = DiskEpisodeStore(shards, held_out, **common) if held_out else None
    return DiskStores(store, validation, stats, tokenizer, record)
