"""Training windows gathered from a step-major copy of the dataset's ``array_record`` files: datasets larger than
memory.

``EpisodeStore`` (``loader.py``) holds every step of every episode in RAM. ``DiskEpisodeStore`` holds an index
of its episodes (first step, length, task, instruction tokens) and gathers each batch's frames, states and
actions from the dataset's step-major copy (``step_index``: raw per-step files, memory-mapped), normalising
what it gathered: only the frames a batch needs are read, none decoded, so it runs near the in-memory store's
speed while the operating system's page cache, not the process, holds the data (``bench/results/data.md``).

It yields the same batches as the in-memory store for the same seed (``BatchLoader`` draws the order; both
stores compute their windows with ``windows.window_times``), with every data regime: few-shot and imbalance
select from the index (``regimes.select_regime`` reads only task ids), and the image and once-drawn action
noise is drawn per episode from a stream seeded by its position (``regimes.corrupt_episode``), so corrupting
an episode when a batch first needs it gives the arrays corrupting all of them up front gives. A corrupted
episode's changed fields are kept in a small LRU cache (``max_cached_episodes``); under image noise every
episode is corrupted whole when read, so such a regime costs that corruption per cache miss.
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
from mee_jax.data.rlds import DatasetError
from mee_jax.data.statistics_files import saved_statistics
from mee_jax.data.stats import NormalizationStats, normalize_actions, normalize_object_state, normalize_state
from mee_jax.data.step_index import StepIndex, open_step_index
from mee_jax.data.tokenizer import InstructionTokenizer
from mee_jax.data.windows import window_times

# Where a run's batches come from: ``memory`` (``loader.EpisodeStore``) or ``array_record`` (this module).
DATA_SOURCES = ("memory", "array_record")
DEFAULT_MAX_CACHED_EPISODES = 32

# The batch keys of a store, with the Episode field (and step-copy field) each is gathered from.
_BATCH_FIELDS = {"image": "image", "wrist_image": "wrist_image", "object_state": "object_state", "state": "state",
                 "actions": "action"}


class DiskEpisodeStore:
    """The episodes at positions ``members`` of ``steps``, normalised by ``stats``, corrupted by ``regime``
    (member i at training-split position ``positions[i]``; None: clean, the held-out store).

    Satisfies ``loader.WindowStore``. ``cached_episodes`` is how many corrupted episodes are held now, never
    more than ``max_cached_episodes``; ``corrupted_episodes`` counts corruptions (cache misses) since opening.
    """

    def __init__(self, steps: StepIndex, members: Sequence[int], *, stats: NormalizationStats,
                 tokenizer: InstructionTokenizer, dataset: str, regime: DataRegime | None = None,
                 positions: Sequence[int] | None = None,
                 max_cached_episodes: int = DEFAULT_MAX_CACHED_EPISODES):
        if max_cached_episodes < 1:
            raise ValueError(f"max_cached_episodes must be >= 1, got {max_cached_episodes}")
        if not members:
            raise DatasetError(f"dataset {dataset!r}: no episodes to load")
        self._steps, self._stats, self._dataset, self._regime = steps, stats, dataset, regime
        self._members = np.asarray(members, np.int64)  # (E,)
        self._positions = None if positions is None else np.asarray(positions, np.int64)  # (E,)
        entries = [steps.episodes[member] for member in members]
        self._first_step = np.array([entry.first_step for entry in entries], np.int64)  # (E,), rows of the copy
        self.episode_length = np.array([entry.num_steps for entry in entries], np.int64)  # (E,)
        self.episode_start = np.concatenate([[0], np.cumsum(self.episode_length)[:-1]]).astype(np.int64)  # (E,)
        self.instruction_tokens = tokenizer.encode([entry.instruction for entry in entries],
                                                   TOKEN_LENGTH)  # int32 (E, L)
        self.task_id = np.array([entry.task_id for entry in entries], np.int32)  # (E,)
        fields = dict(_BATCH_FIELDS)
        if stats.object_state_mean is None:
            del fields["object_state"]  # statistics without object state: the key is not offered (as in memory)
        self._fields = {key: field for key, field in fields.items() if field in steps.arrays}
        changed = set()
        if regime is not None and regime.image_noise is not None:
            changed |= {"image", "wrist_image"}
        if regime is not None and regime.action_noise is not None and regime.action_noise_draw == "once":
            changed.add("action")
        self._corrupted_fields = changed & set(self._fields.values())
        self.max_cached_episodes = max_cached_episodes
        self._cache: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()
        self.corrupted_episodes = 0

    @property
    def num_steps(self) -> int:
        return int(self.episode_length.sum())

    @property
    def num_episodes(self) -> int:
        return len(self._members)

    @property
    def cached_episodes(self) -> int:
        return len(self._cache)

    def frame_shape(self, key: str) -> tuple[int, ...] | None:
        """The per-step shape of ``key`` (``"image"``, ``"state"``...), None where the store has none."""
        field = self._fields.get(key)
        return None if field is None else self._steps.arrays[field].shape[1:]

    def _corrupted(self, index: int) -> dict[str, np.ndarray]:
        """The regime's corrupted fields of episode ``index`` (raw: not normalised), by step-copy field, from
        the cache or computed (then the most recently used)."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        cameras = bool(self._corrupted_fields & {"image", "wrist_image"})
        episode = self._steps.episode(int(self._members[index]), cameras=cameras)
        episode = corrupt_episode(episode, int(self._positions[index]), self._regime, dataset=self._dataset)
        arrays = {field: getattr(episode, field) for field in self._corrupted_fields}
        self.corrupted_episodes += 1
        self._cache[index] = arrays
        while len(self._cache) > self.max_cached_episodes:
            self._cache.popitem(last=False)
        return arrays

    def windows(self, steps: np.ndarray, history: int, chunk: int) -> dict[str, np.ndarray]:
        """The windows ending at the flat step indices ``steps`` (B,), as ``loader.gather_windows`` gives them
        from an in-memory store: one gather per key from the step copy, normalised after gathering
        (elementwise, so the values are those of normalising first); a corrupted field is gathered episode by
        episode from the cache."""
        steps = np.asarray(steps, np.int64)
        episode = np.searchsorted(self.episode_start, steps, side="right") - 1  # (B,)
        obs_time, obs_mask, action_time, action_mask = window_times(
            steps - self.episode_start[episode], self.episode_length[episode], history, chunk)
        first = self._first_step[episode]  # (B,)
        out = {}
        for key, field in self._fields.items():
            time = action_time if key == "actions" else obs_time  # (B, T) or (B, T, K), episode time
            if field in self._corrupted_fields:
                values = np.empty((*time.shape, *self._steps.arrays[field].shape[1:]),
                                  self._steps.arrays[field].dtype)
                for index in np.unique(episode):
                    rows = np.flatnonzero(episode == index)
                    values[rows] = self._corrupted(int(index))[field][time[rows]]
            else:
                rows = first.reshape(-1, *[1] * (time.ndim - 1)) + time
                values = np.take(self._steps.arrays[field], rows, axis=0)
            out[key] = values
        out["state"] = normalize_state(out["state"], self._stats)
        out["actions"] = normalize_actions(out["actions"], self._stats)
        if "object_state" in out:
            out["object_state"] = normalize_object_state(out["object_state"], self._stats)
        return {**out, "obs_mask": obs_mask, "instruction_tokens": self.instruction_tokens[episode],
                "task_id": self.task_id[episode], "action_mask": action_mask}

    def close(self) -> None:
        """Drops the cache and the step copy's mappings (shared by a training and a held-out store: closing
        one closes both)."""
        self._cache.clear()
        self._steps.arrays.clear()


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
    episodes, with the statistics and tokenizer ``statistics_files.saved_statistics`` gives, over the
    dataset's step copy (``step_index.open_step_index``: built on the first opening, read from its index
    after). A tfrecord dataset is a ``DatasetError`` (it cannot be read by record index)."""
    dataset_dir = pathlib.Path(dataset_dir)
    steps = open_step_index(dataset_dir, layout=layout, image_size=image_size)
    episodes = [steps.episode(position) for position in range(len(steps.episodes))]
    training = [position for position, episode in enumerate(episodes) if episode.split != "validation"]
    held_out = [position for position, episode in enumerate(episodes) if episode.split == "validation"]
    if not training:
        raise DatasetError(f"dataset {str(dataset_dir)!r}: every episode is in the validation split")
    stats, tokenizer = saved_statistics(dataset_dir, [episodes[position] for position in training])
    regime = regime or DataRegime()
    kept, record = select_regime([episodes[position] for position in training], regime, dataset=str(dataset_dir))
    if regime.image_noise is not None and not {"image", "wrist_image"} <= set(steps.arrays):
        raise DatasetError(f"dataset {str(dataset_dir)!r}: image_noise {regime.image_noise!r} needs both "
                           f"cameras, episode {episodes[training[kept[0]]].episode_id!r} lacks one "
                           "(a low-dim dataset?)")
    common = {"stats": stats, "tokenizer": tokenizer, "dataset": str(dataset_dir),
              "max_cached_episodes": max_cached_episodes}
    store = DiskEpisodeStore(steps, [training[position] for position in kept], regime=regime, positions=kept,
                             **common)
    validation = DiskEpisodeStore(steps, held_out, **common) if held_out else None
    return DiskStores(store, validation, stats, tokenizer, record)
