"""A step-major copy of an ``array_record`` dataset for random access: a small JSON index of its episodes and
one uncompressed, memory-mapped file per per-step field.

A record of the dataset is a whole episode (its frames zlib-compressed), so one frame read from the records
costs reading and decoding its whole episode. The copy holds every step's cameras, state, object state, action
and reward contiguously and raw, in record order (``<field>.bin``, their dtypes and shapes in ``index.json``),
so a batch's windows are NumPy gathers from the page cache, as from memory, and opening it reads only
``index.json``: each episode's record number, first step, length, task, instruction, id and split.

It is built from the records in one pass, each decoded and validated as ``rlds.read_episodes`` does, one at a
time (memory: one episode), the first time a store opens the dataset with a given layout and image size, in
``<dataset_dir>/step_index/<layout>-<size>/``, or under ``cache.cache_dir()`` where the dataset's directory
cannot be written. A finished copy appears by one rename, so an interrupted build leaves none. It is rebuilt
when the dataset's files change: ``index.json`` records their names, sizes and modification times. Its price is
disk: the frames uncompressed, beside their compressed records.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import tempfile
from typing import Any

import numpy as np

from mee_jax.data.cache import cache_dir, write_json_atomically
from mee_jax.data.layout import DatasetLayout
from mee_jax.data.rlds import DatasetError, DatasetFileError, Episode, episode_from_record, open_shards

# 1: one raw file per field of STEP_FIELDS, the episodes' record, first step, length, task, instruction, ids.
FORMAT = 1
INDEX_FILENAME = "index.json"
# The per-step fields of an Episode the copy keeps, with their dtype (validate_episode's).
STEP_FIELDS = {"image": np.uint8, "wrist_image": np.uint8, "object_state": np.float32, "state": np.float32,
               "action": np.float32, "reward": np.float32}
# Episode metadata kept in the index: what the stores and the regimes read (Episode.episode_id, .split).
_KEPT_METADATA = ("episode_id", "split")


@dataclasses.dataclass(frozen=True)
class IndexedEpisode:
    """One episode of the index: where its steps lie in the copy, and what a store reads without them."""

    record: int  # its record number in the split
    first_step: int  # the row of its first step in the copy's arrays
    num_steps: int
    task_id: int  # in the file: the stored one, -1 where the metadata has none; opened: see open_step_index
    instruction: str
    metadata: dict[str, str]  # the _KEPT_METADATA fields the dataset stores


@dataclasses.dataclass(frozen=True)
class StepIndex:
    """An opened copy: the episodes in record order and the (N, ...) step arrays of each field it has, mapped
    read-only from their files (a field the dataset lacks is absent)."""

    directory: pathlib.Path
    episodes: list[IndexedEpisode]
    arrays: dict[str, np.ndarray]

    def episode(self, position: int, *, cameras: bool = False) -> Episode:
        """Episode ``position`` with views of its steps in the copy (copied from disk only when read); without
        its cameras unless ``cameras``."""
        entry = self.episodes[position]
        rows = slice(entry.first_step, entry.first_step + entry.num_steps)
        steps = {field: values[rows] for field, values in self.arrays.items()
                 if cameras or field not in ("image", "wrist_image")}
        return Episode(image=steps.get("image"), wrist_image=steps.get("wrist_image"), state=steps["state"],
                       action=steps["action"], reward=steps["reward"], instruction=entry.instruction,
                       task_id=entry.task_id, metadata=dict(entry.metadata), object_state=steps.get("object_state"))


def _source(dataset_dir: pathlib.Path, shard_paths: list[pathlib.Path], layout: DatasetLayout,
            image_size: int | None) -> dict[str, Any]:
    """What the copy was made from: the dataset's files (name, size, modification time), the layout and the
    image size. A copy whose source differs is stale."""
    files = [dataset_dir / "dataset_info.json", dataset_dir / "features.json", *shard_paths]
    stamps = [[path.name, path.stat().st_size, path.stat().st_mtime_ns] for path in files if path.exists()]
    return {"format": FORMAT, "files": stamps, "layout": layout.to_dict(), "image_size": image_size}


def _copy_directory(dataset_dir: pathlib.Path, layout: DatasetLayout, image_size: int | None) -> pathlib.Path:
    """Where the copy of ``dataset_dir`` read with ``layout`` at ``image_size`` lives: inside the dataset's
    directory when it can be written, else under the cache, named by the dataset's path."""
    variant = f"{layout.name}-{image_size or 'stored'}"
    if os.access(dataset_dir, os.W_OK):
        return dataset_dir / "step_index" / variant
    digest = hashlib.sha256(str(dataset_dir.resolve()).encode()).hexdigest()[:16]
    return cache_dir() / "step_index" / f"{dataset_dir.name}-{digest}" / variant


def _check_same_fields(shapes: dict[str, tuple[int, ...] | None], first: dict[str, tuple[int, ...] | None],
                       episode: Episode, *, dataset: str, index: int) -> None:
    """Every episode must have the fields and per-step shapes of the first (as ``loader.build_store``)."""
    for field, shape in shapes.items():
        key = {"action": "action", "reward": "reward"}.get(field, f"observation/{field}")
        where = f"dataset {dataset!r}, episode {index} ({episode.episode_id!r}): key {key!r}"
        if (shape is None) != (first[field] is None):
            raise DatasetError(f"{where} is {'missing' if shape is None else 'present'}, unlike in episode 0")
        if shape is not None and shape != first[field]:
            raise DatasetError(f"{where} has per-step shape {shape}, episode 0 has {first[field]}")


