"""The training loader: windows of T history observations with K-step action chunks, shuffled and batched.

Every step t of every episode is one sample. Its window holds the T observations ending at t and, for each of
those T steps, the K actions starting there (see ``mee_jax/batch.py`` for the keys, dtypes and shapes).
History steps before the episode start repeat the first observation and have ``obs_mask`` False; chunk steps
past the episode end repeat the last action and have ``action_mask`` False (so do all chunk steps of padded
history steps).

By default the episodes are held in memory, concatenated step by step, already normalised, so a batch is a
handful of NumPy gathers (``EpisodeStore``). A LIBERO-sized suite at 128x128 is ~7 GB of images: beyond RAM,
``data_source="array_record"`` gathers the frames a batch needs from a memory-mapped step copy of the
dataset's files instead (``mee_jax.data.disk_store``, ``mee_jax.data.step_index``), with the same batches.
"""

from __future__ import annotations

import dataclasses
import itertools
import pathlib
import queue
import threading
from collections.abc import Iterator, Sequence
from typing import Protocol

import jax
import numpy as np

from mee_jax.batch import TOKEN_LENGTH
from mee_jax.data import disk_store, noise
from mee_jax.data.layout import OURS, DatasetLayout
from mee_jax.data.regimes import DataRegime, apply_regime
from mee_jax.data.rlds import DatasetError, Episode, read_episodes
from mee_jax.data.statistics_files import (  # noqa: F401  (the first two re-exported: the loader's API)
    TOKENIZER_FILENAME,
    save_dataset_statistics,
    saved_statistics,
)
from mee_jax.data.stats import NormalizationStats, normalize_actions, normalize_object_state, normalize_state
from mee_jax.data.tokenizer import InstructionTokenizer
from mee_jax.data.windows import window_times

# The stream of default_rng([seed, epoch, batch, stream]) that draws per-batch action noise.
_PER_BATCH_ACTION_NOISE = 1

Batch = dict[str, np.ndarray]


@dataclasses.dataclass(frozen=True)
class EpisodeStore:
    """All steps of all episodes concatenated along axis 0 (N steps, E episodes), normalised."""

    image: np.ndarray | None  # uint8 (N, H, W, 3); None: the dataset has no such camera
    wrist_image: np.ndarray | None  # uint8 (N, H, W, 3)
    object_state: np.ndarray | None  # float32 (N, O), normalised; None: the dataset has none
    state: np.ndarray  # float32 (N, S), normalised
    actions: np.ndarray  # float32 (N, D), normalised
    step_episode: np.ndarray  # int64 (N,): the episode of each step
    episode_start: np.ndarray  # int64 (E,): index of each episode's first step
    episode_length: np.ndarray  # int64 (E,)
    instruction_tokens: np.ndarray  # int32 (E, L)
    task_id: np.ndarray  # int32 (E,)

    @property
    def num_steps(self) -> int:
        return len(self.actions)

    def windows(self, steps: np.ndarray, history: int, chunk: int) -> Batch:
        """The windows ending at the flat step indices ``steps`` (B,): ``gather_windows``."""
        return gather_windows(self, steps, history, chunk)

    def frame_shape(self, key: str) -> tuple[int, ...] | None:
        """The per-step shape of ``key`` (``"image"``, ``"state"``...), None where the store has none."""
        value = getattr(self, key)
        return None if value is None else value.shape[1:]


