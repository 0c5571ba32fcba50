"""A dataset's normalisation statistics and instruction tokenizer: computed from its training episodes, saved
beside it (``normalization.json``, ``tokenizer.json``) and read back by both stores (``loader``,
``disk_store``)."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

from mee_jax.data.rlds import Episode
from mee_jax.data.stats import STATS_FILENAME, NormalizationStats, compute_stats
from mee_jax.data.tokenizer import InstructionTokenizer

TOKENIZER_FILENAME = "tokenizer.json"


def dataset_statistics(episodes: Sequence[Episode]) -> tuple[NormalizationStats, InstructionTokenizer]:
    """Normalisation statistics and tokenizer of a (full, clean) training dataset (the object state's only if
    every episode has one)."""
    has_objects = all(episode.object_state is not None for episode in episodes)
    stats = compute_stats([episode.state for episode in episodes], [episode.action for episode in episodes],
                          [episode.object_state for episode in episodes] if has_objects else None)
    return stats, InstructionTokenizer.from_texts(episode.instruction for episode in episodes)


def save_dataset_statistics(dataset_dir: str | pathlib.Path, episodes: Sequence[Episode]) -> None:
    """Writes ``normalization.json`` and then ``tokenizer.json`` next to the dataset, each atomically (a reader
    that finds ``tokenizer.json`` finds both, complete)."""
    stats, tokenizer = dataset_statistics(episodes)
    stats.save(pathlib.Path(dataset_dir) / STATS_FILENAME)
    tokenizer.save(pathlib.Path(dataset_dir) / TOKENIZER_FILENAME)


def saved_statistics(
    dataset_dir: str | pathlib.Path, training: Sequence[Episode]
) -> tuple[NormalizationStats, InstructionTokenizer]:
    """The ``normalization.json`` and ``tokenizer.json`` saved next to the dataset, each computed from the
    ``training`` episodes instead when it is missing (an external RLDS dataset has neither). Saved statistics are
    validated (finite, divisors > 0) and must fit the episodes' state, action and object-state sizes; errors name
    the file and the key."""
    dataset_dir = pathlib.Path(dataset_dir)
    stats_path, tokenizer_path = dataset_dir / STATS_FILENAME, dataset_dir / TOKENIZER_FILENAME
    computed = None if stats_path.exists() and tokenizer_path.exists() else dataset_statistics(training)
    if stats_path.exists():
        stats = NormalizationStats.load(stats_path)
        first = training[0]
        stats.check_sizes(
            state_dim=first.state.shape[1], action_dim=first.action.shape[1],
            object_state_dim=None if first.object_state is None else first.object_state.shape[1],
            source=str(stats_path), dataset=f"dataset {str(dataset_dir)!r}",
        )
    else:
        stats = computed[0]
    tokenizer = InstructionTokenizer.load(tokenizer_path) if tokenizer_path.exists() else computed[1]
    return stats, tokenizer
