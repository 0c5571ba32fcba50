"""Training windows gathered from a step-major copy of the dataset's ``array_record`` files: datasets larger than
memory.

``EpisodeStore`` (``loader.py``) holds every step of every episode in RAM. ``DiskEpisodeStore`` reads the
dataset's step copy (``step_index``: a small index of the episodes and raw per-step files, memory-mapped) and
holds in memory only its episodes' index and their low-dim steps (state, object state and actions, normalised:
~110 bytes a step, where the two cameras of a 128-px step are 98 KB). A batch's frames are gathered from the
mapped files: only the frames it needs are read, none decoded, and the operating system's page cache, not the
process, holds them, so it runs near the in-memory store's speed (``bench/results/data.md``).

It yields the same batches as the in-memory store for the same seed (``BatchLoader`` draws the order; both
stores compute their windows with ``windows.window_times``), with every data regime: few-shot and imbalance
select from the index (``regimes.select_regime`` reads only task ids), and the image and once-drawn action
noise is drawn per episode from a stream seeded by its position (``regimes.corrupt_episode``), so corrupting
one episode at a time gives the arrays corrupting all of them up front gives. Once-drawn action noise is applied
when the store opens; image noise when a batch first needs an episode, whose corrupted frames are then kept in a
small LRU cache (``max_cached_episodes``), so that regime costs a corruption of a whole episode per cache miss.
"""

from __future__ import annotations

import collections
import dataclasses
import pathlib
from collections.abc import Sequence

import numpy as np

from mee_jax.batch import CAMERA_KEYS, TOKEN_LENGTH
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


class DiskEpisodeStore:
    """The episodes at positions ``members`` of ``steps``, normalised by ``stats``, corrupted by ``regime``
    (member i at training-split position ``positions[i]``; None: clean, the held-out store).

    Satisfies ``loader.WindowStore``. ``cached_episodes`` is how many episodes' frames corrupted by image noise
    are held now, never more than ``max_cached_episodes``; ``corrupted_episodes`` counts those corruptions
    (cache misses) since opening.
    """

    def __init__(self, steps: StepIndex, members: Sequence[int], *, stats: NormalizationStats,
                 tokenizer: InstructionTokenizer, dataset: str, regime: DataRegime | None = None,
                 positions: Sequence[int] | None = None,
                 max_cached_episodes: int = DEFAULT_MAX_CACHED_EPISODES):
        if max_cached_episodes < 1:
            raise ValueError(f"max_cached_episodes must be >= 1, got {max_cached_episodes}")
        if not members:
            raise DatasetError(f"dataset {dataset!r}: no episodes to load")
        self._steps, self._dataset, self._regime = steps, dataset, regime
        self._members = np.asarray(members, np.int64)  # (E,)
        self._positions = None if positions is None else np.asarray(positions, np.int64)  # (E,)
        episodes = [steps.episode(int(member)) for member in members]
        if regime is not None and regime.action_noise is not None and regime.action_noise_draw == "once":
            actions_only = dataclasses.replace(regime, image_noise=None)  # the frames are corrupted when read
            episodes = [corrupt_episode(episode, int(position), actions_only, dataset=dataset)
                        for episode, position in zip(episodes, positions)]
        first = np.array([steps.episodes[member].first_step for member in members], np.int64)
        self._first_step = first  # (E,): each episode's first row in the step copy
        self.episode_length = np.array([episode.num_steps for episode in episodes], np.int64)  # (E,)
        self.episode_start = np.concatenate([[0], np.cumsum(self.episode_length)[:-1]]).astype(np.int64)  # (E,)
        self.instruction_tokens = tokenizer.encode([episode.instruction for episode in episodes],
                                                   TOKEN_LENGTH)  # int32 (E, L)
        self.task_id = np.array([episode.task_id for episode in episodes], np.int32)  # (E,)
        joined = lambda field: np.concatenate([getattr(episode, field) for episode in episodes])  # (N, ...)
        self._low_dim = {"state": normalize_state(joined("state"), stats),  # float32 (N, S)
                         "actions": normalize_actions(joined("action"), stats)}  # float32 (N, D)
        if "object_state" in steps.arrays and stats.object_state_mean is not None:  # else not offered (as in memory)
            self._low_dim["object_state"] = normalize_object_state(joined("object_state"), stats)  # (N, O)
        self._cameras = [key for key in CAMERA_KEYS if key in steps.arrays]
        self._image_noise = regime is not None and regime.image_noise is not None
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
        if key in self._low_dim:
            return self._low_dim[key].shape[1:]
        return self._steps.arrays[key].shape[1:] if key in self._cameras else None

    def _corrupted_frames(self, index: int) -> dict[str, np.ndarray]:
        """Episode ``index``'s frames under the regime's image noise, uint8 (n, H, W, 3) by camera, from the
        cache or corrupted now (then the most recently used)."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        episode = self._steps.episode(int(self._members[index]), cameras=True)
        episode = corrupt_episode(episode, int(self._positions[index]), self._regime, dataset=self._dataset)
        frames = {key: getattr(episode, key) for key in self._cameras}
        self.corrupted_episodes += 1
        self._cache[index] = frames
        while len(self._cache) > self.max_cached_episodes:
            self._cache.popitem(last=False)
        return frames

    def windows(self, steps: np.ndarray, history: int, chunk: int) -> dict[str, np.ndarray]:
        """The windows ending at the flat step indices ``steps`` (B,), as ``loader.gather_windows`` gives them
        from an in-memory store: the low-dim steps gathered from memory, each camera's frames in one gather from
        the step copy (under image noise, episode by episode from the cache)."""
        steps = np.asarray(steps, np.int64)
        episode = np.searchsorted(self.episode_start, steps, side="right") - 1  # (B,)
        obs_time, obs_mask, action_time, action_mask = window_times(
            steps - self.episode_start[episode], self.episode_length[episode], history, chunk)
        start = self.episode_start[episode]  # (B,)
        out = {key: np.take(values, (start[:, None, None] + action_time) if key == "actions"
                            else (start[:, None] + obs_time), axis=0)
               for key, values in self._low_dim.items()}
        for key in self._cameras:
            if self._image_noise:
                frames = np.empty((*obs_time.shape, *self._steps.arrays[key].shape[1:]), np.uint8)
                for index in np.unique(episode):
                    rows = np.flatnonzero(episode == index)
                    frames[rows] = self._corrupted_frames(int(index))[key][obs_time[rows]]
            else:
                frames = np.take(self._steps.arrays[key], self._first_step[episode][:, None] + obs_time, axis=0)
            out[key] = frames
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
    if regime.image_noise is not None and not set(CAMERA_KEYS) & set(steps.arrays):
        raise DatasetError(f"dataset {str(dataset_dir)!r}: image_noise {regime.image_noise!r} needs cameras, "
                           f"episode {episodes[training[kept[0]]].episode_id!r} has none (a low-dim dataset?)")
    common = {"stats": stats, "tokenizer": tokenizer, "dataset": str(dataset_dir),
              "max_cached_episodes": max_cached_episodes}
    store = DiskEpisodeStore(steps, [training[position] for position in kept], regime=regime, positions=kept,
                             **common)
    validation = DiskEpisodeStore(steps, held_out, **common) if held_out else None
    return DiskStores(store, validation, stats, tokenizer, record)
