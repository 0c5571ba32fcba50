"""Normalisation statistics of proprioception and actions, computed once over a training dataset.

* State (proprioception) and object state: z-score per dimension, ``(s - mean) / max(std, std_floor)`` (the
  floor keeps a dimension that is constant in the demonstrations, e.g. a fixed orientation, from blowing up small
  deviations at evaluation).
* Actions: OpenVLA's ``BOUNDS_Q99`` scheme: the per-dimension 1st and 99th percentiles map to -1 and 1. Unlike
  OpenVLA the result is *not clipped* to [-1, 1]: the map stays exactly invertible (``unnormalize_actions``
  is what evaluation uses), and the outliers of the noisy-action regimes stay the outliers the experiment is
  about instead of being capped at the percentile bounds. A dimension whose values are all exactly -1 or +1
  (the gripper command) is passed through unchanged, and a dimension whose half-range is below 0.1 (a tenth of
  the action range) gets 0.1 instead. That floor matters: the experts keep the hand pointing down, so their roll
  and pitch commands are tiny corrections (half-range ~0.01); divided by their own range they would become the
  largest targets of the loss, and the policy would spend its capacity on that noise (seen in the held-out
  error per dimension, ``mee_jax.training.validation``).

Statistics are computed on the full clean training dataset and shared by every data regime of it, so runs that
differ in regime see the same normalisation. They are saved as JSON next to the dataset and into checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Sequence

import numpy as np

from mee_jax.data.cache import write_json_atomically

STATS_FILENAME = "normalization.json"


@dataclasses.dataclass(frozen=True)
class NormalizationStats:
    """Per-dimension statistics; every array is float32 of shape ``(S,)`` (state) or ``(D,)`` (actions)."""

    state_mean: np.ndarray
    state_std: np.ndarray  # already floored
    action_center: np.ndarray  # (q01 + q99) / 2, or 0 for passthrough dimensions
    action_half_range: np.ndarray  # (q99 - q01) / 2 floored, or 1 for passthrough dimensions
    action_q01: np.ndarray
    action_q99: np.ndarray
    action_passthrough: np.ndarray  # bool (D,): dimensions already in {-1, +1}, left unchanged
    object_state_mean: np.ndarray | None = None  # (O,); None for datasets without object state
    object_state_std: np.ndarray | None = None  # (O,), already floored

    def to_dict(self) -> dict:
        return {field.name: getattr(self, field.name).tolist() for field in dataclasses.fields(self)
                if getattr(self, field.name) is not None}

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "normalisation statistics") -> NormalizationStats:
        """The statistics of ``data`` (as ``to_dict`` writes them), validated (``validate``); errors name
        ``source`` (the file) and the key."""
        optional = ("object_state_mean", "object_state_std")
        if not isinstance(data, dict):
            raise ValueError(  # noqa: TRY004  (a malformed file, like the errors below: callers catch ValueError)
                f"{source}: expected a JSON object of statistics, got {type(data).__name__}")
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in data and f.name not in optional]
        if missing:
            raise ValueError(f"{source}: normalisation statistics lack the keys {missing}")
        arrays = {}
        for field in dataclasses.fields(cls):
            if field.name not in data:
                continue
            try:
                value = np.asarray(data[field.name], np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{source}: key {field.name!r} is not a vector of numbers") from None
            if value.ndim != 1:
                raise ValueError(f"{source}: key {field.name!r} must be a vector, got shape {value.shape}")
            if field.name == "action_passthrough":
                if not np.all((value == 0) | (value == 1)):
                    raise ValueError(f"{source}: key 'action_passthrough' must hold booleans, got {value.tolist()}")
                arrays[field.name] = value.astype(bool)
            else:
                arrays[field.name] = value.astype(np.float32)
        stats = cls(**arrays)
        stats.validate(source=source)
        return stats

    def validate(self, *, source: str = "normalisation statistics") -> None:
        """Raises ``ValueError`` naming ``source`` and the key unless every value is finite, every divisor
        (``state_std``, ``object_state_std``, ``action_half_range``) is > 0, and the vectors of one quantity
        have one length. (A NaN here would train NaN parameters without a word.)"""
        for name, value in self._vectors().items():
            if value.dtype != bool and not np.all(np.isfinite(value)):
                index = int(np.flatnonzero(~np.isfinite(value))[0])
                raise ValueError(f"{source}: key {name!r} has a non-finite value {value[index]} at index {index}")
        for name in ("state_std", "object_state_std", "action_half_range"):
            value = getattr(self, name)
            if value is not None and not np.all(value > 0):
                index = int(np.flatnonzero(~(value > 0))[0])
                raise ValueError(f"{source}: key {name!r} has {value[index]} at index {index}; it divides, so it "
                                 "must be > 0")
        for group in _GROUPS.values():
            lengths = {name: len(getattr(self, name)) for name in group if getattr(self, name) is not None}
            if len(set(lengths.values())) > 1:
                raise ValueError(f"{source}: keys of one quantity have different lengths: {lengths}")
        if (self.object_state_mean is None) != (self.object_state_std is None):
            raise ValueError(f"{source}: keys 'object_state_mean' and 'object_state_std' come together")

    def check_sizes(
        self,
        *,
        state_dim: int,
        action_dim: int,
        object_state_dim: int | None = None,
        source: str = "normalisation statistics",
        dataset: str = "the dataset",
    ) -> None:
        """Raises ``ValueError`` naming ``source``, the key and both lengths unless the vectors fit the
        dataset's feature sizes (``object_state_dim`` None: not compared)."""
        expected = {"state": (state_dim, "observation/state"), "action": (action_dim, "action"),
                    "object_state": (object_state_dim, "observation/object_state")}
        for quantity, names in _GROUPS.items():
            size, feature = expected[quantity]
            for name in names:
                value = getattr(self, name)
                if size is not None and value is not None and len(value) != size:
                    raise ValueError(f"{source}: key {name!r} has {len(value)} values, but {dataset}'s {feature!r} "
                                     f"has {size}")

    def _vectors(self) -> dict[str, np.ndarray]:
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)
                if getattr(self, field.name) is not None}

    def save(self, path: str | pathlib.Path) -> None:
        """Writes the JSON file atomically (a temporary file renamed), so a killed writer leaves no partial file."""
        write_json_atomically(path, self.to_dict())

    @classmethod
    def load(cls, path: str | pathlib.Path) -> NormalizationStats:
        """Reads and validates ``path``; every error names the file."""
        path = pathlib.Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON ({error})") from None
        return cls.from_dict(data, source=str(path))


