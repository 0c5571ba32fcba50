"""The paper's training-data regimes: few-shot, task imbalance, image noise and action noise.

A regime is one frozen config (``DataRegime``), applied once to the episodes of a training dataset before the
loader sees them: it selects demonstrations (few-shot or imbalance) and then corrupts the kept ones (image
and/or action noise, the "noisy supervision" setting, so a corrupted frame is the same every epoch).
Everything is deterministic given ``DataRegime.seed``; each part draws from its own stream, so e.g. adding
action noise does not change which demonstrations a few-shot regime keeps. ``apply_regime`` returns a record
of what it did (the config, the kept episodes, the per-task counts) for the run's config.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from mee_jax.batch import CAMERA_KEYS
from mee_jax.data import noise
from mee_jax.data.rlds import DatasetError, Episode

# Independent random streams per purpose: np.random.default_rng([seed, stream, ...]).
_FEW_SHOT, _IMBALANCE_TASKS, _IMBALANCE_DEMOS, _IMAGE_NOISE, _ACTION_NOISE = range(5)

# How the imbalance regime picks its majority tasks: at random (the paper does not say which; default), or the
# last ones, so that the first task ids are the minority (the authors' code: tasks 0-4 of a LIBERO suite).
IMBALANCE_TASKS = ("random", "authors")


@dataclasses.dataclass(frozen=True)
class DataRegime:
    """Which regime to train under; the default is the standard (full, clean) dataset.

    Each field's documentation follows it (``train.py``'s ``--data.FIELD`` flags show it).
    """

    few_shot_fraction: float | None = None
    """Few-shot: keep this fraction r of each task's demonstrations (``max(1, round(r * n))``, drawn at random),
    e.g. the paper's 0.2 (None: all)."""
    imbalance_minority_demos: int | None = None
    """Imbalance: the minority tasks keep this many demonstrations (the paper's m in {10, 4, 1}: imbalance ratios
    4, 10, 40; None: no imbalance). See ``DataRegime.imbalanced``."""
    imbalance_majority_demos: int = 40
    """Imbalance: the demonstrations each majority task keeps (the paper's 40)."""
    imbalance_majority_tasks: int = 5
    """Imbalance: the number of majority tasks (the paper's 5)."""
    imbalance_tasks: str = "random"
    """Which tasks are the majority (one of ``IMBALANCE_TASKS``): random, drawn from the seed; authors, the
    minority is the first (number of tasks - imbalance_majority_tasks) task ids in sorted order and the majority
    the rest (tasks 5-9 of a ten-task suite), as in the authors' code. Only with imbalance_minority_demos."""
    image_noise: str | None = None
    """One of ``noise.IMAGE_NOISES`` applied to both cameras of every kept frame (None: clean images)."""
    action_noise: str | None = None
    """One of ``noise.ACTION_NOISES`` applied to every kept action (None: clean actions)."""
    action_noise_draw: str = "once"
    """One of ``noise.ACTION_NOISE_DRAWS``: once, on the raw actions of the kept episodes here; per_batch, anew on
    every training batch's normalised targets by the loader (the authors' code), which leaves the episodes'
    actions clean here."""
    seed: int = 0
    """The seed of the regime's draws: which demonstrations are kept, the noise added (each part its own stream)."""

    def __post_init__(self):
        for name in ("imbalance_majority_demos", "imbalance_majority_tasks"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.few_shot_fraction is not None and not 0 < self.few_shot_fraction <= 1:
            raise ValueError(f"few_shot_fraction must be in (0, 1], got {self.few_shot_fraction}")
        if self.few_shot_fraction is not None and self.imbalance_minority_demos is not None:
            raise ValueError("few-shot and imbalance regimes select demonstrations differently; choose one")
        if self.imbalance_minority_demos is not None and not (
            1 <= self.imbalance_minority_demos <= self.imbalance_majority_demos
        ):
            raise ValueError(
                f"imbalance_minority_demos must be in [1, {self.imbalance_majority_demos}], "
                f"got {self.imbalance_minority_demos}"
            )
        if self.imbalance_tasks not in IMBALANCE_TASKS:
            raise ValueError(
                f"imbalance_tasks must be one of {', '.join(IMBALANCE_TASKS)}; got {self.imbalance_tasks!r}"
            )
        if self.imbalance_tasks != "random" and self.imbalance_minority_demos is None:
            raise ValueError(
                f"imbalance_tasks {self.imbalance_tasks!r} needs an imbalance regime "
                f"(imbalance_minority_demos)"
            )
        if self.image_noise is not None and self.image_noise not in noise.IMAGE_NOISES:
            raise ValueError(
                f"unknown image_noise {self.image_noise!r}; expected one of {noise.IMAGE_NOISES}"
            )
        if self.action_noise is not None and self.action_noise not in noise.ACTION_NOISES:
            raise ValueError(
                f"unknown action_noise {self.action_noise!r}; expected one of {noise.ACTION_NOISES}"
            )
        if self.action_noise_draw not in noise.ACTION_NOISE_DRAWS:
            raise ValueError(f"action_noise_draw must be one of {', '.join(noise.ACTION_NOISE_DRAWS)}; "
                             f"got {self.action_noise_draw!r}")
        if self.action_noise_draw != "once" and self.action_noise is None:
            raise ValueError(f"action_noise_draw {self.action_noise_draw!r} needs an action_noise")

    @classmethod
    def imbalanced(
        cls, ratio: float, *, majority_demos: int = 40, tasks: str = "random", seed: int = 0
    ) -> DataRegime:
        """The imbalance regime of a given ratio: ``ratio >= 1`` is majority/minority (the main text's 4, 10,
        40 -> 10, 4, 1 demos); ``ratio < 1`` is minority/majority (the appendix's 0.25 -> 10 demos).
        ``tasks`` is ``imbalance_tasks``."""
        minority = majority_demos / ratio if ratio >= 1 else majority_demos * ratio
        return cls(
            imbalance_minority_demos=max(1, math.floor(minority + 0.5)),
            imbalance_majority_demos=majority_demos,
            imbalance_tasks=tasks,
            seed=seed,
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _by_task(episodes: Sequence[Episode]) -> dict[int, list[int]]:
    """Episode positions grouped by task id, in dataset order."""
    groups: dict[int, list[int]] = defaultdict(list)
    for position, episode in enumerate(episodes):
        groups[episode.task_id].append(position)
    return dict(sorted(groups.items()))


def _draw(positions: list[int], count: int, rng: np.random.Generator) -> list[int]:
    """``count`` of ``positions`` at random, returned in dataset order."""
    return sorted(rng.choice(positions, size=count, replace=False).tolist())


def _majority_tasks(tasks: list[int], regime: DataRegime) -> list[int]:
    """The ``imbalance_majority_tasks`` majority task ids of ``tasks``, by ``regime.imbalance_tasks``: drawn
    from the seed ("random"), or the last ones in sorted order, the first ``len(tasks) -
    imbalance_majority_tasks`` ids being the minority ("authors")."""
    count = regime.imbalance_majority_tasks
    if regime.imbalance_tasks == "authors":
        return sorted(tasks)[len(tasks) - count :]
    task_rng = np.random.default_rng([regime.seed, _IMBALANCE_TASKS])
    return sorted(task_rng.choice(tasks, size=count, replace=False).tolist())


def _select(episodes: Sequence[Episode], regime: DataRegime, dataset: str) -> tuple[list[int], dict]:
    groups = _by_task(episodes)
    extra: dict = {}
    if regime.few_shot_fraction is not None:
        kept = []
        for task, positions in groups.items():
            count = max(1, math.floor(regime.few_shot_fraction * len(positions) + 0.5))
            kept += _draw(positions, count, np.random.default_rng([regime.seed, _FEW_SHOT, task]))
    elif regime.imbalance_minority_demos is not None:
        tasks = list(groups)
        if len(tasks) <= regime.imbalance_majority_tasks:
            raise DatasetError(
                f"dataset {dataset!r}: imbalance needs more than {regime.imbalance_majority_tasks} tasks, "
                f"it has {len(tasks)}"
            )
        majority = _majority_tasks(tasks, regime)
        kept = []
        for task, positions in groups.items():
            count = regime.imbalance_majority_demos if task in majority else regime.imbalance_minority_demos
            if len(positions) < count:
                raise DatasetError(
                    f"dataset {dataset!r}: imbalance wants {count} demonstrations of task {task}, "
                    f"it has {len(positions)}"
                )
            kept += _draw(positions, count, np.random.default_rng([regime.seed, _IMBALANCE_DEMOS, task]))
        extra["majority_tasks"] = majority
    else:
        kept = list(range(len(episodes)))
    return sorted(kept), extra


def select_regime(
    episodes: Sequence[Episode], regime: DataRegime, *, dataset: str = "?"
) -> tuple[list[int], dict]:
    """The positions (in ``episodes``, ascending) of the demonstrations a run under ``regime`` trains on, and
    the record of the regime for the run's config. Reads only each episode's ``task_id`` and ``episode_id``,
    so a lazy store can select from an index of its episodes without their steps."""
    if not episodes:
        raise DatasetError(f"dataset {dataset!r}: no episodes to apply the regime to")
    kept, extra = _select(episodes, regime, dataset)
    counts: dict[int, int] = defaultdict(int)
    for position in kept:
        counts[episodes[position].task_id] += 1
    record = {
        **regime.to_dict(),
        **extra,
        "demos_per_task": {str(task): count for task, count in sorted(counts.items())},
        "kept_episode_ids": [episodes[position].episode_id for position in kept],
    }
    return kept, record


def corrupt_episode(episode: Episode, position: int, regime: DataRegime, *, dataset: str = "?") -> Episode:
    """``episode`` (at ``position`` in the training split) with the regime's image and once-drawn action noise.

    The noise is drawn from streams seeded by ``position`` alone, so corrupting one episode when it is read
    (the on-disk store) gives the same arrays as corrupting all of them up front (``apply_regime``)."""
    changes = {}
    if regime.image_noise is not None:
        cameras = [key for key in CAMERA_KEYS if getattr(episode, key) is not None]
        if not cameras:
            raise DatasetError(f"dataset {dataset!r}: image_noise {regime.image_noise!r} needs cameras, "
                               f"episode {episode.episode_id!r} has none (a low-dim dataset?)")
        rng = np.random.default_rng([regime.seed, _IMAGE_NOISE, position])
        for key in cameras:  # in CAMERA_KEYS order, from one stream
            changes[key] = noise.corrupt_images(regime.image_noise, getattr(episode, key), rng)
    if regime.action_noise is not None and regime.action_noise_draw == "once":
        rng = np.random.default_rng([regime.seed, _ACTION_NOISE, position])
        changes["action"] = noise.corrupt_actions(regime.action_noise, episode.action, rng)
    return dataclasses.replace(episode, **changes) if changes else episode


def apply_regime(
    episodes: Sequence[Episode], regime: DataRegime, *, dataset: str = "?"
) -> tuple[list[Episode], dict]:
    """The episodes a run under ``regime`` trains on, and the record of the regime for the run's config."""
    kept, record = select_regime(episodes, regime, dataset=dataset)
    return [corrupt_episode(episodes[position], position, regime, dataset=dataset) for position in kept], record
