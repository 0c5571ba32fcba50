"""Demonstration episodes as RLDS datasets in tensorflow-datasets: feature spec, writer and reader.

The step features use the names of OpenVLA's LIBERO RLDS (``steps/{observation/{image, wrist_image, state},
action, reward, discount, is_first, is_last, is_terminal, language_instruction}``), so their datasets and ours
read through one path. Our own datasets are written as ``array_record`` with ``Tensor`` features (images
zlib-compressed), which tensorflow-datasets writes and reads without TensorFlow. Reading an external dataset
stored as tfrecord (a real LIBERO or Bridge download) goes through ``as_dataset`` and needs TensorFlow
(``pip install 'mee-jax[rlds]'``).

On disk a dataset is the usual TFDS directory ``<root>/<name>/<version>/`` (``dataset_info.json``,
``features.json``, the ``.array_record`` shards); the normalisation statistics and the tokenizer are saved
beside them (see ``stats.py``, ``tokenizer.py``).
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

from mee_jax.batch import ACTION_DIM, STATE_DIM

# 1.1.0: ``observation/object_state``, optional cameras, ``episode_metadata/split``.
VERSION = "1.1.0"
F = tfds.features


class DatasetError(ValueError):
    """Bad data: the message names the dataset, the episode and the key."""


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstration with its N steps stacked along the first axis.

    ``metadata`` holds the episode-level fields; for our datasets those of ``METADATA_FEATURES`` (everything
    needed to replay the episode), for external datasets whatever they store. A camera or the object state is
    None when the dataset has none (low-dim datasets have no cameras; external datasets no object state).
    """

    image: np.ndarray | None  # uint8 (N, H, W, 3), agent view
    wrist_image: np.ndarray | None  # uint8 (N, H, W, 3)
    state: np.ndarray  # float32 (N, S), raw proprioception
    action: np.ndarray  # float32 (N, D), raw env actions
    reward: np.ndarray  # float32 (N,)
    instruction: str
    task_id: int
    metadata: dict[str, Any]
    object_state: np.ndarray | None = None  # float32 (N, O), raw object poses (see envs.Env.object_state_layout)

    @property
    def split(self) -> str:
        """``"train"`` or ``"validation"`` (held-out demonstrations); external datasets are all ``"train"``."""
        return str(self.metadata.get("split", "train"))

    @property
    def num_steps(self) -> int:
        return len(self.action)

    @property
    def episode_id(self) -> str:
        return str(self.metadata.get("episode_id", "?"))


def _vector(dtype) -> F.Tensor:
    return F.Tensor(shape=(None,), dtype=dtype, encoding=F.Encoding.BYTES)


# Episode-level fields of our datasets. Replaying an episode = resetting the env of ``suite`` at
# ``image_size`` to (initial_qpos, initial_qvel) (or regenerating it as
# ``env.initial_states(task_id, num_initial_states, seed)[initial_state_index]``) and applying the actions at
# the original step indices ``kept_step_indices`` (steps not listed were dropped as no-ops).
METADATA_FEATURES: dict[str, Any] = {
    "episode_id": F.Text(),
    "suite": F.Text(),
    "task_id": np.int32,
    "instruction": F.Text(),
    "seed": np.int64,
    "num_initial_states": np.int32,
    "initial_state_index": np.int32,
    "initial_qpos": _vector(np.float64),
    "initial_qvel": _vector(np.float64),
    "image_size": np.int32,  # 0: no cameras
    "split": F.Text(),  # "train" or "validation" (held out from training)
    "rollout_seed": np.int64,
    "expert_noise_scale": np.float32,
    "expert_timing_jitter": np.int32,
    "kept_step_indices": _vector(np.int32),
}

