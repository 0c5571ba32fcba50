"""Demonstration episodes as RLDS datasets in tensorflow-datasets: feature spec, writer and reader.

The step features use the names of OpenVLA's LIBERO RLDS (``steps/{observation/{image, wrist_image, state},
action, reward, discount, is_first, is_last, is_terminal, language_instruction}``), so their datasets and ours
read through one path. Our own datasets are written as ``array_record`` with ``Tensor`` features (images
zlib-compressed), which tensorflow-datasets writes and reads without TensorFlow. Reading an external dataset
stored as tfrecord (a real LIBERO or Bridge download) goes through ``as_dataset`` and needs TensorFlow
(``pip install 'mee-jax[rlds]'``); a :class:`mee_jax.data.layout.DatasetLayout` says where such a dataset keeps
its cameras and state, and its images are resized to the run's size as they are read.

On disk a dataset is the usual TFDS directory ``<root>/<name>/<version>/`` (``dataset_info.json``,
``features.json``, the ``.array_record`` shards); the normalisation statistics and the tokenizer are saved
beside them (see ``stats.py``, ``tokenizer.py``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import zlib
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

from mee_jax.batch import ACTION_DIM, CAMERA_KEYS, STATE_DIM
from mee_jax.data.layout import OURS, DatasetLayout, pad_state, resize_images

# 1.1.0: ``observation/object_state``, optional cameras, ``episode_metadata/split``.
VERSION = "1.1.0"
F = tfds.features


class DatasetError(ValueError):
    """Bad data: the message names the dataset, the episode and the key."""


class DatasetFileError(DatasetError, OSError):
    """A dataset file that cannot be read (truncated or corrupt): a one-line message naming the file."""


def open_builder(dataset_dir: str | pathlib.Path) -> tfds.core.DatasetBuilder:
    """The TFDS builder of a dataset directory; a missing ``dataset_info.json`` is a ``FileNotFoundError`` and an
    unreadable one a :class:`DatasetFileError`, each naming the file (TFDS itself answered a corrupted one with
    a 53-line protobuf traceback naming none)."""
    info_path = pathlib.Path(dataset_dir) / "dataset_info.json"
    if not info_path.exists():
        raise FileNotFoundError(f"{dataset_dir} is not a TFDS dataset directory (no dataset_info.json)")
    from google.protobuf import json_format

    try:
        json.loads(info_path.read_text())
        return tfds.builder_from_directory(str(dataset_dir))
    except (ValueError, KeyError, TypeError, json_format.Error) as error:  # not JSON, not TFDS's schema
        detail = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise DatasetFileError(f"{info_path}: not a readable dataset_info.json ({detail[:200]})") from error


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
    "physics": F.Text(),  # the engine that generated it: "mjx" or "c" (envs.physics); "synthetic": none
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
    image_size: int, object_state_dim: int, state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM,
    cameras: tuple[str, ...] = CAMERA_KEYS,
) -> F.FeaturesDict:
    """The TFDS feature spec of our datasets: square ``image_size`` images of ``cameras`` (the suite's, of
    ``CAMERA_KEYS``; none for ``image_size`` 0) and the ``object_state_dim`` object state."""
    observation = {
        "state": F.Tensor(shape=(state_dim,), dtype=np.float32),
        "object_state": F.Tensor(shape=(object_state_dim,), dtype=np.float32),
    }
    if image_size:
        for key in cameras:
            observation[key] = F.Tensor(shape=(image_size, image_size, 3), dtype=np.uint8, encoding=F.Encoding.ZLIB)
    return F.FeaturesDict({"steps": F.Dataset(rlds_step_features(observation, action_dim)),
                           "episode_metadata": METADATA_FEATURES})


def rlds_step_features(observation: dict, action_dim: int) -> dict:
    """The features of one RLDS step around ``observation``'s (the RLDS step keys, as LIBERO's and Bridge's
    releases and ours store them): the action, reward, discount, the three episode flags and the instruction."""
    return {
        "observation": observation,
        "action": F.Tensor(shape=(action_dim,), dtype=np.float32),
        "reward": np.float32,
        "discount": np.float32,
        "is_first": np.bool_,
        "is_last": np.bool_,
        "is_terminal": np.bool_,
        "language_instruction": F.Text(),
    }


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

    def __init__(self, *, name: str, image_size: int, object_state_dim: int, cameras: tuple[str, ...],
                 episodes: Iterable[Episode], data_dir: pathlib.Path):
        self.name = name
        self.VERSION = tfds.core.Version(VERSION)
        self._image_size = image_size
        self._object_state_dim = object_state_dim
        self._cameras = cameras if image_size else ()
        self._episodes = episodes
        super().__init__(data_dir=str(data_dir), file_format="array_record")

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(
            builder=self,
            description="Scripted-expert demonstrations of the mee-jax MJX suites (successes only).",
            features=episode_features(self._image_size, self._object_state_dim, cameras=self._cameras),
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
            for key in CAMERA_KEYS:
                if (getattr(episode, key) is None) == (key in self._cameras):
                    state = "missing" if key in self._cameras else "present"
                    raise DatasetError(f"{where}: key 'observation/{key}' is {state} but the dataset's cameras are "
                                       f"{list(self._cameras)} (image_size {self._image_size})")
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
    episodes: Iterable[Episode], *, root: str | pathlib.Path, name: str, image_size: int, object_state_dim: int,
    cameras: tuple[str, ...] = CAMERA_KEYS,
) -> pathlib.Path:
    """Writes ``episodes`` (validated on the way) as the train split of ``root/name/VERSION``; returns that
    dir. The episodes have the images of ``cameras`` (``("image",)``: Bridge's one camera); ``image_size`` 0:
    they have no cameras. (Held-out episodes are marked by
    ``episode_metadata/split``, not stored as a TFDS split, so one stream writes them in generation order.)

    Identical episodes give identical files (no timestamps, episode order kept).
    """
    root = pathlib.Path(root)
    dataset_dir = root / name / VERSION
    if dataset_dir.exists():
        raise FileExistsError(
            f"dataset {name!r} already exists at {dataset_dir}; remove that directory to write it again"
        )
    writer = _EpisodeWriter(name=name, image_size=image_size, object_state_dim=object_state_dim, cameras=cameras,
                            episodes=episodes, data_dir=root)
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


def _episode_from_example(example: dict, *, where: str, layout: DatasetLayout = OURS,
                          image_size: int | None = None) -> Episode:
    """Stacks the decoded steps of one RLDS example (from a data source or ``as_dataset``) into an
    ``Episode``, taking the cameras, state and object state from ``layout``'s keys. For an external layout
    every key it names must be present, the state is zero-padded to ``STATE_DIM`` and the images are resized
    to ``image_size`` (None: kept)."""
    steps = _nested_get(example, "steps", where)
    steps = list(steps)
    if not steps:
        raise DatasetError(f"{where}: key 'steps' is empty")
    ours = {"observation/state": layout.state, "observation/image": layout.image,
            "observation/wrist_image": layout.wrist_image, "observation/object_state": layout.object_state}
    columns = {key: [_nested_get(step, ours.get(key, key), where) for step in steps] for key in REQUIRED_STEP_KEYS}
    optional = {key: np.stack([_nested_get(step, ours[key], where) for step in steps])
                for key in OPTIONAL_STEP_KEYS
                if ours[key] is not None and (layout.external or _has_key(steps[0], ours[key]))}
    if layout.external:
        state = np.stack(columns["observation/state"])
        if state.ndim != 2 or state.shape[1] != layout.state_dim:
            raise DatasetError(f"{where}: key {layout.state!r} has per-step shape {state.shape[1:]}, but dataset "
                               f"layout {layout.name!r} says state_dim {layout.state_dim}")
        columns["observation/state"] = pad_state(state, where=where, key=layout.state)
        if image_size is not None:
            for key in CAMERA_STEP_KEYS:
                if key in optional:
                    optional[key] = resize_images(np.asarray(optional[key], np.uint8), image_size)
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


# The per-step keys whose shape the batch contract (``mee_jax/batch.py``) fixes, whatever the dataset.
CONTRACT_STEP_SHAPES = {"observation/state": (STATE_DIM,), "action": (ACTION_DIM,)}
CAMERA_STEP_KEYS = ("observation/image", "observation/wrist_image")


def step_tensor_features(features: F.FeaturesDict) -> dict[str, F.Tensor]:
    """The plain ``Tensor`` features of one step as ``features.json`` declares them, by flat key
    (``"observation/image"``); texts, images and other connectors are left out."""
    flat: dict[str, F.Tensor] = {}

    def walk(feature: Any, prefix: str) -> None:
        if isinstance(feature, F.FeaturesDict):
            for key, sub in feature.items():
                walk(sub, f"{prefix}{key}/")
        elif type(feature) is F.Tensor:
            flat[prefix[:-1]] = feature

    steps = features["steps"] if "steps" in features else None  # noqa: SIM401  (FeaturesDict has no .get)
    if isinstance(steps, F.Dataset):
        walk(steps.feature, "")
    return flat


def check_declared_shapes(features: F.FeaturesDict, *, dataset: str, layout: DatasetLayout = OURS) -> None:
    """Raises ``DatasetError`` naming ``dataset``, the feature and both shapes unless the step shapes declared
    in ``features.json`` fit the batch contract (state and action sizes; cameras ``(H, W, 3)``, both alike).
    For an external ``layout``, every key it names must be declared, the state with ``layout.state_dim``
    values, and the cameras may differ in size (each is resized to the run's).

    Checked before decoding, so that an edited ``features.json`` is named instead of failing deep in TFDS.
    """
    if layout.external:
        _check_layout_keys(features, dataset=dataset, layout=layout)
        return
    tensors = step_tensor_features(features)
    for key, expected in CONTRACT_STEP_SHAPES.items():
        if key in tensors and tuple(tensors[key].shape) != expected:
            raise DatasetError(
                f"dataset {dataset!r}: features.json declares 'steps/{key}' with shape {tuple(tensors[key].shape)}, "
                f"but the batch contract (mee_jax/batch.py) has {expected}"
            )
    cameras = {key: tuple(tensors[key].shape) for key in CAMERA_STEP_KEYS if key in tensors}
    for key, shape in cameras.items():
        if len(shape) != 3 or shape[-1] != 3:
            raise DatasetError(
                f"dataset {dataset!r}: features.json declares 'steps/{key}' with shape {shape}, "
                "but the batch contract (mee_jax/batch.py) has (H, W, 3)"
            )
    if len(set(cameras.values())) > 1:
        raise DatasetError(
            f"dataset {dataset!r}: features.json declares 'steps/observation/image' with shape "
            f"{cameras['observation/image']} but 'steps/observation/wrist_image' with {cameras['observation/wrist_image']}"
        )


def _check_layout_keys(features: F.FeaturesDict, *, dataset: str, layout: DatasetLayout) -> None:
    """The external-layout half of :func:`check_declared_shapes`."""
    named = {"state": layout.state, "action": "action", **layout.camera_keys, "object_state": layout.object_state}
    for part, key in named.items():
        if key is None:
            continue
        feature = step_feature(features, key)
        if feature is None:
            raise DatasetError(f"dataset {dataset!r}: dataset layout {layout.name!r} reads its {part} from "
                               f"'steps/{key}', which features.json does not declare")
        shape = tuple(getattr(feature, "shape", ()) or ())
        expected = {"state": (layout.state_dim,), "action": (ACTION_DIM,)}.get(part)
        if expected is not None and shape != expected:
            raise DatasetError(f"dataset {dataset!r}: features.json declares 'steps/{key}' with shape {shape}, "
                               f"but dataset layout {layout.name!r} expects {expected}")
        if part in ("image", "wrist_image") and (len(shape) != 3 or shape[-1] != 3):
            raise DatasetError(f"dataset {dataset!r}: features.json declares 'steps/{key}' with shape {shape}, "
                               "but a camera must be (H, W, 3)")


def _proto_values(feature: Any) -> Any:
    """The value list of one ``tf.train.Feature``."""
    kind = feature.WhichOneof("kind")
    return getattr(feature, kind).value if kind else []


def check_stored_sizes(record: bytes, features: F.FeaturesDict, *, where: str) -> None:
    """Raises ``DatasetError`` naming ``where`` (the dataset and episode), the feature, the declared shape and
    the stored one unless the serialised episode ``record`` holds, for each fixed-shape step tensor, exactly as
    many values per step as ``features.json`` declares; camera shapes must also be the square of the episode's
    ``episode_metadata/image_size`` where it has one.

    Without this, a declared shape with the right number of values (16x64 for 32x32 images) decodes into
    scrambled data, and a wrong one fails inside TFDS with a bare reshape message.
    """
    from tensorflow_datasets.proto import tf_example_pb2

    stored = tf_example_pb2.Example.FromString(record).features.feature
    if "steps/language_instruction" not in stored:
        return  # not an RLDS episode we can count steps in; the reader names the missing key
    num_steps = len(_proto_values(stored["steps/language_instruction"]))
    image_size = None
    if "episode_metadata/image_size" in stored:
        image_size = int(_proto_values(stored["episode_metadata/image_size"])[0]) or None
    for key, tensor in sorted(step_tensor_features(features).items()):  # a fixed order: one error for one file
        shape = tuple(tensor.shape)
        if f"steps/{key}" not in stored or any(d is None for d in shape):
            continue
        size = math.prod(shape)
        values = _proto_values(stored[f"steps/{key}"])
        if tensor._encoding == F.Encoding.NONE:  # all steps' values in one flat list
            stored_size = len(values) // num_steps if num_steps and len(values) % num_steps == 0 else None
            found = f"{len(values)} values for its {num_steps} steps" + (
                f" ({stored_size} per step)" if stored_size is not None else "")
        elif len(values) != num_steps:  # one (compressed) blob per step
            stored_size, found = None, f"{len(values)} blobs for its {num_steps} steps"
        else:  # the first step's blob stands for all (the decoder checks the others)
            blob = zlib.decompress(values[0]) if tensor._encoding == F.Encoding.ZLIB else values[0]
            stored_size = len(blob) // np.dtype(tensor.np_dtype).itemsize
            found = f"{stored_size} values per step"
        if stored_size != size:
            raise DatasetError(
                f"{where}: features.json declares 'steps/{key}' with shape {shape} ({size} values per step), "
                f"but the episode stores {found}"
            )
        if key in CAMERA_STEP_KEYS and image_size is not None and shape != (image_size, image_size, 3):
            raise DatasetError(
                f"{where}: features.json declares 'steps/{key}' with shape {shape}, but the episode's "
                f"episode_metadata/image_size is {image_size}: {(image_size, image_size, 3)}"
            )


def step_feature(features: F.FeaturesDict, key: str) -> Any:
    """The feature of step key ``key`` (``"observation/image"``) as ``features.json`` declares it, of any
    type (a ``Tensor``, an ``Image``...), or None when the dataset has no such key."""
    feature = features
    for part in ("steps", *key.split("/")):
        if isinstance(feature, F.Dataset):
            feature = feature.feature
        if not isinstance(feature, F.FeaturesDict) or part not in feature:
            return None
        feature = feature[part]
    return feature


def first_episode_metadata(dataset_dir: str | pathlib.Path) -> dict[str, Any]:
    """The scalar ``episode_metadata`` fields of the dataset's first episode (texts as ``str``, numbers as
    ``int``/``float``), read from its serialised record without decoding a step, so it costs one record even
    for a large dataset. ``{}`` when the dataset is not stored as ``array_record`` or has no episodes."""
    from tensorflow_datasets.proto import tf_example_pb2

    builder = open_builder(dataset_dir)
    file_format = builder.info.file_format
    if file_format is None or file_format.value != "array_record" or "train" not in builder.info.splits:
        return {}
    paths = builder.info.splits["train"].filepaths
    records = _read_records(pathlib.Path(str(paths[0])), first_only=True) if paths else []
    features = builder.info.features
    declared = features["episode_metadata"] if "episode_metadata" in features else {}  # noqa: SIM401  (no .get)
    if not records or not isinstance(declared, F.FeaturesDict):
        return {}
    stored = tf_example_pb2.Example.FromString(records[0]).features.feature
    metadata = {}
    for key, feature in declared.items():
        scalar = isinstance(feature, F.Text) or (type(feature) is F.Tensor and tuple(feature.shape) == ())
        values = _proto_values(stored[f"episode_metadata/{key}"]) if f"episode_metadata/{key}" in stored else []
        if scalar and len(values) == 1:
            metadata[key] = values[0].decode("utf-8", "replace") if isinstance(values[0], bytes) else values[0]
    return metadata


def _read_records(path: pathlib.Path, first_only: bool = False) -> list[bytes]:
    """Every record of one ``array_record`` shard (or only its first); a missing, truncated or corrupt file is a
    ``DatasetFileError`` whose one-line message names it."""
    from array_record.python import array_record_module

    if not path.exists():
        raise DatasetFileError(f"{path}: missing array_record file of the dataset (deleted? rebuild the dataset)")
    try:
        reader = array_record_module.ArrayRecordReader(str(path))
        try:
            if first_only:
                return list(reader.read([0])) if reader.num_records() else []
            return list(reader.read_all())
        finally:
            reader.close()
    except RuntimeError as error:  # riegeli's message: "Failed to read RiegeliPostscript", "hash mismatch", ...
        reason = " ".join(str(error).split())
        raise DatasetFileError(
            f"{path}: unreadable array_record file, truncated or corrupt (rebuild the dataset): {reason}"
        ) from None


def decode_record(record: bytes, features: F.FeaturesDict, *, where: str) -> dict:
    """The decoded example of one serialised ``array_record`` episode, first checked against the declared
    feature shapes (``check_stored_sizes``); errors name ``where`` (the dataset and episode)."""
    check_stored_sizes(record, features, where=where)
    try:
        return features.deserialize_example_np(record)
    except ValueError as error:  # a shape mismatch check_stored_sizes could not see
        raise DatasetError(f"{where}: cannot decode the episode: {' '.join(str(error).split())}") from None


def episode_from_record(record: bytes, features: F.FeaturesDict, *, dataset: str, index: int,
                        layout: DatasetLayout = OURS, image_size: int | None = None) -> Episode:
    """Episode ``index`` of ``dataset`` from its serialised record, decoded and validated as
    :func:`read_episodes` does (its ``task_id`` is the stored one: -1 where the metadata has none)."""
    where = f"dataset {dataset!r}, episode {index}"
    example = decode_record(record, features, where=where)
    episode = _episode_from_example(example, where=where, layout=layout, image_size=image_size)
    validate_episode(episode, dataset=dataset, index=index)
    return episode


def open_shards(dataset_dir: str | pathlib.Path, split: str = "train") -> tuple[tfds.core.DatasetBuilder, list]:
    """The TFDS builder of an ``array_record`` dataset directory and one random-access
    ``ArrayRecordReader`` per shard of ``split``, in episode order (the caller closes them). A dataset stored
    otherwise (tfrecord), a missing split or an unreadable shard is a ``DatasetError`` naming it."""
    from array_record.python import array_record_module

    dataset_dir = pathlib.Path(dataset_dir)
    builder = open_builder(dataset_dir)
    file_format = builder.info.file_format
    if file_format is None or file_format.value != "array_record":
        raise DatasetError(f"dataset {str(dataset_dir)!r} is stored as {file_format.value if file_format else '?'}, "
                           "not array_record: it cannot be read by record index (use --data-source memory)")
    if split not in builder.info.splits:
        raise DatasetError(f"dataset {str(dataset_dir)!r} has no split {split!r}")
    readers = []
    for path in builder.info.splits[split].filepaths:
        path = pathlib.Path(str(path))
        if not path.exists():
            raise DatasetFileError(f"{path}: missing array_record file of the dataset (deleted? rebuild the dataset)")
        try:
            # Random access: no readahead (the default reads ahead for a sequential scan).
            readers.append(array_record_module.ArrayRecordReader(str(path), "readahead_buffer_size:0"))
        except RuntimeError as error:
            raise DatasetFileError(f"{path}: unreadable array_record file, truncated or corrupt (rebuild the "
                                   f"dataset): {' '.join(str(error).split())}") from None
    return builder, readers


def _examples(builder: tfds.core.DatasetBuilder, split: str) -> Iterator[dict]:
    """The decoded examples of ``split``; for ``array_record`` datasets each is checked against the declared
    feature shapes (``check_stored_sizes``) before TFDS decodes it."""
    file_format = builder.info.file_format
    name = builder.info.full_name
    if file_format is not None and file_format.value == "array_record":
        features = builder.info.features
        index = 0
        for path in builder.info.splits[split].filepaths:
            for record in _read_records(pathlib.Path(str(path))):
                yield decode_record(record, features, where=f"dataset {name!r}, episode {index}")
                index += 1
        return
    try:
        import tensorflow  # noqa: F401  (only for its presence: as_dataset needs it)
    except ImportError as error:
        raise ImportError(
            f"dataset {builder.info.full_name!r} is stored as {file_format.value if file_format else '?'}, "
            "which tensorflow-datasets reads only with TensorFlow: pip install 'mee-jax[rlds]'"
        ) from error
    yield from tfds.as_numpy(builder.as_dataset(split=split))


def read_episodes(dataset_dir: str | pathlib.Path, split: str = "train", *, layout: DatasetLayout = OURS,
                  image_size: int | None = None) -> list[Episode]:
    """All episodes of an RLDS dataset directory (the one holding ``dataset_info.json``), validated.

    Works for our datasets and for external RLDS datasets: with the LIBERO feature names as they are, with
    other names through ``layout`` (``mee_jax.data.layout``), whose images are then resized to ``image_size``
    as each episode is read (None: kept) and whose state is zero-padded to the contract's size. Where the
    metadata has no ``task_id`` (external datasets), tasks are numbered by their sorted distinct instructions.
    """
    dataset_dir = pathlib.Path(dataset_dir)
    builder = open_builder(dataset_dir)
    name = builder.info.full_name
    check_declared_shapes(builder.info.features, dataset=name, layout=layout)
    episodes = []
    for index, example in enumerate(_examples(builder, split)):
        where = f"dataset {name!r}, episode {index}"
        episode = _episode_from_example(example, where=where, layout=layout, image_size=image_size)
        validate_episode(episode, dataset=name, index=index)
        episodes.append(episode)
    if not episodes:
        raise DatasetError(f"dataset {name!r}: split {split!r} has no episodes")
    if any(episode.task_id < 0 for episode in episodes):
        task_of = {text: i for i, text in enumerate(sorted({episode.instruction for episode in episodes}))}
        episodes = [dataclasses.replace(e, task_id=task_of[e.instruction]) for e in episodes]
    return episodes
