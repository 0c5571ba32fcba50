"""Where an RLDS dataset keeps what the batch contract needs: a key map from other datasets' layouts onto ours.

Our datasets use OpenVLA's LIBERO names (``steps/observation/{image, wrist_image, state}``) plus
``observation/object_state``, at the size the run trains at. Other RLDS releases name and size things
differently: the LIBERO release has 256-px images and no object state; Bridge (Open X-Embodiment) has
``observation/image_0`` (and more agent views), a 7-D state and no wrist camera. A :class:`DatasetLayout` says
which step key holds each camera (None: the dataset has none), the state and its size; the reader
(``rlds.read_episodes``) takes its keys from it and hands on episodes in the contract's terms:

* camera images resized (area averaging when shrinking) to the run's ``image_size``, which is also what
  evaluation renders, so a policy never sees two resolutions. Only external layouts resize: our own datasets
  are rendered at their run's size, and another size there stays an error (``checks.check_dataset_matches``).
* a state of fewer than the contract's ``STATE_DIM`` values zero-padded at the end (Bridge's 7 values: end
  effector position 3, rotation 3, gripper 1; the padded value has zero mean and the statistics' floor as
  its std, so it normalises to 0). A longer state is an error naming the key and both sizes.

A layout is named (``LAYOUTS``: ``mee_jax``, ``libero``, ``bridge``) or read from a JSON file holding its fields,
e.g. ``{"image": "observation/image_0", "wrist_image": null, "state": "observation/state", "state_dim": 7}``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from mee_jax.batch import STATE_DIM


class LayoutError(ValueError):
    """A layout that cannot be used: the message names the layout (or its file), the key and the value."""


@dataclasses.dataclass(frozen=True)
class DatasetLayout:
    """Which step key (``'/'``-separated, under ``steps/``) of an RLDS dataset holds each part of an observation.

    ``image``/``wrist_image``/``object_state``: the key, or None when the dataset has no such part.
    ``state``: the proprioception key, ``state_dim`` values per step (<= ``STATE_DIM``; fewer are zero-padded).
    ``external``: the dataset is not one of ours: every key it names must be present, and images are resized
    to the run's size. Ours (``external`` False) may lack the cameras (low-dim datasets) or the object state,
    and must already be at the run's size.
    """

    name: str
    image: str | None = "observation/image"
    wrist_image: str | None = "observation/wrist_image"
    state: str = "observation/state"
    state_dim: int = STATE_DIM
    object_state: str | None = "observation/object_state"
    external: bool = True

    def __post_init__(self):
        where = f"dataset layout {self.name!r}"
        for field in ("image", "wrist_image", "state", "object_state"):
            value = getattr(self, field)
            if value is None and field != "state":
                continue
            if not isinstance(value, str) or not value or value.startswith("/") or value.endswith("/"):
                raise LayoutError(f"{where}: key {field!r} must be a step key such as 'observation/image', "
                                  f"got {value!r}")
        state_dim = self.state_dim
        if not isinstance(state_dim, int) or isinstance(state_dim, bool) or not 1 <= state_dim <= STATE_DIM:
            raise LayoutError(f"{where}: key 'state_dim' must be an integer in 1..{STATE_DIM} (the batch "
                              f"contract's state size, mee_jax/batch.py), got {self.state_dim!r}")

    @property
    def camera_keys(self) -> dict[str, str]:
        """``{"image": step key, "wrist_image": step key}`` for the cameras the dataset has."""
        return {part: key for part, key in (("image", self.image), ("wrist_image", self.wrist_image)) if key}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Our own datasets (mee_jax.data.build): the LIBERO names plus the object state, at the run's size.
OURS = DatasetLayout("mee_jax", external=False)
LAYOUTS = {
    "mee_jax": OURS,
    # OpenVLA's LIBERO release (modified_libero_rlds): 256-px agent and wrist views, 8-D state.
    "libero": DatasetLayout("libero", object_state=None),
    # Bridge V2 in Open X-Embodiment: the first agent view, 7-D state, no wrist camera.
    "bridge": DatasetLayout("bridge", image="observation/image_0", wrist_image=None, state_dim=7,
                            object_state=None),
}


def resolve_layout(spec: str | DatasetLayout) -> DatasetLayout:
    """The layout ``spec`` names: one of ``LAYOUTS``, or a JSON file of :class:`DatasetLayout`'s fields
    (``name`` defaults to the file's path, ``external`` to true)."""
    if isinstance(spec, DatasetLayout):
        return spec
    if spec in LAYOUTS:
        return LAYOUTS[spec]
    path = pathlib.Path(spec)
    if path.suffix != ".json":
        raise LayoutError(f"dataset layout {spec!r}: expected one of {', '.join(LAYOUTS)} or a .json file")
    if not path.is_file():
        raise LayoutError(f"dataset layout {spec}: no such file")
    try:
        fields = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise LayoutError(f"dataset layout {spec}: not JSON ({error})") from None
    if not isinstance(fields, dict):
        raise LayoutError(f"dataset layout {spec}: expected a JSON object of layout fields")
    known = {field.name for field in dataclasses.fields(DatasetLayout)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise LayoutError(f"dataset layout {spec}: unknown keys {unknown}; the fields are {sorted(known)}")
    return DatasetLayout(**{"name": str(path), **fields})


def check_layout_name(spec: str) -> None:
    """Refuses, without reading any file, a layout that is neither a name of ``LAYOUTS`` nor a ``.json`` path."""
    if spec not in LAYOUTS and not str(spec).endswith(".json"):
        raise ValueError(f"dataset_layout must be one of {', '.join(LAYOUTS)} or a .json file; got {spec!r}")


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, size, size, 3) uint8. Shrinking averages the pixels each output pixel covers
    (Pillow's box filter, "area" resizing: 256 -> 128 averages 2x2 blocks, no aliasing and no blur beyond its
    footprint); enlarging is bilinear. A non-square image is stretched to the square."""
    if images.shape[1:3] == (size, size):
        return images
    from PIL import Image

    method = Image.BOX if min(images.shape[1:3]) >= size else Image.BILINEAR
    return np.stack([np.asarray(Image.fromarray(frame).resize((size, size), method)) for frame in images])


def pad_state(state: np.ndarray, *, where: str, key: str) -> np.ndarray:
    """(N, S) -> (N, STATE_DIM) float32: S < STATE_DIM is zero-padded at the end; S > STATE_DIM is an error
    naming ``where`` and ``key``."""
    size = state.shape[-1]
    if size > STATE_DIM:
        raise LayoutError(f"{where}: key {key!r} has {size} values per step, more than the {STATE_DIM} of the "
                          "batch contract (mee_jax/batch.py)")
    return np.pad(state.astype(np.float32), ((0, 0), (0, STATE_DIM - size)))
