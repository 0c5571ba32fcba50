"""Does a dataset fit the run that wants to train on it? Checked before anything is loaded or trained.

A run names its suite, image size and observation mode; a dataset records its own in ``features.json`` (the
camera shapes) and in every episode's ``episode_metadata`` (``suite``, ``image_size``; see ``rlds.py``). Training a
64-px run on a 32-px dataset, or an Object run on Spatial demonstrations, would otherwise train and then be
evaluated on another size or suite without a word.
"""

from __future__ import annotations

import pathlib

import tensorflow_datasets as tfds

from mee_jax.data.rlds import CAMERA_STEP_KEYS, first_episode_metadata, step_feature


def check_dataset_matches(
    dataset_dir: str | pathlib.Path, *, suite: str, image_size: int, needs_cameras: bool
) -> None:
    """Raises ``ValueError`` naming the dataset directory, the field, the dataset's value and the run's value
    unless the dataset at ``dataset_dir`` (the directory holding ``dataset_info.json``) fits a run of ``suite``
    at ``image_size`` pixels whose observation does (``needs_cameras``) or does not use the cameras.

    * ``suite`` is compared with the first episode's ``episode_metadata/suite``; a dataset that records none
      (an external RLDS dataset) is not compared.
    * With ``needs_cameras``, the dataset must have both cameras (a low-dim dataset has none) of
      ``image_size`` x ``image_size`` pixels (``episode_metadata/image_size``, else the shape in
      ``features.json``; not compared where neither says). Without it the image size is not compared: a camera-less run reads no image.
    """
    dataset_dir = pathlib.Path(dataset_dir)
    if not (dataset_dir / "dataset_info.json").exists():
        raise FileNotFoundError(f"{dataset_dir} is not a TFDS dataset directory (no dataset_info.json)")
    features = tfds.builder_from_directory(str(dataset_dir)).info.features
    metadata = first_episode_metadata(dataset_dir)
    where = f"dataset {dataset_dir}"
    stored_suite = metadata.get("suite")
    if stored_suite is not None and stored_suite != suite:
        raise ValueError(f"{where} has suite {stored_suite!r}, but the run asks for --suite {suite}")
    if not needs_cameras:
        return
    shapes = {key: step_feature(features, key) for key in CAMERA_STEP_KEYS}
    missing = [f"steps/{key}" for key, feature in shapes.items() if feature is None]
    if missing:
        kind = "no cameras (a low-dim dataset)" if len(missing) == len(shapes) else f"no {missing[0]!r} camera"
        raise ValueError(
            f"{where} has {kind}, but the run's observation needs cameras (--observation rgb or rgb_low_dim); "
            "train a camera-less policy (--observation low_dim) or use a dataset with cameras"
        )
    shape = tuple(shapes["observation/image"].shape)
    stored_size = int(metadata.get("image_size") or 0) or None
    if stored_size is None and None in shape[:2]:
        return  # sizes not declared (an external dataset of varying sizes): nothing to compare before reading
    if stored_size is None and len(shape) == 3 and shape[0] == shape[1]:
        stored_size = shape[0]
    if stored_size is None:
        raise ValueError(f"{where} has images of shape {shape}, but the run asks for --image-size {image_size} "
                         f"({image_size}x{image_size})")
    if stored_size != image_size:
        raise ValueError(f"{where} has image_size {stored_size}, but the run asks for --image-size {image_size}")
