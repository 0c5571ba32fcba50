"""Does a dataset fit the run that wants to train on it? Checked before anything is loaded or trained.

A run names its suite, image size and observation mode; a dataset records its own in ``features.json`` (the
step shapes, the cameras) and in every episode's ``episode_metadata`` (``suite``, ``image_size``; see
``rlds.py``). Training a 64-px run on a 32-px dataset, or an Object run on Spatial demonstrations, would otherwise
train and then be evaluated on another size or suite without a word.
"""

from __future__ import annotations

import pathlib
from typing import Any

import tensorflow_datasets as tfds

from envs import SUITES, suite_cameras
from mee_jax.batch import CAMERA_KEYS
from mee_jax.data.layout import OURS, DatasetLayout
from mee_jax.data.rlds import first_episode_metadata, open_builder, step_feature


def describe_dataset(dataset_dir: str | pathlib.Path) -> dict[str, Any]:
    """What a run records of its dataset (JSON-serialisable), read from ``features.json`` and the first episode's
    metadata without decoding any step:

    * ``suite``: ``episode_metadata/suite``, or None where the dataset records none (an external RLDS dataset);
    * ``cameras``: the cameras stored (``["image", "wrist_image"]``; ``["image"]`` for Bridge's one camera;
      ``[]`` for a low-dim dataset), each as ``observation/<camera>``;
    * ``image_size``: the side of the square camera images (``episode_metadata/image_size``, else the declared
      shape of the first camera), 0 without cameras, None where unknown (undeclared or non-square sizes);
    * ``step_shapes``: the declared per-step shape of every step feature that has one (``{"action": [7], ...}``,
      None for an unknown dimension).
    """
    dataset_dir = pathlib.Path(dataset_dir)
    features = open_builder(dataset_dir).info.features
    metadata = first_episode_metadata(dataset_dir)
    steps = features["steps"].feature if "steps" in features else None
    step_shapes: dict[str, list] = {}

    def walk(feature: Any, prefix: str) -> None:
        if isinstance(feature, tfds.features.FeaturesDict):
            for key, sub in feature.items():
                walk(sub, f"{prefix}{key}/")
        elif isinstance(getattr(feature, "shape", None), tuple):
            step_shapes[prefix[:-1]] = list(feature.shape)

    walk(steps, "")
    cameras = [key for key in CAMERA_KEYS if step_feature(features, f"observation/{key}") is not None]
    image_size = None
    if not cameras:
        image_size = 0
    elif int(metadata.get("image_size") or 0):
        image_size = int(metadata["image_size"])
    else:
        shape = tuple(step_feature(features, f"observation/{cameras[0]}").shape)
        if len(shape) == 3 and shape[0] == shape[1] and shape[0] is not None:
            image_size = shape[0]
    suite = metadata.get("suite")
    return {"suite": suite, "cameras": cameras, "image_size": image_size, "step_shapes": step_shapes}


def check_dataset_matches(
    dataset_dir: str | pathlib.Path, *, suite: str, image_size: int, needs_cameras: bool,
    layout: DatasetLayout = OURS,
) -> None:
    """Raises ``ValueError`` naming the dataset directory, the field, the dataset's value and the run's value
    unless the dataset at ``dataset_dir`` (the directory holding ``dataset_info.json``) fits a run of ``suite``
    at ``image_size`` pixels whose observation does (``needs_cameras``) or does not use the cameras.

    * ``suite`` is compared with the first episode's ``episode_metadata/suite`` where that names one of the MJX
      suites; a dataset that records none (an external RLDS dataset) or another (a synthetic test dataset) is
      not compared.
    * With ``needs_cameras``, the dataset must have the suite's cameras (``envs.suite_cameras``: both for the
      LIBERO-style suites, ``image`` for Bridge; a low-dim dataset has none) of ``image_size`` x ``image_size``
      pixels (``episode_metadata/image_size``, else the shape in ``features.json``; not compared where neither
      tells). Without it the image size is not compared: a camera-less run reads no image.
    * An external ``layout`` (a LIBERO or Bridge release) names the cameras: with ``needs_cameras`` it must
      have the suite's, and their size is not compared, since the reader resizes them to ``image_size``.
    """
    where = f"dataset {pathlib.Path(dataset_dir)}"
    cameras = suite_cameras(suite)
    if layout.external:
        missing = [part for part in cameras if part not in layout.camera_keys]
        if needs_cameras and missing:
            raise ValueError(
                f"{where} has no {' or '.join(missing)} camera (dataset layout {layout.name!r}), but the run's "
                f"observation needs the cameras of suite {suite!r}, {', '.join(cameras)} (--observation rgb or "
                "rgb_low_dim); train a camera-less policy (--observation low_dim) on a dataset with an object "
                "state, or use a dataset with those cameras"
            )
        return
    dataset = describe_dataset(dataset_dir)
    if dataset["suite"] in SUITES and dataset["suite"] != suite:
        raise ValueError(f"{where} has suite {dataset['suite']!r}, but the run asks for --suite {suite}")
    if not needs_cameras:
        return
    missing = [f"steps/observation/{key}" for key in cameras if key not in dataset["cameras"]]
    if missing:
        kind = "no cameras (a low-dim dataset)" if not dataset["cameras"] else f"no {missing[0]!r} camera"
        raise ValueError(
            f"{where} has {kind}, but the run's observation needs cameras (--observation rgb or rgb_low_dim), "
            f"those of suite {suite!r}: {', '.join(cameras)}; train a camera-less policy (--observation low_dim) "
            "or use a dataset with those cameras"
        )
    if dataset["image_size"] is None:
        shape = dataset["step_shapes"][f"observation/{cameras[0]}"]
        if None not in shape[:2]:
            raise ValueError(f"{where} has images of shape {tuple(shape)}, but the run asks for --image-size "
                             f"{image_size} ({image_size}x{image_size})")
    elif dataset["image_size"] != image_size:
        raise ValueError(f"{where} has image_size {dataset['image_size']}, but the run asks for --image-size "
                         f"{image_size}")