def _build(dataset_dir: pathlib.Path, target: pathlib.Path, layout: DatasetLayout, image_size: int | None
           ) -> None:
    """Decodes every record of the train split once, in order, appending its steps to the copy's files in a
    staging directory that is renamed to ``target`` when complete."""
    builder, readers = open_shards(dataset_dir)
    paths = [pathlib.Path(str(path)) for path in builder.info.splits["train"].filepaths]
    name, features = builder.info.full_name, builder.info.features
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    files: dict[str, Any] = {}
    episodes: list[IndexedEpisode] = []
    first: dict[str, tuple[int, ...] | None] = {}
    rows = 0
    try:
        for path, reader in zip(paths, readers):
            for offset in range(reader.num_records()):
                try:
                    record = reader.read([offset])[0]
                except RuntimeError as error:
                    raise DatasetFileError(f"{path}: cannot read record {offset}, truncated or corrupt (rebuild "
                                           f"the dataset): {' '.join(str(error).split())}") from None
                index = len(episodes)
                episode = episode_from_record(record, features, dataset=name, index=index, layout=layout,
                                              image_size=image_size)
                shapes = {field: None if getattr(episode, field) is None else getattr(episode, field).shape[1:]
                          for field in STEP_FIELDS}
                if not episodes:
                    first = shapes
                    files = {field: open(staging / f"{field}.bin", "wb")  # noqa: SIM115  (closed below)
                             for field, shape in shapes.items() if shape is not None}
                _check_same_fields(shapes, first, episode, dataset=name, index=index)
                for field, file in files.items():
                    file.write(np.ascontiguousarray(getattr(episode, field), STEP_FIELDS[field]).tobytes())
                metadata = {key: str(episode.metadata[key]) for key in _KEPT_METADATA if key in episode.metadata}
                episodes.append(IndexedEpisode(index, rows, episode.num_steps, episode.task_id,
                                               episode.instruction, metadata))
                rows += episode.num_steps
        for file in files.values():
            file.close()
        if not episodes:
            raise DatasetError(f"dataset {name!r}: split 'train' has no episodes")
        arrays = {field: {"dtype": np.dtype(STEP_FIELDS[field]).name, "shape": [rows, *first[field]]}
                  for field in files}
        write_json_atomically(staging / INDEX_FILENAME, {
            "source": _source(dataset_dir, paths, layout, image_size), "arrays": arrays,
            "episodes": [dataclasses.asdict(entry) for entry in episodes]})
        if target.exists():  # stale: its dataset changed
            shutil.rmtree(target)
        try:
            staging.rename(target)
        except OSError:  # another process published the same copy first: keep theirs
            if not (target / INDEX_FILENAME).exists():
                raise
    finally:
        for file in files.values():
            file.close()
        for reader in readers:
            reader.close()
        shutil.rmtree(staging, ignore_errors=True)


def _read_index(directory: pathlib.Path) -> dict[str, Any] | None:
    path = directory / INDEX_FILENAME
    return json.loads(path.read_text()) if path.exists() else None


def open_step_index(dataset_dir: str | pathlib.Path, *, layout: DatasetLayout, image_size: int | None
                    ) -> StepIndex:
    """The step-major copy of the ``array_record`` dataset ``dataset_dir`` (its train split, which holds the
    held-out episodes too) read with ``layout`` at ``image_size``, built first when missing or stale. A
    tfrecord dataset, an unreadable shard or a malformed episode is a ``DatasetError`` naming it. Where the
    metadata has no task ids (an external dataset), tasks are numbered by their sorted distinct instructions."""
    dataset_dir = pathlib.Path(dataset_dir)
    builder, readers = open_shards(dataset_dir)  # the format and the shards checked even for a fresh copy
    for reader in readers:
        reader.close()
    paths = [pathlib.Path(str(path)) for path in builder.info.splits["train"].filepaths]
    directory = _copy_directory(dataset_dir, layout, image_size)
    index = _read_index(directory)
    if index is None or index["source"] != json.loads(json.dumps(_source(dataset_dir, paths, layout, image_size))):
        _build(dataset_dir, directory, layout, image_size)
        index = _read_index(directory)
    episodes = [IndexedEpisode(**entry) for entry in index["episodes"]]
    if any(entry.task_id < 0 for entry in episodes):  # no task ids stored: numbered as rlds.read_episodes does
        task_of = {text: i for i, text in enumerate(sorted({entry.instruction for entry in episodes}))}
        episodes = [dataclasses.replace(entry, task_id=task_of[entry.instruction]) for entry in episodes]
    arrays = {field: np.memmap(directory / f"{field}.bin", dtype=spec["dtype"], mode="r",
                               shape=tuple(spec["shape"])).view(np.ndarray)
              for field, spec in index["arrays"].items()}
    return StepIndex(directory, episodes, arrays)