# Step keys the reader needs from any RLDS dataset ('/' separates nesting levels), and the ones it reads when
# present (a dataset may lack a camera, and only ours have the object state).
REQUIRED_STEP_KEYS = (
    "observation/state",
    "action",
    "reward",
    "language_instruction",
)
OPTIONAL_STEP_KEYS = ("observation/image", "observation/wrist_image", "observation/object_state")


def episode_features(
    image_size: int, object_state_dim: int, state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM
) -> F.FeaturesDict:
    """The TFDS feature spec of our datasets: square ``image_size`` images (none for ``image_size`` 0) and the
    ``object_state_dim`` object state."""
    observation = {
        "state": F.Tensor(shape=(state_dim,), dtype=np.float32),
        "object_state": F.Tensor(shape=(object_state_dim,), dtype=np.float32),
    }
    if image_size:
        for key in ("image", "wrist_image"):
            observation[key] = F.Tensor(shape=(image_size, image_size, 3), dtype=np.uint8, encoding=F.Encoding.ZLIB)
    return F.FeaturesDict(
        {
            "steps": F.Dataset(
                {
                    "observation": observation,
                    "action": F.Tensor(shape=(action_dim,), dtype=np.float32),
                    "reward": np.float32,
                    "discount": np.float32,
                    "is_first": np.bool_,
                    "is_last": np.bool_,
                    "is_terminal": np.bool_,
                    "language_instruction": F.Text(),
                }
            ),
            "episode_metadata": METADATA_FEATURES,
        }
    )


def validate_episode(
    episode: Episode,
    *,
    dataset: str,
    index: int,
    image_size: int | None = None,
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
) -> None:
    """Raises ``DatasetError`` naming ``dataset``, the episode and the key unless ``episode`` is well
    formed."""
    where = f"dataset {dataset!r}, episode {index} ({episode.episode_id!r})"
    n = episode.num_steps
    if n == 0:
        raise DatasetError(f"{where}: key 'steps' is empty")
    expected_image = (n, image_size, image_size, 3) if image_size else (n, None, None, 3)
    expected = {
        "observation/image": (episode.image, np.uint8, expected_image),
        "observation/wrist_image": (episode.wrist_image, np.uint8, expected_image),
        "observation/state": (episode.state, np.float32, (n, state_dim)),
        "observation/object_state": (episode.object_state, np.float32, (n, None)),
        "action": (episode.action, np.float32, (n, action_dim)),
        "reward": (episode.reward, np.float32, (n,)),
    }
    for key, (value, dtype, shape) in expected.items():
        if value is None and key in OPTIONAL_STEP_KEYS:
            continue
        value = np.asarray(value)
        if value.dtype != dtype:
            raise DatasetError(f"{where}: key {key!r} has dtype {value.dtype}, expected {np.dtype(dtype)}")
        if value.ndim != len(shape) or any(e is not None and e != s for e, s in zip(shape, value.shape)):
            shown = tuple("?" if e is None else e for e in shape)
            raise DatasetError(f"{where}: key {key!r} has shape {value.shape}, expected {shown}")
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            step, dim = np.argwhere(~np.isfinite(value.reshape(n, -1)))[0]
            raise DatasetError(
                f"{where}: key {key!r} has a non-finite value {value.reshape(n, -1)[step, dim]} "
                f"at step {step}, element {dim}"
            )
    if episode.image is not None and episode.wrist_image is not None and episode.image.shape != episode.wrist_image.shape:
        raise DatasetError(
            f"{where}: key 'observation/wrist_image' has shape {episode.wrist_image.shape}, "
            f"but 'observation/image' has {episode.image.shape}"
        )
    if not episode.instruction.strip():
        raise DatasetError(f"{where}: key 'language_instruction' is empty")