# The vectors of each quantity, which share one length.
_GROUPS = {
    "state": ("state_mean", "state_std"),
    "action": ("action_center", "action_half_range", "action_q01", "action_q99", "action_passthrough"),
    "object_state": ("object_state_mean", "object_state_std"),
}


def compute_stats(
    states: Sequence[np.ndarray],
    actions: Sequence[np.ndarray],
    object_states: Sequence[np.ndarray] | None = None,
    *,
    state_std_floor: float = 1e-2,
    action_half_range_floor: float = 0.1,
) -> NormalizationStats:
    """Statistics over all steps of all episodes: ``states[i]`` is ``(N_i, S)``, ``actions[i]`` is ``(N_i,
    D)``, ``object_states[i]`` (optional) is ``(N_i, O)``."""
    all_states = np.concatenate(states).astype(np.float64)
    all_actions = np.concatenate(actions).astype(np.float64)
    if len(all_actions) == 0:
        raise ValueError("cannot compute normalisation statistics of an empty dataset")
    q01, q99 = np.quantile(all_actions, [0.01, 0.99], axis=0)
    passthrough = np.all(np.abs(all_actions) == 1.0, axis=0)
    center = np.where(passthrough, 0.0, (q01 + q99) / 2)
    half_range = np.where(passthrough, 1.0, np.maximum((q99 - q01) / 2, action_half_range_floor))
    object_mean = object_std = None
    if object_states is not None:
        all_objects = np.concatenate(object_states).astype(np.float64)
        object_mean = all_objects.mean(0).astype(np.float32)
        object_std = np.maximum(all_objects.std(0), state_std_floor).astype(np.float32)
    return NormalizationStats(
        object_state_mean=object_mean,
        object_state_std=object_std,
        state_mean=all_states.mean(0).astype(np.float32),
        state_std=np.maximum(all_states.std(0), state_std_floor).astype(np.float32),
        action_center=center.astype(np.float32),
        action_half_range=half_range.astype(np.float32),
        action_q01=q01.astype(np.float32),
        action_q99=q99.astype(np.float32),
        action_passthrough=passthrough,
    )


def normalize_state(state: np.ndarray, stats: NormalizationStats) -> np.ndarray:
    """``(..., S)`` raw proprioception -> z-scores, float32."""
    return ((state - stats.state_mean) / stats.state_std).astype(np.float32)


def normalize_object_state(object_state: np.ndarray, stats: NormalizationStats) -> np.ndarray:
    """``(..., O)`` raw object state -> z-scores, float32 (NumPy or JAX, like ``unnormalize_actions``)."""
    if stats.object_state_mean is None:
        raise ValueError("these normalisation statistics have no object state (the dataset has none)")
    return ((object_state - stats.object_state_mean) / stats.object_state_std).astype(np.float32)


def normalize_actions(actions: np.ndarray, stats: NormalizationStats) -> np.ndarray:
    """``(..., D)`` env actions -> normalised targets (q01 -> -1, q99 -> +1; not clipped), float32."""
    return ((actions - stats.action_center) / stats.action_half_range).astype(np.float32)


def unnormalize_actions(actions, stats: NormalizationStats):
    """Inverse of ``normalize_actions``: ``(..., D)`` policy outputs -> env actions.

    Works on NumPy and JAX arrays (it is only arithmetic), so it can sit inside a jitted rollout. Clipping to
    the env's action bounds is the env's business, not this function's.
    """
    return actions * stats.action_half_range + stats.action_center