def build_store(
    episodes: Sequence[Episode],
    stats: NormalizationStats,
    tokenizer: InstructionTokenizer,
    *,
    dataset: str = "?",
) -> EpisodeStore:
    """Normalises and concatenates ``episodes``; they must share image, state and action shapes, and an optional
    key (a camera, the object state) is kept only if every episode has it."""
    if not episodes:
        raise DatasetError(f"dataset {dataset!r}: no episodes to load")
    first = episodes[0]
    for index, episode in enumerate(episodes):
        for key, value, reference in (
            ("observation/image", episode.image, first.image),
            ("observation/wrist_image", episode.wrist_image, first.wrist_image),
            ("observation/object_state", episode.object_state, first.object_state),
            ("observation/state", episode.state, first.state),
            ("action", episode.action, first.action),
        ):
            if (value is None) != (reference is None):
                raise DatasetError(
                    f"dataset {dataset!r}, episode {index} ({episode.episode_id!r}): key {key!r} is "
                    f"{'missing' if value is None else 'present'}, unlike in episode 0"
                )
            if value is not None and value.shape[1:] != reference.shape[1:]:
                raise DatasetError(
                    f"dataset {dataset!r}, episode {index} ({episode.episode_id!r}): key {key!r} has "
                    f"per-step shape {value.shape[1:]}, episode 0 has {reference.shape[1:]}"
                )
    lengths = np.array([episode.num_steps for episode in episodes], np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    joined = lambda key: None if getattr(first, key) is None else np.concatenate(
        [getattr(episode, key) for episode in episodes])
    object_state = joined("object_state")
    if object_state is not None and stats.object_state_mean is not None:
        object_state = normalize_object_state(object_state, stats)
    elif object_state is not None:
        object_state = None  # statistics without object state (an older dataset's): the key is not offered
    return EpisodeStore(
        image=joined("image"),
        wrist_image=joined("wrist_image"),
        object_state=object_state,
        state=normalize_state(np.concatenate([episode.state for episode in episodes]), stats),
        actions=normalize_actions(np.concatenate([episode.action for episode in episodes]), stats),
        step_episode=np.repeat(np.arange(len(episodes)), lengths),
        episode_start=starts,
        episode_length=lengths,
        instruction_tokens=tokenizer.encode([episode.instruction for episode in episodes], TOKEN_LENGTH),
        task_id=np.array([episode.task_id for episode in episodes], np.int32),
    )


def gather_windows(store: EpisodeStore, steps: np.ndarray, history: int, chunk: int) -> Batch:
    """The batch of windows ending at the flat step indices ``steps`` (B,), per the ``mee_jax.batch``
    contract."""
    episode = store.step_episode[steps]
    start = store.episode_start[episode]  # (B,)
    obs_time, obs_mask, action_time, action_mask = window_times(
        steps - start, store.episode_length[episode], history, chunk)
    obs_index = start[:, None] + obs_time
    action_index = start[:, None, None] + action_time
    optional = {key: np.take(getattr(store, key), obs_index, axis=0)
                for key in ("image", "wrist_image", "object_state") if getattr(store, key) is not None}
    return {
        **optional,
        "state": np.take(store.state, obs_index, axis=0),
        "obs_mask": obs_mask,
        "instruction_tokens": store.instruction_tokens[episode],
        "task_id": store.task_id[episode],
        "actions": np.take(store.actions, action_index, axis=0),
        "action_mask": action_mask,
    }


class WindowStore(Protocol):
    """What ``BatchLoader`` and ``validation_batches`` sample from: ``EpisodeStore`` (in memory) or
    ``mee_jax.data.disk_store.DiskEpisodeStore`` (gathered from the step copy of the ``array_record`` files)."""

    @property
    def num_steps(self) -> int: ...

    def windows(self, steps: np.ndarray, history: int, chunk: int) -> Batch: ...

    def frame_shape(self, key: str) -> tuple[int, ...] | None: ...


@dataclasses.dataclass(frozen=True)
class BatchLoader:
    """Shuffled batches of windows: epoch e visits every step once in the order of ``default_rng([seed, e])``.

    ``drop_remainder`` drops the last incomplete batch of each epoch (fixed shapes for jit); otherwise it is
    yielded smaller. ``action_noise`` (one of ``noise.ACTION_NOISES``) corrupts every batch's normalised action
    targets anew (``noise.corrupt_normalized_actions``), drawn from ``default_rng([seed, e, batch, 1])``, so a
    resumed run sees the same noise as an uninterrupted one.
    """

    store: WindowStore
    batch_size: int
    history: int
    chunk: int
    seed: int = 0
    drop_remainder: bool = True
    action_noise: str | None = None

    def __post_init__(self):
        if min(self.batch_size, self.history, self.chunk) < 1:
            raise ValueError(
                f"batch_size, history, chunk must be >= 1, got {self.batch_size, self.history, self.chunk}"
            )
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.drop_remainder and self.batches_per_epoch == 0:
            raise DatasetError(
                f"batch_size {self.batch_size} exceeds the {self.store.num_steps} samples of the dataset "
                "and drop_remainder is set: no batch at all"
            )

    @property
    def batches_per_epoch(self) -> int:
        full, rest = divmod(self.store.num_steps, self.batch_size)
        return full + (0 if self.drop_remainder or rest == 0 else 1)

    def epoch(self, epoch: int, start: int = 0) -> Iterator[Batch]:
        """The batches of one epoch, from its ``start``-th batch on."""
        order = np.random.default_rng([self.seed, epoch]).permutation(self.store.num_steps)
        for index in range(start, self.batches_per_epoch):
            steps = order[index * self.batch_size : (index + 1) * self.batch_size]
            batch = self.store.windows(steps, self.history, self.chunk)
            if self.action_noise is not None:
                rng = np.random.default_rng([self.seed, epoch, index, _PER_BATCH_ACTION_NOISE])
                batch["actions"] = noise.corrupt_normalized_actions(self.action_noise, batch["actions"], rng)
            yield batch

    def from_batch(self, batch_index: int) -> Iterator[Batch]:
        """Batches forever, starting with the ``batch_index``-th of the infinite stream (counting from 0), so a
        resumed run sees exactly the batches an uninterrupted one would."""
        first_epoch, start = divmod(batch_index, self.batches_per_epoch)
        yield from self.epoch(first_epoch, start)
        for epoch in itertools.count(first_epoch + 1):
            yield from self.epoch(epoch)

    def __iter__(self) -> Iterator[Batch]:
        """Batches forever, epoch after epoch."""
        return self.from_batch(0)


def split_for_devices(batch: Batch, num_devices: int) -> Batch:
    """Reshapes every array ``(B, ...)`` to ``(num_devices, B // num_devices, ...)`` for ``pmap``."""
    size = len(batch["task_id"])
    if size % num_devices:
        raise ValueError(f"batch of {size} windows does not split evenly over {num_devices} devices")
    return {
        key: value.reshape(num_devices, size // num_devices, *value.shape[1:]) for key, value in batch.items()
    }


def prefetch_to_device(
    batches: Iterator[Batch], size: int = 2, sharding: jax.sharding.Sharding | None = None
) -> Iterator[dict[str, jax.Array]]:
    """Produces and ``jax.device_put``s the next ``size`` batches on a background thread while the caller
    trains.

    ``sharding`` (e.g. ``NamedSharding(mesh, PartitionSpec('data'))``) splits each batch over devices; the
    default puts it on the default device. An exception in the producer is re-raised in the consumer.
    """
    ready: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()
    done = object()

    def offer(item) -> bool:
        """Queues ``item`` unless the consumer has gone away; returns whether to keep producing."""
        while not stop.is_set():
            try:
                ready.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for batch in batches:
                if not offer(jax.device_put(batch, sharding)):
                    return
            offer(done)
        except BaseException as error:  # noqa: BLE001  (handed to the consumer, which re-raises it)
            offer(error)

    thread = threading.Thread(target=produce, name="mee_jax-prefetch", daemon=True)
    thread.start()
    try:
        while (item := ready.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()


@dataclasses.dataclass(frozen=True)
class TrainingData:
    """What a training run needs from its dataset (stats, tokenizer and regime go into config/checkpoints)."""

    loader: BatchLoader
    stats: NormalizationStats
    tokenizer: InstructionTokenizer
    regime_record: dict
    dataset_dir: pathlib.Path
    validation: WindowStore | None = None  # the held-out demonstrations (clean, never in the regime)


def load_training_data(
    dataset_dir: str | pathlib.Path,
    *,
    batch_size: int,
    history: int,
    chunk: int,
    seed: int = 0,
    regime: DataRegime | None = None,
    drop_remainder: bool = True,
    layout: DatasetLayout = OURS,
    image_size: int | None = None,
    data_source: str = "memory",
    max_cached_episodes: int | None = None,
) -> TrainingData:
    """Reads the dataset, applies ``regime`` (default: the standard one) to its training split; returns the
    loader, the statistics and the held-out (``split == "validation"``) episodes as a store.

    The statistics and tokenizer saved next to the dataset are used when present (our datasets); a missing one
    (an external RLDS dataset) is computed from all its training episodes (``saved_statistics``). ``layout``
    and ``image_size``: an external dataset's keys, and the size its images are resized to
    (``rlds.read_episodes``).

    ``data_source`` (one of ``disk_store.DATA_SOURCES``): ``"memory"`` holds every episode in RAM
    (``EpisodeStore``); ``"array_record"`` gathers each batch from the dataset's memory-mapped step copy (built
    from its records on the first opening), holding the low-dim steps and at most ``max_cached_episodes``
    (default ``disk_store.DEFAULT_MAX_CACHED_EPISODES``) episodes' frames corrupted by the regime's image noise
    (``disk_store.DiskEpisodeStore``), for datasets larger than memory. Both give the same batches.
    """
    dataset_dir = pathlib.Path(dataset_dir)
    if data_source not in disk_store.DATA_SOURCES:
        raise ValueError(f"data_source must be one of {', '.join(disk_store.DATA_SOURCES)}; got {data_source!r}")
    if data_source == "array_record":
        opened = disk_store.open_disk_stores(
            dataset_dir, regime=regime, layout=layout, image_size=image_size,
            max_cached_episodes=max_cached_episodes or disk_store.DEFAULT_MAX_CACHED_EPISODES)
        store, validation = opened.training, opened.validation
        stats, tokenizer, record = opened.stats, opened.tokenizer, opened.regime_record
    else:
        episodes = read_episodes(dataset_dir, layout=layout, image_size=image_size)
        training = [episode for episode in episodes if episode.split != "validation"]
        held_out = [episode for episode in episodes if episode.split == "validation"]
        if not training:
            raise DatasetError(f"dataset {str(dataset_dir)!r}: every episode is in the validation split")
        stats, tokenizer = saved_statistics(dataset_dir, training)
        selected, record = apply_regime(training, regime or DataRegime(), dataset=str(dataset_dir))
        store = build_store(selected, stats, tokenizer, dataset=str(dataset_dir))
        validation = build_store(held_out, stats, tokenizer, dataset=str(dataset_dir)) if held_out else None
    regime = regime or DataRegime()
    per_batch_noise = regime.action_noise if regime.action_noise_draw == "per_batch" else None
    loader = BatchLoader(store, batch_size, history, chunk, seed=seed, drop_remainder=drop_remainder,
                         action_noise=per_batch_noise)
    return TrainingData(loader, stats, tokenizer, record, dataset_dir, validation)


def validation_batches(store: WindowStore, history: int, chunk: int, batch_size: int,
                       max_windows: int) -> list[Batch]:
    """A fixed set of held-out windows, at most ``max_windows`` steps evenly spaced over all held-out steps, in
    batches of ``batch_size`` (the last one padded by repeating its first window, with ``action_mask`` False, so
    every batch has one shape)."""
    if batch_size < 1 or max_windows < 1:
        raise ValueError(f"batch_size and max_windows must be >= 1, got {batch_size} and {max_windows}")
    steps = np.unique(np.linspace(0, store.num_steps - 1, min(max_windows, store.num_steps)).round().astype(np.int64))
    batches = []
    for first in range(0, len(steps), batch_size):
        chosen = steps[first:first + batch_size]
        padding = batch_size - len(chosen)
        batch = store.windows(np.concatenate([chosen, np.full(padding, chosen[0])]), history, chunk)
        batch["action_mask"][len(chosen):] = False
        batches.append(batch)
    return batches