def _steps(episode: Episode) -> Iterator[dict[str, Any]]:
    """RLDS step dicts; every stored episode ended in success, so its last step is terminal."""
    last = episode.num_steps - 1
    cameras = {key: value for key, value in (("image", episode.image), ("wrist_image", episode.wrist_image))
               if value is not None}
    for t in range(episode.num_steps):
        yield {
            "observation": {
                **{key: value[t] for key, value in cameras.items()},
                "state": episode.state[t],
                "object_state": episode.object_state[t],
            },
            "action": episode.action[t],
            "reward": episode.reward[t],
            "discount": np.float32(1.0),
            "is_first": t == 0,
            "is_last": t == last,
            "is_terminal": t == last,
            "language_instruction": episode.instruction,
        }


class _EpisodeWriter(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """Writes a given stream of episodes (the builder CLI does the generating, this class only the
    storing)."""

    # A writer, not a dataset package: no checksum or metadata files sit next to this code. (Looking for them
    # would also import ``importlib_resources``, which the base install lacks.)
    code_path = None

    def __init__(self, *, name: str, image_size: int, object_state_dim: int, episodes: Iterable[Episode],
                 data_dir: pathlib.Path):
        self.name = name
        self.VERSION = tfds.core.Version(VERSION)
        self._image_size = image_size
        self._object_state_dim = object_state_dim
        self._episodes = episodes
        super().__init__(data_dir=str(data_dir), file_format="array_record")

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(
            builder=self,
            description="Scripted-expert demonstrations of the mee-jax MJX suites (successes only).",
            features=episode_features(self._image_size, self._object_state_dim),
            disable_shuffling=True,  # episodes stay in generation order: task by task, demo by demo
        )

    def _split_generators(self, dl_manager):
        del dl_manager
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        seen: set[str] = set()
        for index, episode in enumerate(self._episodes):
            validate_episode(episode, dataset=self.name, index=index, image_size=self._image_size or None)
            where = f"dataset {self.name!r}, episode {index} ({episode.episode_id!r})"
            if episode.object_state is None or episode.object_state.shape[1:] != (self._object_state_dim,):
                shape = None if episode.object_state is None else episode.object_state.shape
                raise DatasetError(f"{where}: key 'observation/object_state' has shape {shape}, expected "
                                   f"(N, {self._object_state_dim})")
            if (episode.image is None) != (self._image_size == 0):
                raise DatasetError(f"{where}: key 'observation/image' is {'missing' if episode.image is None else 'present'}"
                                   f" but the dataset's image_size is {self._image_size}")
            missing = sorted(set(METADATA_FEATURES) - set(episode.metadata))
            if missing:
                raise DatasetError(
                    f"dataset {self.name!r}, episode {index} ({episode.episode_id!r}): "
                    f"key 'episode_metadata' lacks {missing}"
                )
            if episode.episode_id in seen:
                raise DatasetError(
                    f"dataset {self.name!r}, episode {index}: repeated episode_id {episode.episode_id!r}"
                )
            seen.add(episode.episode_id)
            metadata = {key: episode.metadata[key] for key in METADATA_FEATURES}
            yield episode.episode_id, {"steps": list(_steps(episode)), "episode_metadata": metadata}


def write_dataset(
    episodes: Iterable[Episode], *, root: str | pathlib.Path, name: str, image_size: int, object_state_dim: int
) -> pathlib.Path:
    """Writes ``episodes`` (validated on the way) as the train split of ``root/name/VERSION``; returns that
    dir. ``image_size`` 0: the episodes have no cameras. (Held-out episodes are marked by
    ``episode_metadata/split``, not stored as a TFDS split, so one stream writes them in generation order.)

    Identical episodes give identical files (no timestamps, episode order kept).
    """
    root = pathlib.Path(root)
    dataset_dir = root / name / VERSION
    if dataset_dir.exists():
        raise FileExistsError(
            f"dataset {name!r} already exists at {dataset_dir}; remove it or choose another --out"
        )
    writer = _EpisodeWriter(name=name, image_size=image_size, object_state_dim=object_state_dim, episodes=episodes,
                            data_dir=root)
    writer.download_and_prepare()
    return dataset_dir


def _nested_get(tree: dict, key: str, where: str) -> Any:
    value = tree
    for part in key.split("/"):
        if not isinstance(value, dict) or part not in value:
            raise DatasetError(f"{where}: missing key {key!r}")
        value = value[part]
    return value


def _has_key(tree: dict, key: str) -> bool:
    for part in key.split("/"):
        if not isinstance(tree, dict) or part not in tree:
            return False
        tree = tree[part]
    return True


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _episode_from_example(example: dict, *, where: str) -> Episode:
    """Stacks the decoded steps of one RLDS example (from a data source or ``as_dataset``) into an
    ``Episode``."""
    steps = _nested_get(example, "steps", where)
    steps = list(steps)
    if not steps:
        raise DatasetError(f"{where}: key 'steps' is empty")
    columns = {key: [_nested_get(step, key, where) for step in steps] for key in REQUIRED_STEP_KEYS}
    optional = {key: np.stack([_nested_get(step, key, where) for step in steps])
                for key in OPTIONAL_STEP_KEYS if _has_key(steps[0], key)}
    metadata = {
        key: _text(value) if isinstance(value, bytes) else value
        for key, value in example.get("episode_metadata", {}).items()
    }
    instructions = {_text(text) for text in columns["language_instruction"]}
    if len(instructions) != 1:
        raise DatasetError(
            f"{where}: key 'language_instruction' changes within the episode: {sorted(instructions)}"
        )
    return Episode(
        image=optional.get("observation/image"),
        wrist_image=optional.get("observation/wrist_image"),
        object_state=optional.get("observation/object_state"),
        state=np.stack(columns["observation/state"]),
        action=np.stack(columns["action"]),
        reward=np.asarray(columns["reward"]),
        instruction=instructions.pop(),
        task_id=int(metadata.get("task_id", -1)),
        metadata=metadata,
    )


def _examples(builder: tfds.core.DatasetBuilder, split: str) -> Iterator[dict]:
    file_format = builder.info.file_format
    if file_format is not None and file_format.value == "array_record":
        yield from builder.as_data_source(split=split)
        return
    try:
        import tensorflow  # noqa: F401  (only for its presence: as_dataset needs it)
    except ImportError as error:
        raise ImportError(
            f"dataset {builder.info.full_name!r} is stored as {file_format.value if file_format else '?'}, "
            "which tensorflow-datasets reads only with TensorFlow: pip install 'mee-jax[rlds]'"
        ) from error
    yield from tfds.as_numpy(builder.as_dataset(split=split))


def read_episodes(dataset_dir: str | pathlib.Path, split: str = "train") -> list[Episode]:
    """All episodes of an RLDS dataset directory (the one holding ``dataset_info.json``), validated.

    Works for our datasets and for external RLDS datasets with the LIBERO feature names. Where the metadata
    has no ``task_id`` (external datasets), tasks are numbered by their sorted distinct instructions.
    """
    dataset_dir = pathlib.Path(dataset_dir)
    if not (dataset_dir / "dataset_info.json").exists():
        raise FileNotFoundError(f"{dataset_dir} is not a TFDS dataset directory (no dataset_info.json)")
    builder = tfds.builder_from_directory(str(dataset_dir))
    name = builder.info.full_name
    episodes = []
    for index, example in enumerate(_examples(builder, split)):
        where = f"dataset {name!r}, episode {index}"
        episode = _episode_from_example(example, where=where)
        validate_episode(episode, dataset=name, index=index)
        episodes.append(episode)
    if not episodes:
        raise DatasetError(f"dataset {name!r}: split {split!r} has no episodes")
    if any(episode.task_id < 0 for episode in episodes):
        task_of = {text: i for i, text in enumerate(sorted({episode.instruction for episode in episodes}))}
        episodes = [dataclasses.replace(e, task_id=task_of[e.instruction]) for e in episodes]
    return episodes
